"""Texture materials: a result's texture as a Blender image + Principled material, and a
scan material's image read back as arrays.

Arrays are sRGB values in [0, 1] with row 0 = top (see core.uvmap); Blender images run
bottom to top, so rows are flipped on the way in and out. Textures are 8-bit sRGB images
(colorspace "sRGB"), whose ``pixels`` hold the sRGB values themselves.
"""
from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np

from ..core.inputs.io_guard import check_destination


def _rgba(texture: np.ndarray) -> np.ndarray:
    """(H, W, 4) float32 copy of an (H, W, 3|4) texture, alpha 1 where missing, clipped to [0, 1]."""
    tex = np.asarray(texture, dtype=np.float32)
    if tex.ndim != 3 or tex.shape[2] not in (3, 4):
        raise ValueError(f"expected a texture (H, W, 3|4), got {tex.shape}")
    if tex.shape[2] == 3:
        tex = np.concatenate([tex, np.ones(tex.shape[:2] + (1,), np.float32)], axis=2)
    return np.clip(tex, 0.0, 1.0)


def new_texture_image(texture: np.ndarray, name: str):
    """An 8-bit sRGB Blender image holding ``texture`` (H, W, 3|4) sRGB (rows flipped)."""
    tex = _rgba(texture)
    h, w = tex.shape[:2]
    img = bpy.data.images.new(name, width=w, height=h, alpha=True, float_buffer=False)
    img.colorspace_settings.name = "sRGB"
    img.pixels.foreach_set(np.ascontiguousarray(tex[::-1]).ravel())
    img.update()
    return img


def image_pixels(img) -> np.ndarray:
    """(H, W, 4) float32 sRGB pixels of a Blender image, row 0 = top.

    Byte images hold their stored values (sRGB for colorspace "sRGB"); float images
    (EXR/HDR) hold linear values, converted here to sRGB (unless "Non-Color")."""
    w, h = img.size
    buf = np.empty(w * h * img.channels, dtype=np.float32)
    img.pixels.foreach_get(buf)
    px = buf.reshape(h, w, img.channels)[::-1]
    if img.channels != 4:
        rgb = np.repeat(px[..., :1], 3, axis=2) if img.channels < 3 else px[..., :3]
        px = np.concatenate([rgb, np.ones((h, w, 1), np.float32)], axis=2)
    if img.is_float and img.colorspace_settings.name != "Non-Color":
        rgb = np.clip(px[..., :3], 0.0, None)
        px[..., :3] = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * rgb ** (1 / 2.4) - 0.055)
    return np.ascontiguousarray(px)


def mask_image(name: str, size: tuple[int, int], node_near=None):
    """The black image ``name`` of ``size`` (width, height), made (or remade at another size),
    for painting a mask: an unconnected Image Texture node of ``node_near``'s material (beside
    that node) shows it and is made active, so Texture Paint paints into it."""
    w, h = size
    img = bpy.data.images.get(name)
    if img is None or tuple(img.size) != (w, h):
        if img is not None:
            bpy.data.images.remove(img)
        img = bpy.data.images.new(name, w, h, alpha=False)
        img.generated_color = (0.0, 0.0, 0.0, 1.0)
    if node_near is not None:
        nodes = node_near.id_data.nodes
        node = next((n for n in nodes if n.type == "TEX_IMAGE" and n.image == img), None)
        if node is None:
            node = nodes.new("ShaderNodeTexImage")
            node.image = img
            node.location = (node_near.location.x, node_near.location.y - 300)
        nodes.active = node
    return img


def image_named(name: str):
    """The file's image of that name, or None."""
    return bpy.data.images.get(name)


def image_file_name(name: str) -> str:
    """The file name Blender gives an image called ``name`` when it saves it as a PNG."""
    return f"{bpy.path.clean_name(name)}.png"


def _save_png(img, directory, name: str) -> None:
    """Write ``img`` as ``<directory>/<name>.png`` and link it by path (relative to the .blend if saved)."""
    if directory is None:
        if not bpy.data.filepath:
            raise ValueError("pack=False needs a directory, or a saved .blend to put the PNG beside")
        directory = os.path.dirname(bpy.data.filepath)
    path = Path(directory).absolute() / image_file_name(name)  # Blender cannot save to a bare relative name
    check_destination(path, "texture image")
    img.filepath_raw = str(path)
    img.file_format = "PNG"
    img.save()
    img.filepath = bpy.path.relpath(str(path)) if bpy.data.filepath else str(path)
    img.source = "FILE"
    img.reload()


def make_texture_material(obj, texture: np.ndarray, name: str, pack: bool = True, directory=None):
    """Give mesh ``obj`` a material showing ``texture`` (R, R, 3|4) sRGB in its UV layout.

    Image Texture (8-bit sRGB image ``name``) -> Principled BSDF Base Color, looked up
    through a UV Map node naming the mesh's active UV layer; the material replaces the
    object's materials. ``pack`` packs the image into the .blend; otherwise it is saved
    as ``<directory>/<name>.png`` (default: beside the saved .blend) and linked by a
    relative path when the .blend is saved. Returns (material, image)."""
    if obj.type != "MESH":
        raise ValueError(f"{obj.name!r} is a {obj.type.lower()}, not a mesh")
    img = new_texture_image(texture, name)
    if pack:
        img.pack()
    else:
        _save_png(img, directory, name)
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # Blender < 5 creates materials without nodes
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = next((n for n in nodes if n.type == "BSDF_PRINCIPLED"), None) or nodes.new("ShaderNodeBsdfPrincipled")
    output = next((n for n in nodes if n.type == "OUTPUT_MATERIAL"), None) or nodes.new("ShaderNodeOutputMaterial")
    if not bsdf.outputs["BSDF"].links:
        links.new(bsdf.outputs["BSDF"], output.inputs["Surface"])
    tex = nodes.new("ShaderNodeTexImage")
    tex.image = img
    tex.interpolation = "Linear"
    tex.location = (bsdf.location.x - 320, bsdf.location.y)
    uv = nodes.new("ShaderNodeUVMap")
    uv.location = (tex.location.x - 220, tex.location.y)
    layer = obj.data.uv_layers.active
    if layer is not None:
        uv.uv_map = layer.name
    links.new(uv.outputs["UV"], tex.inputs["Vector"])
    links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    nodes.active = tex
    obj.data.materials.clear()
    obj.data.materials.append(mat)
    return mat, img


def _upstream_image_node(socket, depth: int = 8):
    """The first Image Texture node feeding ``socket`` (searching through other nodes), or None."""
    if depth <= 0 or not socket.is_linked:
        return None
    node = socket.links[0].from_node
    if node.type == "TEX_IMAGE" and node.image is not None:
        return node
    for inp in node.inputs:
        found = _upstream_image_node(inp, depth - 1)
        if found is not None:
            return found
    return None


def _corner_uvs(me, layer_name: str | None) -> np.ndarray | None:
    """(M, 3, 2) float32 UVs of UV layer ``layer_name`` (default: active) per triangle corner."""
    layer = me.uv_layers.get(layer_name) if layer_name else None
    layer = layer or me.uv_layers.active
    if layer is None:
        return None
    tris = me.loop_triangles
    loops = np.empty(len(tris) * 3, dtype=np.int32)
    tris.foreach_get("loops", loops)
    flat = np.empty(len(me.loops) * 2, dtype=np.float32)
    layer.uv.foreach_get("vector", flat)
    return flat.reshape(-1, 2)[loops].reshape(len(tris), 3, 2)


def scan_texture(obj, evaluated: bool = False):
    """The image texture of a scan object, or None.

    Looks through the object's materials for an Image Texture node feeding a Principled
    BSDF's Base Color (directly or through other nodes). Returns dict(image (H, W, 4)
    float32 sRGB, row 0 = top; corner_uvs (M, 3, 2) float32 of the UV layer that node
    uses (its UV Map node, else the active layer), in the triangle order of
    ``mesh_arrays``), or None without such a node or UVs. One image per object: the
    first material's that has one."""
    node = None
    for slot in obj.material_slots:
        mat = slot.material
        if mat is None or mat.node_tree is None:
            continue
        for bsdf in (n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED"):
            node = _upstream_image_node(bsdf.inputs["Base Color"])
            if node is not None:
                break
        if node is not None:
            break
    if node is None:
        return None
    uv_node = node.inputs["Vector"].links[0].from_node if node.inputs["Vector"].is_linked else None
    layer_name = uv_node.uv_map if uv_node is not None and uv_node.type == "UVMAP" else None
    if evaluated:
        ob_eval = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
        me = ob_eval.to_mesh()
        try:
            uvs = _corner_uvs(me, layer_name)
        finally:
            ob_eval.to_mesh_clear()
    else:
        uvs = _corner_uvs(obj.data, layer_name)
    if uvs is None:
        return None
    return dict(image=image_pixels(node.image), corner_uvs=uvs)
