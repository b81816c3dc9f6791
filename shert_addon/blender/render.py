"""Headless preview images: objects side by side, front view, Workbench engine.

Rendering happens in a temporary scene holding evaluated copies of the objects (poses
and modifiers applied), so the user's scene and meshes are left untouched.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import bpy
import numpy as np

from .mesh import set_vertex_colors

DEFAULT_GREY = (0.8, 0.8, 0.8)


def _copy_evaluated(obj, depsgraph, scene):
    """A new object in ``scene`` with the world-space evaluated mesh of ``obj``."""
    ob_eval = obj.evaluated_get(depsgraph)
    me = bpy.data.meshes.new_from_object(ob_eval, preserve_all_data_layers=True, depsgraph=depsgraph)
    me.transform(ob_eval.matrix_world)
    me.shade_smooth()  # a preview reads better smooth (the copy only)
    copy = bpy.data.objects.new(f"preview {obj.name}", me)
    scene.collection.objects.link(copy)
    return copy


def _apply_colour(copy, colour) -> None:
    """None: keep the mesh's colour attribute (else grey); (3|4,): one colour; (N, 3|4): per vertex."""
    n = len(copy.data.vertices)
    if colour is None:
        if len(copy.data.color_attributes):
            return
        colour = DEFAULT_GREY
    colour = np.asarray(colour, dtype=np.float32)
    if colour.ndim == 1:
        colour = np.broadcast_to(colour, (n, len(colour)))
    set_vertex_colors(copy, colour, name="preview colour")


def _bounds(objs) -> np.ndarray:
    """(len, 2, 3) world bounding boxes of mesh objects whose data is already in world space."""
    out = []
    for o in objs:
        co = np.empty(len(o.data.vertices) * 3, dtype=np.float32)
        o.data.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3) if len(co) else np.zeros((1, 3), np.float32)
        out.append([co.min(0), co.max(0)])
    return np.asarray(out, dtype=np.float64)


def _layout(copies, offsets, gap: float) -> np.ndarray:
    """Shift copies along X: given offsets as they are, None ones left to right after the
    previous object. Returns the bounds after shifting."""
    bounds = _bounds(copies)
    cursor = None
    for i, (o, off) in enumerate(zip(copies, offsets)):
        if off is None:
            off = 0.0 if cursor is None else cursor + gap - bounds[i, 0, 0]
        o.location.x = off
        bounds[i, :, 0] += off
        cursor = bounds[i, 1, 0]
    return bounds


def _frame(scene, bounds, resolution, margin: float = 1.08):
    """Orthographic front camera (looking along +Y) framing the bounds, plus a sun."""
    lo, hi = bounds[:, 0].min(0), bounds[:, 1].max(0)
    centre, size = (lo + hi) / 2, np.maximum(hi - lo, 1e-3)
    aspect = resolution[0] / resolution[1]
    cam_data = bpy.data.cameras.new("preview camera")
    cam_data.type = "ORTHO"
    # the ortho scale spans the image's longer side
    wide = max(size[0], size[2] * aspect) if aspect >= 1 else max(size[0] / aspect, size[2])
    cam_data.ortho_scale = margin * wide
    cam_data.clip_end = 2.0 * size[1] + 10.0
    cam = bpy.data.objects.new("preview camera", cam_data)
    cam.location = (centre[0], lo[1] - size[1] - 5.0, centre[2])
    cam.rotation_euler = (math.pi / 2, 0.0, 0.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    sun = bpy.data.objects.new("preview sun", bpy.data.lights.new("preview sun", "SUN"))
    sun.rotation_euler = (math.radians(50), 0.0, math.radians(-30))
    scene.collection.objects.link(sun)
    return cam, sun


def _setup(scene, path: Path, resolution, background) -> None:
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x, scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.filepath = str(path)
    scene.view_settings.view_transform = "Standard"
    shading = scene.display.shading
    shading.light = "STUDIO"
    shading.color_type = "VERTEX"
    shading.show_cavity = False
    world = bpy.data.worlds.new("preview world")
    world.color = background
    scene.world = world


def render_preview(path, items, resolution=(1200, 800), background=(0.92, 0.92, 0.92),
                   gap: float | None = None) -> float:
    """Render a front view of objects side by side to a PNG at ``path``.

    items: (object, colour) or (object, offset_x, colour) tuples. colour: None (the
    object's colour attribute, else grey), an sRGB (3|4,) tuple, or (N, 3|4) per-vertex
    sRGB colours for the evaluated mesh. offset_x (metres) shifts an object along X;
    None places it right of the previous one with ``gap`` (default: 15 % of the tallest
    object). Returns the render time in seconds.
    """
    path = Path(path).with_suffix(".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    entries = [(it[0], None, it[1]) if len(it) == 2 else tuple(it) for it in items]
    if not entries:
        raise ValueError("nothing to render")
    depsgraph = bpy.context.evaluated_depsgraph_get()
    scene = bpy.data.scenes.new("SHERT preview")
    created = [scene]
    try:
        copies = [_copy_evaluated(obj, depsgraph, scene) for obj, _, _ in entries]
        created += copies + [c.data for c in copies]
        for copy, (_, _, colour) in zip(copies, entries):
            _apply_colour(copy, colour)
        heights = np.ptp(_bounds(copies)[:, :, 2], axis=1)
        bounds = _layout(copies, [off for _, off, _ in entries], 0.15 * heights.max() if gap is None else gap)
        cam, sun = _frame(scene, bounds, resolution)
        created += [cam, cam.data, sun, sun.data]
        _setup(scene, path, resolution, background)
        created.append(scene.world)
        start = time.perf_counter()
        bpy.ops.render.render(write_still=True, scene=scene.name)
        elapsed = time.perf_counter() - start
    finally:
        bpy.data.batch_remove(created)
        bpy.context.view_layer.update()  # resync the view layer after removing objects
    if not path.is_file():
        raise RuntimeError(f"the preview render wrote no image at {path}")
    return elapsed
