"""The demo and the README's walkthrough renders: synthetic subjects through the same
services the buttons and the command line use (``python -m shert_addon demo|walkthrough``)."""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from ..core.metrics import measures as metrics
from ..core.body import BodyModel
from ..core.inputs.params import BodyParams, save_body_params
from ..core.registration.pipeline import RegistrationSettings
from ..core.registration.targets import index_builds
from ..services import scene
from ..services.errors import UsageError
from ..services.files import check_output_file, prepare_body, write_all
from ..services.register_command import REFIT_ROUNDS
from ..services.fitting import fit_scan_arrays
from ..services.progress import console_progress
from ..services.registration import build_report, fit_report


def register_scene(scan_vertices: np.ndarray, scan_faces: np.ndarray, scan_colors, body_kind: str,
                   smplx_model, params: BodyParams, settings: RegistrationSettings | None, name: str,
                   progress=console_progress, texture=None, scan_image=None, scan_uvs=None):
    """What an artist does in Blender, from arrays: a scan object (with its vertex colours or
    image texture), a body armature posed by ``params``, then Register
    (``scene.register_objects``). Returns (rig, result object, scan object, result)."""
    from ..blender.material import make_texture_material
    from ..blender.mesh import new_mesh_object, set_vertex_colors

    scan_obj = new_mesh_object(name, scan_vertices, scan_faces, scan_uvs if scan_image is not None else None)
    if scan_colors is not None:
        set_vertex_colors(scan_obj, scan_colors)
    if scan_image is not None:
        make_texture_material(scan_obj, scan_image, f"{name}_texture", pack=True)
    rig = scene.posed_body_rig(body_kind, str(smplx_model or ""), params)
    obj, result = scene.register_objects(scan_obj, rig, settings, progress, texture=texture)
    return rig, obj, scan_obj, result


DEMO_FILES = ("result.blend", "result.glb", "preview.png", "body_params.json", "report.json")


def demo(out_dir: str | Path, seed: int = 0, scan_triangles: int = 200_000, fit: bool = True,
         progress=console_progress, overwrite: bool = False) -> dict:
    """The whole chain on a synthetic scan of the embedded body: scan -> automatic fit ->
    registration -> rigged, textured result. Writes ``DEMO_FILES`` (result.blend,
    result.glb, preview.png, body_params.json: the fitted parameters, report.json) in
    ``out_dir``, all or none; existing ones only with ``overwrite``. With ``fit=False``
    the scan's true body parameters are used instead of fitting."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file: give a folder")
    top = out  # the outermost folder this run creates (removed again on failure), or None
    while not top.parent.exists():
        top = top.parent
    if out.exists():
        top = None
        for name in DEMO_FILES:
            check_output_file(out / name, overwrite)
    else:
        check_output_file(top, overwrite=False, what="output folder")  # its parent is writable
    try:
        out.mkdir(parents=True, exist_ok=True)
        return _demo(out, seed, scan_triangles, fit, progress)
    except BaseException:
        if top is not None:
            shutil.rmtree(top, ignore_errors=True)
        raise


def _demo(out: Path, seed: int, scan_triangles: int, fit: bool, progress) -> dict:
    from .subjects import make_subject
    from ..blender.io import export_objects, reset_scene
    from ..blender.render import render_preview

    body, st = prepare_body("anny")
    progress(0.0, f"virtual scanner: {scan_triangles} triangles, seed {seed}")
    t = time.perf_counter()
    subject = make_subject(body, seed=seed, scan_triangles=scan_triangles)
    scan_s = time.perf_counter() - t
    index_before = index_builds()  # the scan's indexes, not the virtual scanner's BVH of the body
    scan_vertices, params, fit_result = subject.scan.vertices, subject.params, None
    if fit:
        fit_result = fit_scan_arrays(subject.scan.vertices, subject.scan.faces, body, progress=progress)
        scan_vertices, params = fit_result.frame.apply(subject.scan.vertices), fit_result.params
    reset_scene()
    settings = RegistrationSettings(refit_rounds=REFIT_ROUNDS if fit else 0)  # as the command line after a fit
    rig, obj, scan_obj, result = register_scene(scan_vertices, subject.scan.faces, subject.scan.colors,
                                                "anny", None, params, settings, "demo_scan", progress)
    progress(0.9, "metrics against the ground truth")
    gt = fit_result.frame.apply(subject.gt_vertices) if fit_result else subject.gt_vertices
    report = build_report(result, len(subject.scan.faces), (gt, subject.gt_faces), "ground_truth",
                          index_builds_before=index_before)
    report["timings"]["virtual_scan_s"] = round(scan_s, 3)
    if fit_result is not None:
        report["fit"] = fit_report(fit_result)
        report["fit"].update(fit_accuracy(body, subject.params, fit_result, subject.scan.vertices, subject.scan.faces))
    progress(0.95, "writing result.blend, result.glb, preview.png")
    hole_colours = np.where(result.hole_mask[:, None], [[0.85, 0.15, 0.1]], [[0.75, 0.75, 0.78]])
    write_all((out / "result.blend", lambda p: export_objects([rig, scan_obj], p)), [
        (out / "result.glb", lambda p: export_objects([rig], p)),
        (out / "preview.png", lambda p: render_preview(p, [(scan_obj, None), (obj, texture_vertex_colours(obj)),
                                                           (obj, hole_colours)])),
        (out / "body_params.json", lambda p: save_body_params(p, result.params, body)),
        (out / "report.json", lambda p: p.write_text(json.dumps(report, indent=1)))])
    return report


def fit_accuracy(body: BodyModel, true_params: BodyParams, fit, scan_vertices, scan_faces) -> dict:
    """Joint position error (cm; the main body joints) and scan-to-fitted-body P2S (cm,
    before SNS) of a fit against known true parameters (raw scan frame)."""
    from ..core.fitting.priors import joint_indices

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
    from ..blender.material import image_pixels
    from ..blender.mesh import mesh_arrays
    from ..core.texture.uvmap import resample_to_vertices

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
    from ..blender.armature import set_pose
    from ..blender.io import reset_scene
    from ..blender.render import render_preview
    from ..core.body import lbs
    from ..core.body import Pose
    from .subjects import make_subject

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
    lods = scene.make_lods(obj)
    frames = body.rest_frames(result.params.shape)
    rot = result.params.pose.rotations.copy()
    for name, world in WALKTHROUGH_POSE.items():
        j = body.bone_index(name)
        rot[j] = lbs.matrix_to_rotvec(frames[j, :3, :3].T @ lbs.rotvec_to_matrix(np.asarray(world)) @ frames[j, :3, :3])
    set_pose(rig, Pose(rot, result.params.pose.translation), body.bone_names)
    items = [(obj, colours)] + [(lod, colours[: len(lod.data.vertices)]) for lod in lods]
    times["posed_render_s"] = render_preview(out / "walkthrough_posed.png", items)
    return {"images": sorted(p.name for p in out.glob("walkthrough_*.png")), **times}
