"""Landmark files: a JSON of {bone name: [x, y, z]} in the scan file's coordinates (or a saved
``*_landmarks.json``), read strictly and checked against the body and the scan, and the
fit's detected landmarks written beside its parameters."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..core.body import BodyModel
from ..core.inputs.json_checks import JSONFormatError, check_keys, has_bool
from .errors import UsageError
from .files import check_output_file
from ..core.inputs.formats import LANDMARKS
from .fitting import LANDMARKS_RECORD_KEYS, landmarks_record



def load_landmarks(path) -> dict | None:
    """A JSON of {bone name: [x, y, z]} in the scan file's coordinates (or a saved
    ``*_landmarks.json``, whose "landmarks" entry is that), or None."""
    if not path:
        return None
    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        raise UsageError(f"cannot read landmarks {path}: {exc.strerror or type(exc).__name__}") from None
    except ValueError as exc:
        raise UsageError(f"cannot read landmarks {path}: not valid JSON ({exc})") from None
    where = f"landmarks {Path(path).name}"
    try:
        if isinstance(data, dict):
            LANDMARKS.check_json(data, where, JSONFormatError)  # the format's name and version
        if isinstance(data, dict) and isinstance(data.get("landmarks"), dict):
            check_keys(data, LANDMARKS_RECORD_KEYS, where)  # a saved OUT_landmarks.json
            data = data["landmarks"]
    except JSONFormatError as exc:
        raise UsageError(str(exc)) from None
    if not isinstance(data, dict):
        raise UsageError(f"{where}: expected a JSON object {{bone name: [x, y, z]}}")
    out = {}
    for name, value in data.items():
        if name in ("format", "version"):
            continue
        try:
            p = np.zeros(0) if has_bool(value) else np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            p = np.zeros(0)
        if p.size != 3 or not np.isfinite(p).all():
            raise UsageError(f"landmarks {Path(path).name}: {name!r} must be [x, y, z] (3 finite numbers), "
                             f"got {json.dumps(value)[:40]}")
        out[str(name)] = p
    return out


def check_landmark_names(landmarks: dict | None, body: BodyModel, source: str) -> None:
    """UsageError naming a landmark that is not a bone of ``body`` (before any fitting)."""
    try:
        check_keys(landmarks or {}, body.bone_names, f"landmarks {source}")
    except JSONFormatError as exc:
        raise UsageError(str(exc).replace("unknown key", "unknown bone").replace("the keys are", f"{body.name}'s "
                                                                                  "bones are")) from None


def check_landmarks_near(landmarks: dict | None, vertices: np.ndarray, source: str) -> None:
    """UsageError for a landmark far outside the scan (more than its size from its bounding
    box): it was given in other units or another frame."""
    if not landmarks:
        return
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    size = float(np.linalg.norm(hi - lo))
    for name, p in landmarks.items():
        away = float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi))))
        if away > size:
            raise UsageError(f"landmarks {source}: {name!r} at {np.round(p, 4).tolist()} lies {away:.4g} units "
                             f"outside the scan (which spans {size:.4g} units): landmarks are in the scan file's "
                             "coordinates and units")


def landmarks_output(params_path: Path, keypoints: str, overwrite: bool) -> Path | None:
    """``<params>_landmarks.json`` when the fit will detect landmarks (checked like every
    output), else None."""
    from ..core.fitting.keypoints import detector_available

    if keypoints == "none" or (keypoints == "auto" and not detector_available()):
        return None
    path = params_path.with_name(params_path.stem.removesuffix("_params") + "_landmarks.json")
    return check_output_file(path, overwrite, "landmarks file")


def landmarks_writer(fit, body: BodyModel):
    """A ``write_all`` writer of the fit's detected landmarks (``fitting.landmarks_record``)."""
    from ..core.fitting.priors import joint_bones

    record = landmarks_record(fit, joint_bones(body))
    return lambda p: p.write_text(json.dumps(record, indent=1))
