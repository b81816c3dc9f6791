"""Where MediaPipe Pose's two model files are: the add-on's ``assets/mediapipe_pose/``
(an installed extension: ``<root>/assets``; a checkout: the repository's ``assets/``
beside ``shert_addon/``), else the ``modules/`` folder of an installed mediapipe package
(found without importing it). The files are Google's, Apache-2.0 (see the NOTICE there).
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

DETECTION_FILE = "pose_detection.tflite"
LANDMARK_FILE = "pose_landmark_full.tflite"  # model_complexity=1
ASSET_FOLDER = "mediapipe_pose"
# where the pinned mediapipe wheel keeps them, under its package folder
PACKAGE_PATHS = {DETECTION_FILE: Path("modules/pose_detection") / DETECTION_FILE,
                 LANDMARK_FILE: Path("modules/pose_landmark") / LANDMARK_FILE}
MEDIAPIPE_PIN = "mediapipe==0.10.14"


class ModelFilesMissing(FileNotFoundError):
    """The pose model files are in none of the places looked at."""


@dataclass(frozen=True)
class PoseModelFiles:
    detection: Path
    landmark: Path


def asset_folders() -> list[Path]:
    """``assets/mediapipe_pose`` of the installed add-on, then of the repository checkout."""
    return [root / "assets" / ASSET_FOLDER for root in Path(__file__).resolve().parents[3:5]]


def mediapipe_folder() -> Path | None:
    """The installed mediapipe package's folder, without importing it (None when absent)."""
    try:
        spec = importlib.util.find_spec("mediapipe")
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0])


def _candidates() -> list[PoseModelFiles]:
    out = [PoseModelFiles(folder / DETECTION_FILE, folder / LANDMARK_FILE) for folder in asset_folders()]
    package = mediapipe_folder()
    if package is not None:
        out.append(PoseModelFiles(package / PACKAGE_PATHS[DETECTION_FILE], package / PACKAGE_PATHS[LANDMARK_FILE]))
    return out


def find_model_files() -> PoseModelFiles | None:
    """The first place holding both files, or None."""
    for files in _candidates():
        if files.detection.is_file() and files.landmark.is_file():
            return files
    return None


def require_model_files() -> PoseModelFiles:
    """``find_model_files()``, or ModelFilesMissing with one line saying what to do."""
    files = find_model_files()
    if files is None:
        places = [str(f) for f in asset_folders()] + ["an installed mediapipe"]
        raise ModelFilesMissing(
            f"MediaPipe Pose model files ({DETECTION_FILE}, {LANDMARK_FILE}) not found in {' nor '.join(places)}: "
            f"reinstall the add-on (its zip carries them), "
            f"or run `pip install --no-deps {MEDIAPIPE_PIN}` (its wheel carries them)")
    return files
