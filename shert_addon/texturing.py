"""Scene-level texturing of a registration result, shared by the operator and the command line:
pick the scan's colour source, transfer it into the result's UV layout, inpaint the rest,
and show it through a material on the result object."""
from __future__ import annotations

import numpy as np

from .blender.material import make_texture_material, scan_texture
from .blender.mesh import mesh_arrays
from .core.pipeline import RegistrationResult
from .core.texture import inpaint, neutral_texture, transfer_texture

TEXTURE_SOURCE_KEY = "shert_texture_source"  # custom property: "image", "vertex_colors" or "none"


def scan_arrays_of(scan_obj) -> dict:
    """``mesh_arrays`` of a scan object (world space, after modifiers) plus its image texture:
    texture_image (H, W, 4) sRGB, row 0 = top, and texture_uvs (M, 3, 2), both None without one."""
    data = mesh_arrays(scan_obj, world=True, evaluated=True)
    tex = scan_texture(scan_obj, evaluated=True)
    data["texture_image"] = None if tex is None else tex["image"]
    data["texture_uvs"] = None if tex is None else tex["corner_uvs"]
    return data


def colour_source(scan: dict) -> str:
    """"image" (a texture image with UVs), "vertex_colors" (not all white: an all-white
    attribute is taken for an importer's placeholder) or "none"."""
    if scan.get("texture_image") is not None and scan.get("texture_uvs") is not None:
        return "image"
    colors = scan.get("vertex_colors")
    if colors is not None and len(colors) and not np.all(np.asarray(colors)[:, :3] >= 0.999):
        return "vertex_colors"
    return "none"


def result_texture(result: RegistrationResult, scan: dict, resolution: int = 1024,
                   max_distance: float = 0.01) -> tuple[np.ndarray, np.ndarray, str]:
    """Full (R, R, 3) float32 sRGB texture of ``result`` from ``scan`` (arrays in the frame of
    ``result.posed_vertices``): transferred where the scan lies within ``max_distance`` m,
    inpainted elsewhere; neutral skin without scan colour. Returns (texture, known (R, R)
    bool, source as in :func:`colour_source`)."""
    source = colour_source(scan)
    if source == "none":
        return neutral_texture(resolution), np.zeros((resolution, resolution), bool), source
    colours = dict(scan_image=scan["texture_image"], scan_corner_uvs=scan["texture_uvs"]) if source == "image" \
        else dict(scan_vertex_colors=scan["vertex_colors"])
    st = result.subtemplate
    texture, known = transfer_texture(result.posed_vertices, st.faces, st.corner_uvs, scan["vertices"],
                                      scan["faces"], resolution=resolution, max_distance=max_distance, **colours)
    return inpaint(texture, known), known, source


def apply_texture(result_obj, result: RegistrationResult, scan: dict, resolution: int = 1024, pack: bool = True,
                  directory=None):
    """Texture ``result_obj`` (the mesh built from ``result``) from ``scan`` (dict of arrays as from
    :func:`scan_arrays_of` / ``io.import_mesh_file(..., with_texture=True)``, vertices in the
    SAME frame as ``result.posed_vertices``: the caller converts). Image (scan texture) wins
    over vertex colours; no colour gives flat neutral skin. The material's image is packed
    (``pack``) or saved as a PNG in ``directory``. Returns the Blender image."""
    texture, _, source = result_texture(result, scan, int(resolution))
    _, image = make_texture_material(result_obj, texture, f"{result_obj.name}_texture", pack=pack,
                                     directory=directory)
    result_obj[TEXTURE_SOURCE_KEY] = source
    return image
