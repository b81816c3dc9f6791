"""File-level workflows for the command line: read a scan file, fit and/or register it,
write the result and a report. Files go through Blender's own importers and exporters;
the registration itself runs on arrays (``registration.register_scan``) and only the
result is turned into Blender objects."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..core.body import BodyModel
from ..core.params import load_body_params, save_body_params
from ..core.pipeline import RegistrationSettings
from ..core.scan import ScanData
from ..core.scan_checks import normalize_scan
from ..core.subtemplate import SubTemplate
from ..core.targets import index_builds
from . import bodies
from .errors import UsageError
from .progress import console_progress
from .fitting import fit_scan_arrays, landmarks_record
from .registration import build_report, fit_report, register_scan

OUTPUT_SUFFIXES = (".blend", ".glb", ".gltf", ".obj", ".fbx")


def read_scan_file(path: Path | str) -> dict:
    """A scan file's arrays in the file's own coordinates (Blender's importers), with its
    vertex colours and image texture if any."""
    from ..blender.io import import_mesh_file

    return import_mesh_file(Path(path), with_texture=True)


def load_scan(path: Path | str, units: str = "auto", up: str = "auto") -> ScanData:
    """Import a scan file and bring it to metres / Z up (detected unless given)."""
    data = read_scan_file(path)
    vertices, frame = normalize_scan(data["vertices"], data["faces"], units, up)
    return ScanData.from_arrays({**data, "vertices": vertices}, frame)


def prepare_body(kind: str = "anny", smplx_model: str | Path | None = None, gender: str = "neutral"
                 ) -> tuple[BodyModel, SubTemplate]:
    body = bodies.get_body(kind, str(smplx_model or ""), gender)
    return body, bodies.get_subtemplate(body)


def load_landmarks(path) -> dict | None:
    """A JSON of {bone name: [x, y, z]} in the scan file's coordinates (or a saved
    ``*_landmarks.json``, whose "landmarks" entry is that), or None."""
    if not path:
        return None
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot read landmarks {path}: {exc}") from None
    if isinstance(data, dict) and isinstance(data.get("landmarks"), dict):
        data = data["landmarks"]
    if not isinstance(data, dict):
        raise UsageError(f"landmarks {path}: expected a JSON object {{bone name: [x, y, z]}}")
    return {str(k): np.asarray(v, dtype=np.float64).reshape(3) for k, v in data.items()}


def save_landmarks(path: Path, fit, body: BodyModel) -> None:
    """Write the fit's detected landmarks beside its parameters (``fitting.landmarks_record``)."""
    from ..core.fitting.priors import joint_bones

    Path(path).write_text(json.dumps(landmarks_record(fit, joint_bones(body)), indent=1))


def fit_file(scan_path, out_path, body_kind: str = "anny", smplx_model=None, units: str = "auto", up: str = "auto",
             facing: str = "auto", landmarks_path=None, overwrite: bool = False, progress=console_progress,
             keypoints: str = "auto") -> dict:
    """Fit the body to a scan file and save the parameters (the formats Load Body Parameters
    reads) and, when keypoints were detected, ``<out>_landmarks.json`` beside them."""
    out_path = Path(out_path)
    if out_path.suffix.lower() not in (".json", ".npz", ".pkl"):
        raise UsageError(f"parameters file {out_path.name}: use .json (or .npz / .pkl for SMPL-X)")
    if out_path.exists() and not overwrite:
        raise UsageError(f"{out_path} exists: pass --overwrite to replace it")
    body, _ = prepare_body(body_kind, smplx_model)
    data = read_scan_file(scan_path)
    fit = fit_scan_arrays(data["vertices"], data["faces"], body, units, up, facing, load_landmarks(landmarks_path),
                          progress, keypoints)
    save_body_params(out_path, fit.params, body)
    out = {"params": str(out_path), "fit": fit_report(fit)}
    if fit.details.get("landmarks", {}).get("points"):
        lm_path = out_path.with_name(out_path.stem + "_landmarks.json")
        save_landmarks(lm_path, fit, body)
        out["landmarks"] = str(lm_path)
    return out


def register_file(scan_path: str | Path, out_path: str | Path, body_kind: str = "anny",
                  smplx_model: str | Path | None = None, body_params: str | Path | None = None,
                  report_path: str | Path | None = None, settings: RegistrationSettings | None = None,
                  units: str = "auto", up: str = "auto", overwrite: bool = False, progress=console_progress,
                  texture_resolution: int = 1024, fit_mode: str = "auto", facing: str = "auto",
                  landmarks=None, keypoints: str = "auto") -> dict:
    """Register one scan file and write OUT (.blend/.glb/.obj/.fbx) and optionally a report.

    Arrays first (read, fit, register, texture), then Blender objects for the result only
    (the body armature and the result mesh; no scan object), then the file."""
    from ..blender.io import export_objects, reset_scene
    from . import scene

    out_path = Path(out_path)
    if out_path.suffix.lower() not in OUTPUT_SUFFIXES:
        raise UsageError(f"output {out_path.name}: use one of {', '.join(OUTPUT_SUFFIXES)}")
    if out_path.exists() and not overwrite:
        raise UsageError(f"{out_path} exists: pass --overwrite to replace it")
    if not out_path.parent.exists():
        raise UsageError(f"output folder {out_path.parent} does not exist")
    index_before = index_builds()
    body, st = prepare_body(body_kind, smplx_model)
    fit = None
    progress(0.0, f"loading {Path(scan_path).name}")
    if body_params is None:
        if fit_mode != "auto":
            raise UsageError("no --body-params given and --fit none: pass body parameters matched to the scan")
        raw = read_scan_file(scan_path)
        progress(0.01, "no --body-params: fitting the body to the scan")
        fit = fit_scan_arrays(raw["vertices"], raw["faces"], body, units, up, facing, load_landmarks(landmarks),
                              progress, keypoints)
        params = fit.params
        scan = ScanData.from_arrays({**raw, "vertices": fit.frame.apply(raw["vertices"])}, fit.frame)
        params_path = out_path.with_name(out_path.stem + "_params.json")
        save_body_params(params_path, params, body)
        progress(0.02, f"fitted body parameters saved to {params_path.name}")
        if fit.details.get("landmarks", {}).get("points"):
            save_landmarks(out_path.with_name(out_path.stem + "_landmarks.json"), fit, body)
    else:
        params = load_body_params(body_params, body)
        scan = load_scan(scan_path, units, up)
    for note in scan.frame.notes:
        progress(0.02, note)
    registered = register_scan(scan, st, params, settings, texture_resolution, progress)
    reset_scene()
    rig = scene.posed_body_rig(body_kind, str(smplx_model or ""), params)
    texture = scene.TextureOptions(texture_resolution, pack=out_path.suffix.lower() != ".obj",
                                   directory=str(out_path.parent))
    scene.make_result_object(registered, rig, Path(scan_path).stem, texture=texture, settings=settings)
    report = build_report(registered.result, len(scan.faces), (scan.vertices, scan.faces), "scan", scan.frame,
                          index_builds_before=index_before)
    if fit is not None:
        report["fit"] = fit_report(fit)
    export_objects([rig], out_path)
    if report_path:
        Path(report_path).write_text(json.dumps(report, indent=1))
    return report
