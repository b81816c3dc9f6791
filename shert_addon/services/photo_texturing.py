"""Texture a registered result from photographs (``core.photo_texture``), for the operator and
the ``texture`` command: calibrated views from Blender cameras or a camera JSON, projected
with the occlusion test, unseen texels filled (``classical``: the seam-aware fill) or left
to the result's existing texture (``keep``). The texture is computed first and applied
last, so a failure leaves the result's texture as it was."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..blender.camera import camera_view, image_file_pixels
from ..blender.material import scan_texture
from ..blender.mesh import mesh_arrays
from ..core.texture.photo import CameraError, project_photos, read_cameras_json
from ..core.texture.fill import seam_aware_fill
from .errors import UsageError
from .texturing import apply_texture

INPAINT_MODES = ("classical", "keep", "diffusion")


def camera_objects(objects) -> list:
    """The camera objects among ``objects`` that carry a photograph."""
    from ..blender.camera import camera_image

    return [o for o in objects if o.type == "CAMERA" and camera_image(o) is not None]


def views_from_cameras(cameras) -> list:
    """[(image (H, W, 4) sRGB, Camera)] of Blender camera objects (each must carry an image)."""
    if not cameras:
        raise UsageError("no camera with a photograph: give each camera a background image (or the custom "
                         "property 'shert_image' = image file), or pass --cameras CAMERAS.json")
    return [camera_view(c) for c in cameras]


def views_from_json(cameras_json, images=None) -> list:
    """Views of a camera JSON (``core.photo_texture.read_cameras_json``); ``images`` (paths, in
    the cameras' order) replace the files the JSON names."""
    cams = read_cameras_json(cameras_json)
    if images:
        if len(images) != len(cams):
            raise UsageError(f"{len(images)} image(s) for {len(cams)} camera(s) in {Path(cameras_json).name}")
        paths = [str(p) for p in images]
    else:
        paths = [p for p, _ in cams]
        if any(p is None for p in paths):
            raise CameraError(f"{Path(cameras_json).name}: every camera needs \"image\" (a file beside the "
                              "JSON) unless --images are given")
    return [(image_file_pixels(p), cam) for p, (_, cam) in zip(paths, cams)]


def read_result_surface(result_obj, inpaint: str = "classical") -> dict:
    """What a photo texture reads of ``result_obj`` (main thread): its posed, world-space mesh
    and active UV map (vertices, faces, corner_uvs), and with ``inpaint="keep"`` its current
    texture (``old``: (H, W, 4) sRGB or None)."""
    if inpaint not in INPAINT_MODES:
        raise UsageError(f"--inpaint {inpaint}: choose one of {', '.join(INPAINT_MODES)}")
    if result_obj is None or result_obj.type != "MESH":
        raise UsageError("select a mesh (a SHERT result) to texture")
    data = mesh_arrays(result_obj, world=True, evaluated=True)
    if data["corner_uvs"] is None:
        raise UsageError(f"{result_obj.name}: the mesh has no UV map")
    old = scan_texture(result_obj) if inpaint == "keep" else None  # "diffusion": classical first, see texture_file
    return {"vertices": data["vertices"], "faces": data["faces"], "corner_uvs": data["corner_uvs"],
            "old": None if old is None else old["image"]}


def photo_texture_arrays(surface: dict, views, resolution: int = 1024, progress=None) -> dict:
    """Texture arrays of a surface (``read_result_surface``) from ``views``: dict(texture
    (R, R, 3) float32 sRGB, known (R, R) bool, seen_share, seconds). Unseen texels take the
    old texture when there is one of this size, else the seam-aware fill. Arrays only (no
    bpy), for a worker thread; ``progress(fraction, message)`` between the steps."""
    t = time.perf_counter()
    v, f, uv = surface["vertices"], surface["faces"], surface["corner_uvs"]
    if progress:
        progress(0.05, f"projecting {len(views)} photograph(s)")
    texture, known, _ = project_photos(v, f, uv, views, int(resolution))
    if not known.any():
        raise UsageError("no texel of the result is seen by the cameras: check that they look at it "
                         "(same frame as the scene, OpenCV axes in the JSON)")
    old = surface.get("old")
    if old is not None and old.shape[:2] == known.shape:
        texture = np.where(known[..., None], texture, old[..., :3]).astype(np.float32)
    else:
        if progress:
            progress(0.6, "filling the unseen texels")
        texture = seam_aware_fill(texture, known, f, uv, len(v))
    return dict(texture=texture, known=known, seen_share=float(known.mean()), seconds=time.perf_counter() - t)


def photo_texture(result_obj, views, resolution: int = 1024, inpaint: str = "classical") -> dict:
    """Texture arrays of ``result_obj`` (its posed, world-space mesh and active UV map) from
    ``views`` (``read_result_surface``, then ``photo_texture_arrays``). Nothing in the scene
    changes."""
    t = time.perf_counter()
    out = photo_texture_arrays(read_result_surface(result_obj, inpaint), views, resolution)
    out["seconds"] = time.perf_counter() - t
    return out


def photo_report(result_obj, views, resolution: int, inpaint: str, out: dict) -> dict:
    """The small report of a photo texture (``photo_texture_arrays``'s ``out``)."""
    return {"result": result_obj.name, "views": len(views), "resolution": int(resolution), "inpaint": inpaint,
            "seen_share_of_atlas": round(out["seen_share"], 4), "texture_s": round(out["seconds"], 3)}


def texture_from_photos(result_obj, views, resolution: int = 1024, inpaint: str = "classical",
                        pack: bool = True, directory=None) -> dict:
    """Compute (:func:`photo_texture`), then show the texture on ``result_obj`` (packed or saved
    as a PNG in ``directory``). Returns a small report."""
    out = photo_texture(result_obj, views, resolution, inpaint)
    apply_texture(result_obj, out["texture"], "photos", pack=pack, directory=directory)
    return photo_report(result_obj, views, resolution, inpaint, out)


def photo_paths(cameras_json, images=None) -> list[Path]:
    """The photographs a texture run reads: ``images`` (one per camera of the JSON), else the
    files the JSON names; checked that each exists and has pixels Blender reads."""
    from ..blender.camera import check_image_file

    if cameras_json is None:
        paths = [Path(p) for p in images or ()]
    else:
        cams = read_cameras_json(cameras_json)
        if images and len(images) != len(cams):
            raise UsageError(f"{len(images)} image(s) for {len(cams)} camera(s) in {Path(cameras_json).name}")
        if not images and any(p is None for p, _ in cams):
            raise CameraError(f"{Path(cameras_json).name}: every camera needs \"image\" (a file beside the "
                              "JSON) unless --images are given")
        paths = [Path(p) for p in images] if images else [Path(p) for p, _ in cams]
    for p in paths:
        check_image_file(p)
    return paths


def texture_file(result_path, out_path, images=None, cameras=None, inpaint: str = "classical",
                 resolution: int = 1024, overwrite: bool = False, repaint_region: str = "unseen",
                 weights=None, diffusion: dict | None = None, progress=None) -> dict:
    """The ``texture`` command: open result .blend ``result_path``, texture its result from
    photographs (``cameras`` JSON, else the file's cameras that carry images) and write the
    rig with it to ``out_path`` (texture packed). ``inpaint="diffusion"`` repaints the unseen
    texels (``repaint_region="unseen"``) or the whole texture (``"all"``, text-only: photographs
    optional, else the result's current texture) with the model in ``weights`` and the
    ``diffusion`` options (prompt, negative_prompt, seed, steps, strength). Everything is
    checked before any work (no output may be an input, ``core.io_guard``); the output is
    written last."""
    from ..blender.io import export_objects
    from ..blender.scene_query import all_objects, result_objects
    from ..core.inputs.io_guard import protecting
    from .files import open_result_blend

    result_path, out_path, opts, weights = _check_texture_options(result_path, out_path, images, cameras, inpaint,
                                                                  overwrite, repaint_region, weights, diffusion)
    plan = _texture_plan(result_path, out_path, cameras, images, weights if opts is not None else None)
    with protecting(plan):  # from here on no writer may replace an input
        open_result_blend(result_path, plan)
        results = result_objects(with_lods=False)
        if len(results) != 1:
            raise UsageError(f"{result_path}: expected one SHERT result, found {len(results)}")
        obj = results[0]
        file_cameras = camera_objects(all_objects())
        text_only = repaint_region == "all" and not cameras and not file_cameras
        report = {"result": obj.name, "inpaint": inpaint, "resolution": int(resolution)}
        texture, known = _base_texture(obj, text_only, cameras, images, file_cameras, resolution, inpaint, report)
        if opts is not None:
            texture = _repaint(texture, known, repaint_region, weights, opts, progress, report)
        apply_texture(obj, texture, "photos" if not text_only else str(obj.get("shert_texture_source", "none")))
        export_objects([obj.parent], out_path)
        return {"out": str(out_path), **report}


def _check_texture_options(result_path, out_path, images, cameras, inpaint, overwrite, repaint_region, weights,
                           diffusion) -> tuple:
    """(result, output, diffusion options or None, weights folder): every option checked first."""
    from ..core.texture.diffusion import check_weights
    from .files import OUTPUT_SUFFIXES, check_output_file, check_result_blend
    from .repaint import options as diffusion_options

    result_path, out_path = check_result_blend(result_path), Path(out_path)
    if out_path.suffix.lower() not in OUTPUT_SUFFIXES:
        raise UsageError(f"output {out_path.name}: use one of {', '.join(OUTPUT_SUFFIXES)}")
    check_output_file(out_path, overwrite)
    if images and not cameras:
        raise UsageError("--images need --cameras CAMERAS.json (their intrinsics and extrinsics)")
    if inpaint not in INPAINT_MODES:
        raise UsageError(f"--inpaint {inpaint}: choose one of {', '.join(INPAINT_MODES)}")
    if repaint_region not in ("unseen", "all"):
        raise UsageError(f"--repaint {repaint_region}: choose unseen or all")
    if repaint_region == "all" and inpaint != "diffusion":
        raise UsageError("--repaint all (text-only repaint) needs --inpaint diffusion")
    if inpaint != "diffusion":
        return result_path, out_path, None, weights
    return result_path, out_path, diffusion_options(**(diffusion or {})), check_weights(weights)


def _texture_plan(result_path, out_path, cameras, images, weights):
    """What ``texture`` reads and writes, checked: no output may be an input."""
    from ..core.inputs.io_guard import FilePlan

    plan = FilePlan().read("result", result_path).read("--cameras", cameras)
    plan.read("photograph", *photo_paths(cameras, images)).write("--out", out_path)
    if weights is not None:
        plan.read("file of the --weights folder", *(p for p in Path(weights).rglob("*") if p.is_file()))
    plan.check()
    return plan


def _base_texture(obj, text_only: bool, cameras, images, file_cameras, resolution, inpaint, report) -> tuple:
    """(texture (R, R, 3), known texels (R, R)) from the photographs, or the result's current
    texture for a text-only repaint (nothing known); ``report`` gains the views."""
    if text_only:
        old = scan_texture(obj)
        if old is None:
            raise UsageError(f"{obj.name}: no texture to repaint (give --cameras, or register with colours)")
        texture = old["image"][..., :3].copy()
        report.update(views=0)
        return texture, np.zeros(texture.shape[:2], bool)
    views = views_from_json(cameras, images) if cameras else views_from_cameras(file_cameras)
    out = photo_texture(obj, views, resolution, "keep" if inpaint == "keep" else "classical")
    report.update(views=len(views), seen_share_of_atlas=round(out["seen_share"], 4),
                  texture_s=round(out["seconds"], 3))
    return out["texture"], out["known"]


def _repaint(texture, known, region: str, weights, opts, progress, report) -> np.ndarray:
    """Diffusion repaint of the unseen texels (or all); ``report`` gains its figures."""
    import time

    from ..core.texture.diffusion import repaint

    t = time.perf_counter()
    mask = np.ones(texture.shape[:2], bool) if region == "all" else ~known
    texture = repaint(texture, mask, weights, opts, progress)
    report.update(repaint=region, diffusion_s=round(time.perf_counter() - t, 3), steps=opts.steps, seed=opts.seed)
    return texture
