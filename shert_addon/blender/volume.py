"""Volume objects as registration targets. Blender's Python API cannot read a volume's
voxels, so the surface is taken the way Blender itself meshes it: a temporary mesh object
with a Volume to Mesh modifier (removed again). Works headless (``blender -b``, bpy module)."""
from __future__ import annotations

import bpy

from .mesh import _arrays

SCAN_TYPES = ("MESH", "VOLUME")  # object types Fit and Register take as the scan
VOLUME_THRESHOLD = 0.01  # density iso-value: a Mesh to Volume fog volume's boundary (within ~1 voxel)


def volume_mesh_arrays(volume_obj, threshold: float = VOLUME_THRESHOLD) -> dict:
    """The surface of a Volume object (after its modifiers, e.g. Mesh to Volume) at density
    ``threshold`` in world space: ``mesh_arrays``' dict (vertices (N, 3), faces (M, 3), no
    UVs or colours). Raises ValueError when the volume has no surface there."""
    me = bpy.data.meshes.new(f"{volume_obj.name}_shert_surface")
    tmp = bpy.data.objects.new(me.name, me)
    bpy.context.scene.collection.objects.link(tmp)
    try:
        mod = tmp.modifiers.new("volume_to_mesh", "VOLUME_TO_MESH")
        mod.object = volume_obj
        mod.threshold = threshold
        ev = tmp.evaluated_get(bpy.context.evaluated_depsgraph_get())
        surf = ev.to_mesh()
        try:
            data = _arrays(surf, ev.matrix_world)
        finally:
            ev.to_mesh_clear()
    finally:
        bpy.data.objects.remove(tmp)
        bpy.data.meshes.remove(me)
    if len(data["faces"]) == 0:
        raise ValueError(f"volume {volume_obj.name!r} has no surface at density {threshold}: give it a grid "
                         "(e.g. a Mesh to Volume modifier or a .vdb file)")
    data["corner_uvs"] = data["vertex_colors"] = None
    data["source_area"] = _source_area(volume_obj)
    return data


def _source_area(volume_obj) -> float | None:
    """Surface area (world space) of the mesh a Mesh to Volume modifier made the volume from."""
    from ..core.mesh_ops import face_areas

    for mod in volume_obj.modifiers:
        if mod.type == "MESH_TO_VOLUME" and getattr(mod, "object", None) is not None and mod.object.type == "MESH":
            ev = mod.object.evaluated_get(bpy.context.evaluated_depsgraph_get())
            me = ev.to_mesh()
            try:
                arrays = _arrays(me, ev.matrix_world)
            finally:
                ev.to_mesh_clear()
            return float(face_areas(arrays["vertices"], arrays["faces"]).sum()) if len(arrays["faces"]) else None
    return None
