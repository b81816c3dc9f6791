"""The quick path of ``io.import_mesh_file`` for a plain binary triangle PLY
(``core.inputs.ply_triangles``): the arrays Blender's PLY importer and ``mesh_arrays`` would
give, without making a Blender mesh. Colours go through Blender's own conversion: the
importer turns sRGB bytes into linear floats and ``color_srgb`` turns them back, so a byte
reads as a float a little off b / 255; the 256 values (and alpha's) are read once per
process by importing a 256-vertex PLY (``colour_table``)."""
from __future__ import annotations

import tempfile
from functools import lru_cache
from pathlib import Path

import bpy
import numpy as np

from ..core.inputs.ply_triangles import read_ply_triangles
from .data_snapshot import data_snapshot, remove_created_since


def quick_ply(path: Path, with_texture: bool) -> dict | None:
    """``import_mesh_file``'s dict for ``path`` (checked), or None where the importer is needed
    (a layout it would change, or colours whose table Blender could not give)."""
    data = read_ply_triangles(path)
    if data is None:
        return None
    out = dict(vertices=data["vertices"], faces=data["faces"], corner_uvs=None, vertex_colors=None)
    raw = data["colour_bytes"]
    if raw is not None:
        try:
            table = colour_table()
        except (RuntimeError, StopIteration, IndexError):  # no table from Blender: its importer reads the file
            return None
        colours = np.ones((len(raw), 4))
        for k in range(raw.shape[1]):
            colours[:, k] = table[k if k < 3 else 3][raw[:, k]]
        out["vertex_colors"] = colours
    if with_texture:
        out.update(texture_image=None, texture_uvs=None)
    return out


@lru_cache(maxsize=1)
def colour_table() -> np.ndarray:
    """(4, 256) float64: what Blender's PLY importer and ``color_srgb`` make of a red, green,
    blue and alpha byte 0..255 (read from Blender itself)."""
    values = np.arange(256, dtype=np.uint8)
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex 256\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
            "element face 0\nproperty list uchar int vertex_indices\nend_header\n")
    rec = np.zeros(256, [("p", "<f4", 3), ("c", "u1", 4)])
    rec["p"][:, 0] = np.arange(256)
    rec["c"] = values[:, None]
    if bpy.context.object is not None and bpy.context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")  # as import_mesh_file does before an importer
    view_layer = bpy.context.view_layer
    selected = {o.name for o in bpy.context.selected_objects}
    active = view_layer.objects.active.name if view_layer.objects.active is not None else None
    before = data_snapshot()
    with tempfile.TemporaryDirectory(prefix="shert-ply-") as tmp:
        path = Path(tmp) / "colours.ply"
        path.write_bytes(head.encode() + rec.tobytes())
        try:
            bpy.ops.wm.ply_import(filepath=str(path), forward_axis="Y", up_axis="Z")
            mesh = next(o for o in bpy.data.objects if o not in before["objects"]).data
            attr = mesh.color_attributes.active_color or mesh.color_attributes[0]
            buf = np.empty(len(attr.data) * 4, dtype=np.float32)
            attr.data.foreach_get("color_srgb", buf)
            x = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
            mesh.vertices.foreach_get("co", x)
        finally:
            remove_created_since(before)
            for o in view_layer.objects:  # the user's selection and active object as they were
                o.select_set(o.name in selected)
            view_layer.objects.active = view_layer.objects.get(active) if active else None
    byte = x.reshape(-1, 3)[:, 0].astype(np.int64)  # the importer keeps the vertex order; checked anyway
    table = np.empty((4, 256))
    table[:, byte] = buf.reshape(-1, 4).T.astype(np.float64)
    return table


__all__ = ["colour_table", "quick_ply"]
