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
from . import bodies, inputs
from .errors import UsageError
from .progress import console_progress
from .fitting import fit_scan_arrays
from .registration import build_report, fit_report, register_scan

OUTPUT_SUFFIXES = (".blend", ".glb", ".gltf", ".obj", ".fbx")


def read_scan_file(path: Path | str) -> dict:
    """A scan file's arrays in the file's own coordinates (Blender's importers), with its
    vertex colours and image texture if any."""
    from ..blender.io import import_mesh_file

    return import_mesh_file(Path(path), with_texture=True)


def load_scan(path: Path | str, units: str = "auto", up: str = "auto", data: dict | None = None) -> ScanData:
    """Import a scan file (or take its arrays ``data``) and bring it to metres / Z up (detected unless given)."""
    data = read_scan_file(path) if data is None else data
    vertices, frame = normalize_scan(data["vertices"], data["faces"], units, up)
    return ScanData.from_arrays({**data, "vertices": vertices}, frame)


def prepare_body(kind: str = "anny", smplx_model: str | Path | None = None, gender: str = "neutral"
                 ) -> tuple[BodyModel, SubTemplate]:
    body = bodies.get_body(kind, str(smplx_model or ""), gender)
    return body, bodies.get_subtemplate(body)


def load_landmarks(path) -> dict | None:
    """A JSON of {bone name: [x, y, z]} in the scan file's coordinates, or None."""
    if not path:
        return None
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot read landmarks {path}: {exc}") from None
    if not isinstance(data, dict):
        raise UsageError(f"landmarks {path}: expected a JSON object {{bone name: [x, y, z]}}")
    return {str(k): np.asarray(v, dtype=np.float64).reshape(3) for k, v in data.items()}


def fit_file(scan_path, out_path, body_kind: str = "anny", smplx_model=None, units: str = "auto", up: str = "auto",
             facing: str = "auto", landmarks_path=None, overwrite: bool = False, progress=console_progress) -> dict:
    """Fit the body to a scan file and save the parameters (the formats Load Body Parameters reads)."""
    out_path = Path(out_path)
    if out_path.suffix.lower() not in (".json", ".npz", ".pkl"):
        raise UsageError(f"parameters file {out_path.name}: use .json (or .npz / .pkl for SMPL-X)")
    if out_path.exists() and not overwrite:
        raise UsageError(f"{out_path} exists: pass --overwrite to replace it")
    body, _ = prepare_body(body_kind, smplx_model)
    data = read_scan_file(scan_path)
    fit = fit_scan_arrays(data["vertices"], data["faces"], body, units, up, facing, load_landmarks(landmarks_path),
                          progress)
    save_body_params(out_path, fit.params, body)
    return {"params": str(out_path), "fit": fit_report(fit)}


def register_file(scan_path: str | Path, out_path: str | Path, body_kind: str = "anny",
                  smplx_model: str | Path | None = None, body_params: str | Path | None = None,
                  report_path: str | Path | None = None, settings: RegistrationSettings | None = None,
                  units: str = "auto", up: str = "auto", overwrite: bool = False, progress=console_progress,
                  texture_resolution: int = 1024, fit_mode: str = "auto", facing: str = "auto",
                  landmarks=None, sdf=None, sdf_mesh: bool = False, sdf_voxel: float = inputs.DEFAULT_SDF_VOXEL,
                  econ=None, econ_name: str | None = None) -> dict:
    """Register one scan file and write OUT (.blend/.glb/.obj/.fbx) and optionally a report.

    The target SNS casts onto is the scan mesh; with ``sdf`` an SDF grid file instead (metres,
    Z up; ``scan_path`` may then be None), with ``sdf_mesh`` the scan turned into an SDF grid
    of ``sdf_voxel`` metres. ``econ``: an ECON / ICON output folder (its mesh and SMPL-X parameters,
    no fitting; ``core.econ``). Arrays first (read, fit, register, texture), then Blender objects for the result only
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
    grid = None
    if sdf is not None:
        grid, units, up = inputs.read_sdf_grid(sdf), "m", "Z"
        scan_path = scan_path or sdf
    body, st = prepare_body(body_kind, smplx_model)
    fit = None
    if econ is not None:
        if body_params is not None:
            raise UsageError("--econ brings its own SMPL-X parameters: drop --body-params")
        progress(0.0, f"loading the reconstruction in {econ}")
        scan, params, source = inputs.read_reconstruction(econ, body, econ_name)
        scan_path = source.mesh
    else:
        progress(0.0, f"loading {Path(scan_path).name}")
        raw = read_scan_file(scan_path) if grid is None else inputs.sdf_scan_arrays(grid)
        if body_params is None:
            if fit_mode != "auto":
                raise UsageError("no --body-params given and --fit none: pass body parameters matched to the scan")
            progress(0.01, "no --body-params: fitting the body to the scan")
            fit = fit_scan_arrays(raw["vertices"], raw["faces"], body, units, up, facing, load_landmarks(landmarks),
                                  progress)
            params = fit.params
            scan = ScanData.from_arrays({**raw, "vertices": fit.frame.apply(raw["vertices"])}, fit.frame)
            params_path = out_path.with_name(out_path.stem + "_params.json")
            save_body_params(params_path, params, body)
            progress(0.02, f"fitted body parameters saved to {params_path.name}")
        else:
            params = load_body_params(body_params, body)
            scan = load_scan(scan_path, units, up, raw)
    for note in scan.frame.notes:
        progress(0.02, note)
    target = None
    if grid is not None or sdf_mesh:
        progress(0.03, "target: the SDF grid" if grid is not None else f"target: the scan as an SDF ({sdf_voxel} m voxels)")
        target = inputs.implicit_target(grid, scan.vertices, scan.faces, sdf_voxel)
    registered = register_scan(scan, st, params, settings, texture_resolution, progress, target=target)
    reset_scene()
    rig = scene.posed_body_rig(body_kind, str(smplx_model or ""), params)
    texture = scene.TextureOptions(texture_resolution, pack=out_path.suffix.lower() != ".obj",
                                   directory=str(out_path.parent))
    scene.make_result_object(registered, rig, Path(scan_path).stem, texture=texture, settings=settings)
    report = build_report(registered.result, len(scan.faces), (scan.vertices, scan.faces), "scan", scan.frame)
    report["target"] = "sdf_grid" if grid is not None else "mesh_as_sdf" if sdf_mesh else "mesh"
    if econ is not None:
        report["reconstruction"] = {"kind": source.kind, "mesh": str(source.mesh), "params": str(source.params)}
    if fit is not None:
        report["fit"] = fit_report(fit)
    export_objects([rig], out_path)
    if report_path:
        Path(report_path).write_text(json.dumps(report, indent=1))
    return report
