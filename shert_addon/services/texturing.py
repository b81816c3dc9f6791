"""Scene-level texturing, shared by the operator and the command line: read a scan
object's colour source, and show a result's texture (``core.texture.texture_from_scan``)
through a material on the result object."""
from __future__ import annotations

import numpy as np

from ..blender.material import make_texture_material, scan_texture
from ..blender.mesh import GROUP_VALUES, group_as_attribute, mesh_arrays
from ..core.inputs.scan_geometry import check_volume_surface
from ..core.inputs.scan_mask import EXCLUDE_NAME, apply_exclusion
from ..blender.volume import volume_mesh_arrays

TEXTURE_SOURCE_KEY = "shert_texture_source"  # custom property: "image", "vertex_colors" or "none"


def scan_arrays_of(scan_obj) -> dict:
    """How every operator reads a scan object: ``mesh_arrays`` in world space AFTER its
    modifiers (what the viewport shows), plus its image texture: texture_image (H, W, 4)
    sRGB, row 0 = top, and texture_uvs (M, 3, 2), both None without one. A Volume object gives
    its surface (``blender.volume``: Volume to Mesh), without colours. Faces painted in the
    exclusion mask (vertex group or attribute ``SHERT exclude``, ``core.scan_mask``) are left
    out; ``notes`` says how many."""
    if scan_obj.type == "VOLUME":
        data = volume_mesh_arrays(scan_obj)
        check_volume_surface(data["vertices"], data["faces"], data.pop("source_area"), f"volume {scan_obj.name!r}")
        return {**data, "texture_image": None, "texture_uvs": None}
    with group_as_attribute(scan_obj, EXCLUDE_NAME) as is_group:  # the exclusion mask: a vertex group ...
        data = mesh_arrays(scan_obj, world=True, evaluated=True, values=GROUP_VALUES if is_group else EXCLUDE_NAME)
    tex = scan_texture(scan_obj, evaluated=True)
    data["texture_image"] = None if tex is None else tex["image"]
    data["texture_uvs"] = None if tex is None else tex["corner_uvs"]
    return apply_exclusion(data, EXCLUDE_NAME)  # ... or an attribute: those faces are left out


def apply_texture(result_obj, texture: np.ndarray, source: str, pack: bool = True, directory=None):
    """Show ``texture`` (R, R, 3) sRGB on ``result_obj`` through a material; the image is
    packed (``pack``) or saved as a PNG in ``directory``. Records ``source`` ("image",
    "vertex_colors" or "none") on the object. Returns the Blender image."""
    _, image = make_texture_material(result_obj, texture, f"{result_obj.name}_texture", pack=pack,
                                     directory=directory)
    result_obj[TEXTURE_SOURCE_KEY] = source
    return image
