"""End-to-end workflows shared by the command line and the Blender operators:
load a scan file, register it, write the result and a report; the demo; the benchmark.

Everything here runs inside Blender (or with the ``bpy`` module): files go through
Blender's own importers and exporters.
"""
from __future__ import annotations

import json
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .core import metrics
from .core.body import BodyModel, load_body_model
from .core.params import BodyParams, load_body_params, save_body_params
from .core.pipeline import Registrar, RegistrationResult, RegistrationSettings
from .core.scan_checks import ScanFrame, normalize_scan
from .core.subtemplate import SubTemplate, build_subtemplate

OUTPUT_SUFFIXES = (".blend", ".glb", ".gltf", ".obj", ".fbx")


class UsageError(ValueError):
    """Bad command-line input (one line, no traceback)."""


def console_progress(fraction: float, message: str) -> None:
    """Progress line on stderr (background mode has no progress bar)."""
    print(f"[shert {100 * fraction:5.1f}%] {message}", file=sys.stderr, flush=True)


@dataclass
class LoadedScan:
    """A scan file's content in metres, Z up: vertices (S, 3), faces (T, 3), colors (S, 4)
    sRGB or None, texture_image (H, W, 4) sRGB and texture_uvs (T, 3, 2) or None."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    frame: ScanFrame
    texture_image: np.ndarray | None = None
    texture_uvs: np.ndarray | None = None


def load_scan(path: Path | str, units: str = "auto", up: str = "auto") -> LoadedScan:
    """Import a scan file through Blender and bring it to metres / Z up."""
    from .blender.io import import_mesh_file

    data = import_mesh_file(Path(path), with_texture=True)
    vertices, frame = normalize_scan(data["vertices"], data["faces"], units, up)
    return LoadedScan(vertices, np.asarray(data["faces"]), data.get("vertex_colors"), frame,
                      data.get("texture_image"), data.get("texture_uvs"))


def prepare_body(kind: str = "anny", smplx_model: str | Path | None = None, gender: str = "neutral"
                 ) -> tuple[BodyModel, SubTemplate]:
    from . import bodies

    body = bodies.get_body(kind, str(smplx_model or ""), gender)
    return body, bodies.get_subtemplate(body)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def build_report(result: RegistrationResult, scan_faces: int, reference: tuple[np.ndarray, np.ndarray],
                 reference_name: str, frame: ScanFrame | None = None, n_points: int = 50_000) -> dict:
    """report.json content: sizes, timings, metrics against ``reference`` (V, F)."""
    st = result.subtemplate
    m = metrics.registration_metrics(result.posed_vertices, st.faces, reference[0], reference[1],
                                     result.hole_mask, n_points=n_points)
    template_quality = metrics.mesh_quality(result.template_posed, st.faces)
    report = {
        "body_model": st.body.name,
        "template_vertices": int(st.n_vertices),
        "template_faces": int(len(st.faces)),
        "scan_faces": int(scan_faces),
        "timings": {k: round(float(v), 4) for k, v in result.timings.items()},
        "sns_timings": {k: round(float(v), 4) for k, v in result.sns_timings.items()},
        "metrics_reference": reference_name,
        "metrics": {
            "p2s_cm": m["p2s_cm"], "chamfer_cm": m["chamfer_cm"], "chamfer_cm_outside_holes": m["chamfer_cm_outside_holes"],
            "g_avg": m["g_avg"], "theta_lt30_pct": m["theta_lt30_pct"],
            "hole_fraction": float(result.hole_fraction),
        },
        "template_quality": template_quality,
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }
    if frame is not None:
        report["scan_frame"] = {"units": frame.units, "up": frame.up, "notes": frame.notes}
    return report


def write_outputs(objects, out_path: Path) -> None:
    from .blender.io import export_objects

    export_objects(objects, out_path)


def fit_scan_arrays(raw_vertices: np.ndarray, faces: np.ndarray, body: BodyModel, units: str = "auto",
                    up: str = "auto", facing: str = "auto", landmarks: dict | None = None, progress=console_progress):
    """Automatic body fitting (needs torch). Returns the FitResult (params in the scan's
    normalised frame: ``result.frame.apply(raw_vertices)``)."""
    try:
        from .core.fitting import fit_body
    except ImportError as exc:
        raise UsageError(f"automatic body fitting needs PyTorch ({exc}): install torch==2.13.0 (see the README) "
                         "or pass --body-params") from None
    result = fit_body(raw_vertices, faces, body, units=units, up=up, facing=facing, landmarks=landmarks,
                      progress=progress)
    for warning in result.warnings:
        progress(1.0, f"fit: {warning}")
    return result


def fit_report(fit) -> dict:
    return {"score": round(float(fit.score), 3), "warnings": list(fit.warnings),
            "frame": {"units": fit.frame.units, "up": fit.frame.up, "scale": fit.frame.scale},
            "timings": {k: round(float(v), 3) for k, v in fit.timings.items()}}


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
    from .blender.io import import_mesh_file

    out_path = Path(out_path)
    if out_path.suffix.lower() not in (".json", ".npz", ".pkl"):
        raise UsageError(f"parameters file {out_path.name}: use .json (or .npz / .pkl for SMPL-X)")
    if out_path.exists() and not overwrite:
        raise UsageError(f"{out_path} exists: pass --overwrite to replace it")
    body, _ = prepare_body(body_kind, smplx_model)
    data = import_mesh_file(Path(scan_path))
    fit = fit_scan_arrays(data["vertices"], data["faces"], body, units, up, facing, load_landmarks(landmarks_path),
                          progress)
    save_body_params(out_path, fit.params, body)
    return {"params": str(out_path), "fit": fit_report(fit)}


def register_scene(scan_vertices: np.ndarray, scan_faces: np.ndarray, scan_colors, body_kind: str,
                   smplx_model, params: BodyParams, settings: RegistrationSettings | None, name: str,
                   progress=console_progress, texture=None, scan_image=None, scan_uvs=None):
    """The buttons' path from arrays: a scan object (with its vertex colours or image
    texture), a body armature posed by ``params``, then ``scene_ops.register_objects``.
    Returns (rig, result object, scan object, result)."""
    from . import scene_ops
    from .blender.material import make_texture_material
    from .blender.mesh import new_mesh_object, set_vertex_colors

    scan_obj = new_mesh_object(name, scan_vertices, scan_faces, scan_uvs if scan_image is not None else None)
    if scan_colors is not None:
        set_vertex_colors(scan_obj, scan_colors)
    if scan_image is not None:
        make_texture_material(scan_obj, scan_image, f"{name}_texture", pack=True)
    rig = scene_ops.add_body(body_kind, str(smplx_model or ""), "neutral", with_mesh=False)
    scene_ops.apply_params(rig, params)
    obj, result = scene_ops.register_objects(scan_obj, rig, settings, progress, texture=texture)
    return rig, obj, scan_obj, result


def register_file(scan_path: str | Path, out_path: str | Path, body_kind: str = "anny",
                  smplx_model: str | Path | None = None, body_params: str | Path | None = None,
                  report_path: str | Path | None = None, settings: RegistrationSettings | None = None,
                  units: str = "auto", up: str = "auto", overwrite: bool = False, progress=console_progress,
                  texture_resolution: int = 1024, fit_mode: str = "auto", facing: str = "auto",
                  landmarks=None) -> dict:
    """Register one scan file and write OUT (.blend/.glb/.obj/.fbx) and optionally a report."""
    from . import scene_ops
    from .blender.io import export_objects, reset_scene
    from .blender.result import remove_objects

    out_path = Path(out_path)
    if out_path.suffix.lower() not in OUTPUT_SUFFIXES:
        raise UsageError(f"output {out_path.name}: use one of {', '.join(OUTPUT_SUFFIXES)}")
    if out_path.exists() and not overwrite:
        raise UsageError(f"{out_path} exists: pass --overwrite to replace it")
    if not out_path.parent.exists():
        raise UsageError(f"output folder {out_path.parent} does not exist")
    body, st = prepare_body(body_kind, smplx_model)
    fit = None
    if body_params is None:
        if fit_mode != "auto":
            raise UsageError("no --body-params given and --fit none: pass body parameters matched to the scan")
        from .blender.io import import_mesh_file

        progress(0.0, f"loading {Path(scan_path).name}")
        raw = import_mesh_file(Path(scan_path), with_texture=True)
        progress(0.01, "no --body-params: fitting the body to the scan")
        fit = fit_scan_arrays(raw["vertices"], raw["faces"], body, units, up, facing, load_landmarks(landmarks),
                              progress)
        params = fit.params
        scan = LoadedScan(fit.frame.apply(raw["vertices"]), np.asarray(raw["faces"]), raw.get("vertex_colors"),
                          fit.frame, raw.get("texture_image"), raw.get("texture_uvs"))
        params_path = out_path.with_name(out_path.stem + "_params.json")
        save_body_params(params_path, params, body)
        progress(0.02, f"fitted body parameters saved to {params_path.name}")
    else:
        params = load_body_params(body_params, body)
        progress(0.0, f"loading {Path(scan_path).name}")
        scan = load_scan(scan_path, units, up)
    for note in scan.frame.notes:
        progress(0.02, note)
    reset_scene()
    texture = scene_ops.TextureOptions(texture_resolution, pack=out_path.suffix.lower() != ".obj",
                                       directory=str(out_path.parent))
    rig, obj, scan_obj, result = register_scene(scan.vertices, scan.faces, scan.colors, body_kind, smplx_model,
                                                params, settings, Path(scan_path).stem, progress, texture,
                                                scan.texture_image, scan.texture_uvs)
    report = build_report(result, len(scan.faces), (scan.vertices, scan.faces), "scan", scan.frame)
    if fit is not None:
        report["fit"] = fit_report(fit)
    remove_objects([scan_obj])
    export_objects([rig], out_path)
    if report_path:
        Path(report_path).write_text(json.dumps(report, indent=1))
    return report


def demo(out_dir: str | Path, seed: int = 0, scan_triangles: int = 200_000, fit: bool = True,
         progress=console_progress) -> dict:
    """The whole chain on a synthetic scan of the embedded body: scan -> automatic fit ->
    registration -> rigged, textured result. Writes result.blend, result.glb, preview.png,
    report.json and body_params.json (the fitted parameters) in ``out_dir``. With
    ``fit=False`` the scan's true body parameters are used instead of fitting."""
    from .core.subjects import make_subject
    from .blender.io import export_objects, reset_scene
    from .blender.render import render_preview

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    body, st = prepare_body("anny")
    progress(0.0, f"virtual scanner: {scan_triangles} triangles, seed {seed}")
    t = time.perf_counter()
    subject = make_subject(body, seed=seed, scan_triangles=scan_triangles)
    scan_s = time.perf_counter() - t
    scan_vertices, params, fit_result = subject.scan.vertices, subject.params, None
    if fit:
        fit_result = fit_scan_arrays(subject.scan.vertices, subject.scan.faces, body, progress=progress)
        scan_vertices, params = fit_result.frame.apply(subject.scan.vertices), fit_result.params
    reset_scene()
    rig, obj, scan_obj, result = register_scene(scan_vertices, subject.scan.faces, subject.scan.colors,
                                                "anny", None, params, None, "demo_scan", progress)
    progress(0.9, "metrics against the ground truth")
    gt = fit_result.frame.apply(subject.gt_vertices) if fit_result else subject.gt_vertices
    report = build_report(result, len(subject.scan.faces), (gt, subject.gt_faces), "ground_truth")
    report["timings"]["virtual_scan_s"] = round(scan_s, 3)
    if fit_result is not None:
        report["fit"] = fit_report(fit_result)
        report["fit"].update(fit_accuracy(body, subject.params, fit_result, subject.scan.vertices, subject.scan.faces))
    progress(0.95, "writing result.blend, result.glb, preview.png")
    export_objects([rig, scan_obj], out / "result.blend")
    export_objects([rig], out / "result.glb")
    hole_colours = np.where(result.hole_mask[:, None], [[0.85, 0.15, 0.1]], [[0.75, 0.75, 0.78]])
    render_preview(out / "preview.png", [(scan_obj, None), (obj, texture_vertex_colours(obj)), (obj, hole_colours)])
    save_body_params(out / "body_params.json", result.params, body)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    return report


def fit_accuracy(body: BodyModel, true_params: BodyParams, fit, scan_vertices, scan_faces) -> dict:
    """Joint position error (cm; the main body joints) and scan-to-fitted-body P2S (cm,
    before SNS) of a fit against known true parameters (raw scan frame)."""
    from .core.fitting.priors import joint_indices

    ji = joint_indices(body)
    true_joints = body.pose(true_params.shape, true_params.pose).joints[ji]
    fitted = body.pose(fit.params.shape, fit.params.pose)
    fitted_joints = fit.frame.invert(fitted.joints[ji])
    err = 100.0 * np.linalg.norm(fitted_joints - true_joints, axis=1)
    p2s = metrics.p2s_cm(scan_vertices, scan_faces, fit.frame.invert(fitted.vertices), body.faces, n_points=20_000)
    return {"joint_error_mean_cm": round(float(err.mean()), 3), "joint_error_max_cm": round(float(err.max()), 3),
            "p2s_scan_to_body_cm": round(float(p2s), 3)}


def texture_vertex_colours(obj) -> np.ndarray | None:
    """(N, 4) sRGB colours of a result's texture at its vertices (for previews), or None."""
    from .blender.material import image_pixels
    from .blender.mesh import mesh_arrays
    from .core.uvmap import resample_to_vertices

    images = [n.image for m in obj.data.materials if m and m.node_tree for n in m.node_tree.nodes
              if n.type == "TEX_IMAGE" and n.image is not None]
    if not images:
        return None
    data = mesh_arrays(obj, world=False)
    return resample_to_vertices(image_pixels(images[0]), data["faces"], data["corner_uvs"], len(data["vertices"]))


WALKTHROUGH_POSE = {  # bone: world-axis rotation (radians) for the re-posed render (visible from the front)
    "upperarm01.L": (0.0, -1.9, 0.0), "lowerarm01.L": (0.0, -0.4, 0.0), "upperarm01.R": (0.0, 0.35, 0.0),
    "lowerarm01.R": (0.0, 0.9, 0.0), "upperleg01.L": (0.0, -0.35, 0.0), "lowerleg01.L": (0.0, 0.5, 0.0),
    "neck01": (0.0, 0.25, 0.0), "spine01": (0.0, 0.1, 0.0),
}


def walkthrough(out_dir: str | Path, seed: int = 0, progress=console_progress) -> dict:
    """Renders for the README: the registration (scan | textured result | hole mask) and the
    result re-posed by Blender's armature next to its levels of detail."""
    from . import scene_ops
    from .blender.armature import set_pose
    from .blender.io import reset_scene
    from .blender.render import render_preview
    from .core import lbs
    from .core.body import Pose
    from .core.subjects import make_subject

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    body, _ = prepare_body("anny")
    subject = make_subject(body, seed=seed, scan_triangles=200_000)
    reset_scene()
    rig, obj, scan_obj, result = register_scene(subject.scan.vertices, subject.scan.faces, subject.scan.colors,
                                                "anny", None, subject.params, None, "scan", progress)
    colours = texture_vertex_colours(obj)
    holes = np.where(result.hole_mask[:, None], [[0.85, 0.15, 0.1]], [[0.75, 0.75, 0.78]])
    times = {"register_render_s": render_preview(out / "walkthrough_register.png",
                                                 [(scan_obj, None), (obj, colours), (obj, holes)])}
    lods = scene_ops.make_lods(obj)
    frames = body.rest_frames(result.params.shape)
    rot = result.params.pose.rotations.copy()
    for name, world in WALKTHROUGH_POSE.items():
        j = body.bone_index(name)
        rot[j] = lbs.matrix_to_rotvec(frames[j, :3, :3].T @ lbs.rotvec_to_matrix(np.asarray(world)) @ frames[j, :3, :3])
    set_pose(rig, Pose(rot, result.params.pose.translation), body.bone_names)
    items = [(obj, colours)] + [(lod, colours[: len(lod.data.vertices)]) for lod in lods]
    times["posed_render_s"] = render_preview(out / "walkthrough_posed.png", items)
    return {"images": sorted(p.name for p in out.glob("walkthrough_*.png")), **times}


def bench(json_path: str | Path | None = None, scan_triangles: int = 520_000, seed: int = 1,
          progress=console_progress) -> dict:
    """SNS and registration timings for the embedded sub-template against a large synthetic
    scan, plus Blender's Shrinkwrap on the same pair for comparison."""
    from .core.subjects import make_subject
    from .core.sns import MeshTarget, run_sns, SNSTemplate
    from .core.mesh_ops import vertex_normals

    t = time.perf_counter()
    body = load_body_model("anny")
    load_body_s = time.perf_counter() - t
    t = time.perf_counter()
    build_subtemplate(body, use_cache=False)
    subtemplate_build_s = time.perf_counter() - t
    build_subtemplate(body)  # make sure the cache exists
    t = time.perf_counter()
    st = build_subtemplate(body)
    subtemplate_cached_s = time.perf_counter() - t
    progress(0.0, f"building a {scan_triangles}-triangle synthetic scan")
    subject = make_subject(body, seed=seed, scan_triangles=scan_triangles)
    scan = subject.scan
    params = subject.params
    posed = st.pose(params.shape, params.pose)
    normals = vertex_normals(posed.vertices, st.faces)
    star = st.pose(params.shape, body.star_pose(params.shape)).vertices
    template = SNSTemplate(st.faces, star, vertex_normals(star, st.faces), face_edges=st.face_edges)
    progress(0.3, "timing SNS (BVH build + rays + both cullings + components)")
    sns_runs = []
    for _ in range(3):
        t = time.perf_counter()
        target = MeshTarget(scan.vertices, scan.faces)
        run_sns(target, posed.vertices, normals, template=template, height=float(np.ptp(posed.rest_vertices[:, 2])))
        sns_runs.append(time.perf_counter() - t)
    progress(0.5, "timing the whole registration (fresh registrar, no file I/O)")
    t = time.perf_counter()
    Registrar(st).register(scan.vertices, scan.faces, params)
    register_s = time.perf_counter() - t
    progress(0.8, "timing Blender Shrinkwrap on the same pair")
    from .blender.shrinkwrap import time_shrinkwrap

    shrink_s = time_shrinkwrap(posed.vertices, st.faces, scan.vertices, scan.faces)
    out = {
        "sns_s": round(min(sns_runs), 4),
        "sns_runs_s": [round(x, 4) for x in sns_runs],
        "register_s": round(register_s, 4),
        "shrinkwrap_s": round(shrink_s, 4),
        "sns_over_shrinkwrap": round(min(sns_runs) / shrink_s, 3),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "template_vertices": int(st.n_vertices),
        "scan_faces": int(len(scan.faces)),
        "load_body_s": round(load_body_s, 4),
        "subtemplate_build_s": round(subtemplate_build_s, 4),
        "subtemplate_cached_s": round(subtemplate_cached_s, 4),
    }
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=1))
    return out
