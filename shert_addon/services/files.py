"""File-level workflows for the command line: read a scan file, fit and/or register it,
write the result and a report. Files go through Blender's own importers and exporters;
the registration itself runs on arrays (``registration.register_scan``) and only the
result is turned into Blender objects."""
from __future__ import annotations

import contextlib
import copy
import json
import os
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from ..core.body import BodyModel
from ..core.inputs.params import load_body_params, save_body_params
from ..core.registration.pipeline import DEFAULT_T_CONNECT, CoverageError, RegistrationSettings
from ..core.metrics.picture import write_png
from ..core.metrics.preview import result_picture
from ..core.inputs.scan import ScanData
from ..core.inputs.json_checks import JSONFormatError, check_keys, check_version, has_bool
from ..core.inputs.io_guard import FilePlan, check_destination, protect_more, protecting
from ..core.inputs.scan_checks import ScanError, normalize_scan
from ..core.inputs.scan_orientation import orientation_problem
from ..core.inputs.scan_sidecars import read_scan_inputs
from ..core.registration.subtemplate import SubTemplate
from ..core.registration.targets import index_builds
from . import bodies, inputs
from .errors import UsageError
from .progress import console_progress
from .fitting import LANDMARKS_RECORD_KEYS, LANDMARKS_VERSION, fit_scan_arrays, landmarks_record
from .registration import build_report, fit_report, register_scan

OUTPUT_SUFFIXES = (".blend", ".glb", ".gltf", ".obj", ".fbx")
REFIT_ROUNDS = 2  # fit <-> SNS rounds after an automatic fit (docs/benchmarks.md: the realistic family)


def read_scan_file(path: Path | str, exclude_attribute: str | None = None) -> dict:
    """A scan file's arrays in the file's own coordinates (Blender's importers), with its
    vertex colours and image texture if any. ``exclude_attribute``: the faces whose vertices
    that attribute marks (``core.scan_mask``; > 0.5) are left out, and ``excluded_faces``
    says how many."""
    from ..blender.io import import_mesh_file
    from ..core.inputs.scan_mask import apply_exclusion

    data = import_mesh_file(Path(path), with_texture=True, values=exclude_attribute)
    return apply_exclusion(data, exclude_attribute) if exclude_attribute else {**data, "excluded_faces": 0}


def load_scan(path: Path | str, units: str = "auto", up: str = "auto", data: dict | None = None) -> ScanData:
    """Import a scan file (or take its arrays ``data``) and bring it to metres / Z up (detected unless given)."""
    data = read_scan_file(path) if data is None else data
    vertices, frame = normalize_scan(data["vertices"], data["faces"], units, up, Path(path).name)
    return ScanData.from_arrays({**data, "vertices": vertices}, frame)


BLEND_MAGIC = (b"BLENDER", b"\x1f\x8b", b"\x28\xb5\x2f\xfd")  # plain, gzip- or zstd-compressed


def check_result_blend(path, role: str = "result") -> Path:
    """``path`` if it is a .blend file (checked by its first bytes, before Blender opens it);
    UsageError naming ``role`` otherwise."""
    path = Path(path)
    if path.suffix.lower() != ".blend" or not path.is_file():
        raise UsageError(f"{path}: give a {role} .blend (as written by register --out X.blend)")
    with open(path, "rb") as fh:
        head = fh.read(8)
    if not head.startswith(BLEND_MAGIC):
        raise UsageError(f"{path.name} is not a .blend file (it does not start with 'BLENDER'): the wrong file, or "
                         "a corrupt one")
    return path


def open_result_blend(path: Path, plan: FilePlan) -> None:
    """Open a checked result .blend; the files it links become inputs of ``plan`` (protected)."""
    from ..blender.io import open_blend, open_file_inputs

    open_blend(path)
    for role, linked in open_file_inputs():
        protect_more(plan, role, [linked])


def check_files(reads: list[tuple[str, object]], writes: list[tuple[str, object]]) -> None:
    """UsageError-like refusal (``core.io_guard``) when one of ``writes`` (role, path) is one of
    ``reads`` (files, or folders whose files are read): for the commands without a file plan
    of their own (train, learned-bench, bench)."""
    plan = FilePlan()
    for role, path in reads:
        if path and Path(path).is_dir():
            plan.read(f"file of {role}", *(p for p in Path(path).rglob("*") if p.is_file()))
        else:
            plan.read(role, path)
    for role, path in writes:
        plan.write(role, path)
    plan.check()


def check_output_file(path: Path | str, overwrite: bool, what: str = "output") -> Path:
    """``path`` if a file may be written there: not a folder, not an existing file (unless
    ``overwrite``), in an existing, writable folder. Else UsageError, before any work."""
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{what} {path} is a folder: give a file name")
    if path.exists() and not overwrite:
        raise UsageError(f"{path} exists: pass --overwrite to replace it")
    folder = path.parent
    if not folder.is_dir():
        raise UsageError(f"output folder {folder} does not exist: create it first")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise UsageError(f"cannot write into {folder}: {exc.strerror or type(exc).__name__}") from None
    return path


def check_preview_file(path: Path | str, overwrite: bool) -> Path:
    """``path`` if a preview PNG may be written there (``check_output_file``); that it is no
    input and no other output of the run is the run's ``FilePlan``'s to check."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise UsageError(f"preview {path.name}: use a .png file")
    return check_output_file(path, overwrite, "preview")


def write_all(last: tuple[Path, Callable[[Path], None]] | None, others: list[tuple[Path, Callable[[Path], None]]]
              ) -> None:
    """Write several files all or nothing: ``others`` (path, write(path)) under temporary
    names beside them, then ``last`` (its writer is atomic itself, e.g. ``export_objects``)
    at its own path, then the others renamed into place. On failure no new file is left."""
    staged: list[tuple[Path, Path]] = []
    last_existed = last is not None and last[0].exists()
    try:
        for path, write in others:
            check_destination(path)
            tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
            staged.append((tmp, path))
            write(tmp)
        if last is not None:
            last[1](last[0])
        try:
            for tmp, path in staged:
                check_destination(path)
                os.replace(tmp, path)
        except OSError:
            if last is not None and not last_existed:
                last[0].unlink(missing_ok=True)
            raise
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def guarding_open_files(role: str | None = None, output=None):
    """For the operators: the open .blend and the files it links are inputs while the block
    runs (``core.io_guard``); ``output`` (with its ``role``) is refused first if it is one."""
    from ..blender.io import open_file_inputs

    plan = FilePlan()
    for what, path in open_file_inputs():
        plan.read(what, path)
    plan.write(role or "output", output)
    plan.check()
    with protecting(plan):
        yield plan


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
    except OSError as exc:
        raise UsageError(f"cannot read landmarks {path}: {exc.strerror or type(exc).__name__}") from None
    except ValueError as exc:
        raise UsageError(f"cannot read landmarks {path}: not valid JSON ({exc})") from None
    where = f"landmarks {Path(path).name}"
    try:
        if isinstance(data, dict):
            check_version(data, LANDMARKS_VERSION, where)
        if isinstance(data, dict) and isinstance(data.get("landmarks"), dict):
            check_keys(data, LANDMARKS_RECORD_KEYS, where)  # a saved OUT_landmarks.json
            data = data["landmarks"]
    except JSONFormatError as exc:
        raise UsageError(str(exc)) from None
    if not isinstance(data, dict):
        raise UsageError(f"{where}: expected a JSON object {{bone name: [x, y, z]}}")
    out = {}
    for name, value in data.items():
        if name == "version":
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


def fit_file(scan_path, out_path, body_kind: str = "anny", smplx_model=None, units: str = "auto", up: str = "auto",
             facing: str = "auto", landmarks_path=None, overwrite: bool = False, progress=console_progress,
             keypoints: str = "auto", exclude_attribute: str | None = None) -> dict:
    """Fit the body to a scan file and save the parameters (the formats Load Body Parameters
    reads) and, when keypoints are detected, ``<out>_landmarks.json`` beside them.
    ``exclude_attribute``: scan faces marked by that vertex attribute are not fitted. No
    output may be an input (``core.io_guard``), whatever ``overwrite`` says."""
    out_path = Path(out_path)
    suffix = out_path.suffix.lower()
    if suffix not in (".json", ".npz", ".pkl"):
        raise UsageError(f"parameters file {out_path.name}: use .json (or .npz / .pkl for SMPL-X)")
    if suffix != ".json" and body_kind != "smplx":
        raise UsageError(f"parameters file {out_path.name}: {body_kind} parameters are saved as .json "
                         "(.npz / .pkl hold SMPL-X keys: --body smplx)")
    check_output_file(out_path, overwrite, "parameters file")
    lm_path = landmarks_output(out_path, keypoints, overwrite)
    plan = read_scan_inputs(FilePlan(), scan_path).read("--landmarks", landmarks_path)
    plan.read("SMPL-X model file", *smplx_inputs(smplx_model))
    plan.write("--out", out_path).write("landmarks file", lm_path)
    plan.check()
    with protecting(plan):
        landmarks = load_landmarks(landmarks_path)
        body, _ = prepare_body(body_kind, smplx_model)
        check_landmark_names(landmarks, body, Path(landmarks_path).name if landmarks_path else "")
        data = read_scan_file(scan_path, exclude_attribute)
        check_landmarks_near(landmarks, data["vertices"], Path(landmarks_path).name if landmarks_path else "")
        fit = fit_scan_arrays(data["vertices"], data["faces"], body, units, up, facing, landmarks, progress,
                              keypoints, Path(scan_path).name)
        files = [(out_path, lambda p: save_body_params(p, fit.params, body))]
        if lm_path is not None:
            files.append((lm_path, landmarks_writer(fit, body)))
        write_all(None, files)
    out = {"params": str(out_path), "fit": fit_report(fit)}
    if exclude_attribute:
        out["excluded_faces"] = data["excluded_faces"]
    if lm_path is not None:
        out["landmarks"] = str(lm_path)
    return out


def smplx_inputs(smplx_model) -> list[Path]:
    """The SMPL-X files a body of ``smplx_model`` (file or folder) reads: the model file(s) and
    ``smplx_uv.obj`` beside them."""
    if not smplx_model:
        return []
    p = Path(smplx_model).expanduser()
    folder = p if p.is_dir() else p.parent
    return ([p] if p.is_file() else sorted(folder.glob("SMPLX_*.npz"))) + [folder / "smplx_uv.obj"]


def output_sidecars(out_path: Path, texture_name: str | None) -> list[Path]:
    """The files an exporter writes beside ``out_path``: an OBJ's .mtl and texture PNG, a
    .gltf's .bin and texture PNG (``texture_name``: the result's image name, or None)."""
    import bpy

    ext = out_path.suffix.lower()
    png = [out_path.parent / f"{bpy.path.clean_name(texture_name)}.png"] if texture_name else []
    if ext == ".obj":
        return [out_path.with_suffix(".mtl"), *png]
    if ext == ".gltf":
        return [out_path.with_suffix(".bin"), *png]
    return []


def register_plan(scan_path, out_path: Path, params_path, lm_path, report_path, body_params, landmarks,
                  smplx_model, settings, sdf=None, econ=None, econ_name=None, preview_path=None) -> FilePlan:
    """What ``register`` reads and writes (``core.io_guard``): refused before any work when an
    output is an input."""
    from ..core.inputs.econ import ReconstructionError, find_reconstruction

    plan = FilePlan()
    if scan_path is not None:
        read_scan_inputs(plan, scan_path)
    if econ is not None:
        try:
            found = find_reconstruction(econ, econ_name)
            plan.read("--econ file", found.mesh, found.params, found.body_mesh)
        except ReconstructionError:
            pass  # said when the folder is read
    plan.read("--sdf grid", sdf).read("--body-params", body_params).read("--landmarks", landmarks)
    plan.read("SMPL-X model file", *smplx_inputs(smplx_model))
    if settings is not None:
        plan.read("--completion-weights", settings.completion.weights).read("--refine-weights",
                                                                           settings.refine_weights)
    stem = Path(scan_path).stem if scan_path is not None else None
    texture = f"{stem}_shert_texture" if stem else None
    plan.write("--out", out_path).write("--out's sidecar", *output_sidecars(out_path, texture))
    plan.write("fitted parameters file", params_path).write("landmarks file", lm_path)
    plan.write("--report", report_path).write("--preview", preview_path)
    return plan


def check_t_connect(settings: RegistrationSettings | None, st: SubTemplate) -> None:
    """UsageError for a ``--t-connect`` (minimum sampled piece, in template faces) that no piece
    can reach: the template has fewer faces than that."""
    t_connect = None if settings is None else settings.sns.t_connect
    if t_connect is not None and t_connect >= len(st.faces):
        raise UsageError(f"--t-connect {t_connect}: the {st.body.name} template has only {len(st.faces):,} faces, so "
                         f"every sampled piece would be culled; use a value well below that (default "
                         f"{DEFAULT_T_CONNECT})")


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


def register_file(scan_path: str | Path | None, out_path: str | Path, body_kind: str = "anny",
                  smplx_model: str | Path | None = None, body_params: str | Path | None = None,
                  report_path: str | Path | None = None, settings: RegistrationSettings | None = None,
                  units: str = "auto", up: str = "auto", overwrite: bool = False, progress=console_progress,
                  texture_resolution: int = 1024, fit_mode: str = "auto", facing: str = "auto",
                  landmarks=None, keypoints: str = "auto", sdf=None, sdf_mesh: bool = False,
                  sdf_voxel: float = inputs.DEFAULT_SDF_VOXEL, econ=None, econ_name: str | None = None,
                  refit: int | None = None, exclude_attribute: str | None = None,
                  preview_path: str | Path | None = None) -> dict:
    """Register one scan file and write OUT (.blend/.glb/.obj/.fbx), ``OUT_params.json``
    (and ``OUT_landmarks.json`` with the keypoint detector) when the body was fitted, and
    optionally a report and a preview PNG (``core.preview.result_picture``: scan, result and
    the scan coloured by its distance to the result, front and back).

    The target SNS casts onto is the scan mesh; with ``sdf`` an SDF grid file instead (metres,
    Z up; ``scan_path`` may then be None), with ``sdf_mesh`` the scan turned into an SDF grid
    of ``sdf_voxel`` metres. ``refit``: fit <-> SNS rounds (None: ``REFIT_ROUNDS`` when the body
    is fitted here, else 0: given parameters are kept as they are). ``econ``: an ECON / ICON output folder (its mesh and SMPL-X
    parameters, no fitting; ``core.econ``). ``exclude_attribute``: scan faces marked by that vertex
    attribute (> 0.5; ``core.scan_mask``) are left out of the fit and of SNS. Every input and output is checked first (nothing
    is written when any is wrong, and no output may be an input, ``core.io_guard``); then arrays (read, fit, register,
    texture), then Blender objects for the result only (the body armature and the result mesh; no scan object);
    the files are written last, all or none (``write_all``)."""
    from ..blender.io import export_objects, reset_scene
    from . import scene

    out_path = Path(out_path)
    if out_path.suffix.lower() not in OUTPUT_SUFFIXES:
        raise UsageError(f"output {out_path.name}: use one of {', '.join(OUTPUT_SUFFIXES)}")
    check_output_file(out_path, overwrite)
    if econ is not None and body_params is not None:
        raise UsageError("--econ brings its own SMPL-X parameters: drop --body-params")
    if exclude_attribute is not None and (econ is not None or sdf is not None):
        raise UsageError("--exclude-attribute needs a scan mesh (SCAN or --sdf-mesh), not --sdf / --econ")
    fitting = body_params is None and econ is None
    if fitting and fit_mode != "auto":
        raise UsageError("no --body-params given and --fit none: pass body parameters matched to the scan")
    params_path = out_path.with_name(out_path.stem + "_params.json") if fitting else None
    lm_path = None
    if params_path is not None:
        check_output_file(params_path, overwrite, "fitted parameters file")
        lm_path = landmarks_output(params_path, keypoints, overwrite)
    if report_path is not None:
        report_path = check_output_file(report_path, overwrite, "report")
    if preview_path is not None:
        preview_path = check_preview_file(preview_path, overwrite)
    plan = register_plan(scan_path, out_path, params_path, lm_path, report_path, body_params, landmarks,
                         smplx_model, settings, sdf, econ, econ_name, preview_path)
    plan.check()
    with protecting(plan):  # from here on no writer may replace an input
        landmark_points = load_landmarks(landmarks)
        if settings is not None and settings.refine_iterations > 0:
            from .learned import make_refiner

            make_refiner(settings.refine_weights)  # a missing / bad weights file fails here, before the fit (cached)
        index_before = index_builds()
        grid = None
        if sdf is not None:
            grid, units, up = inputs.read_sdf_grid(sdf), "m", "Z"
            scan_path = scan_path or sdf
        body, st = prepare_body(body_kind, smplx_model)
        check_t_connect(settings, st)
        check_landmark_names(landmark_points, body, Path(landmarks).name if landmarks else "")
        fit = None
        if econ is not None:
            progress(0.0, f"loading the reconstruction in {econ}")
            scan, params, source = inputs.read_reconstruction(econ, body, econ_name)
            scan_path = source.mesh
        else:
            params = None if body_params is None else load_body_params(body_params, body)
            progress(0.0, f"loading {Path(scan_path).name}")
            raw = read_scan_file(scan_path, exclude_attribute) if grid is None else inputs.sdf_scan_arrays(grid)
            check_landmarks_near(landmark_points, raw["vertices"], Path(landmarks).name if landmarks else "")
            if params is None:
                progress(0.01, "no --body-params: fitting the body to the scan")
                fit = fit_scan_arrays(raw["vertices"], raw["faces"], body, units, up, facing, landmark_points, progress,
                                      keypoints, Path(scan_path).name)
                params = fit.params
                scan = ScanData.from_arrays({**raw, "vertices": fit.frame.apply(raw["vertices"])}, fit.frame)
            else:
                scan = load_scan(scan_path, units, up, raw)
        for note in params.notes + scan.frame.notes:
            progress(0.02, note)
        target = None
        if grid is not None or sdf_mesh:
            progress(0.03, "target: the SDF grid" if grid is not None else f"target: the scan as an SDF ({sdf_voxel} m voxels)")
            target = inputs.implicit_target(grid, scan.vertices, scan.faces, sdf_voxel)
        settings = copy.deepcopy(settings or RegistrationSettings())
        settings.refit_rounds = (REFIT_ROUNDS if fitting else 0) if refit is None else int(refit)
        try:
            registered = register_scan(scan, st, params, settings, texture_resolution, progress, target=target,
                                       texture_async=True)  # made while the rig and the result object are built
        except CoverageError as exc:
            if fit is None:
                raise
            problem = orientation_problem(body, scan.vertices, scan.faces, fit.frame)
            raise ScanError(problem or exc.explain("the fitted body does not match the scan: check the fit's warnings "
                                                   "above (facing, limbs), or pass --landmarks or --body-params")
                            ) from None
        params = registered.result.params  # refined by the fit <-> SNS rounds
        try:
            reset_scene()
            rig = scene.posed_body_rig(body_kind, str(smplx_model or ""), params)
        except Exception:
            registered.discard()
            raise
        texture = scene.TextureOptions(texture_resolution, pack=out_path.suffix.lower() != ".obj",
                                       directory=str(out_path.parent))
        scene.make_result_object(registered, rig, Path(scan_path).stem, texture=texture, settings=settings)
        report = build_report(registered.result, len(scan.faces), (scan.vertices, scan.faces), "scan", scan.frame,
                              repairs=scan.repairs, index_builds_before=index_before)
        report["target"] = "sdf_grid" if grid is not None else "mesh_as_sdf" if sdf_mesh else "mesh"
        if exclude_attribute is not None:
            report["excluded"] = {"attribute": exclude_attribute, "faces": int(raw["excluded_faces"])}
        if econ is not None:
            report["reconstruction"] = {"kind": source.kind, "mesh": str(source.mesh), "params": str(source.params)}
        if params.notes:
            report["params_notes"] = list(params.notes)
        if fit is not None:
            report["fit"] = fit_report(fit)
        others = []
        if params_path is not None:
            others.append((params_path, lambda p: save_body_params(p, params, body)))
        if lm_path is not None and fit is not None:
            others.append((lm_path, landmarks_writer(fit, body)))
        if report_path is not None:
            others.append((report_path, lambda p: p.write_text(json.dumps(report, indent=1))))
        if preview_path is not None:
            progress(0.98, f"drawing {preview_path.name}")
            picture = result_picture(scan.vertices, scan.faces, registered.result, report["metrics"],
                                     scan_target=scan.target)  # the scan's BVH (a mesh target's SNS built it)
            others.append((preview_path, lambda p: write_png(p, picture)))
        write_all((out_path, lambda p: export_objects([rig], p)), others)
        if params_path is not None:
            progress(1.0, f"fitted body parameters saved to {params_path.name}")
        return report
