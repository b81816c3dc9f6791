"""Diffusion repaint of a result's texture (``core.diffusion``), for the operator: read the
texture and the region to repaint on the main thread, run the model in the worker thread
(progress, cancel), write the texture back on the main thread. A failure or a cancel
happens before anything is written, so the texture stays as it was.

Regions: ``painted`` (the mask image ``<result>_repaint_mask`` the user painted white in
Texture Paint; see :func:`add_mask_image`), ``all`` (text-only: the whole texture)."""
from __future__ import annotations

import numpy as np

from ..blender.material import image_named, image_pixels, mask_image, scan_texture
from ..core.texture.diffusion import DiffusionOptions, check_weights, repaint
from .errors import UsageError

MASK_SUFFIX = "_repaint_mask"
REGIONS = ("painted", "all")


def options(prompt: str = "", negative_prompt: str = "", seed: int = 0, steps: int = 30, strength: float = 1.0
            ) -> DiffusionOptions:
    """The repaint options the operator and the command line pass (checked)."""
    opts = DiffusionOptions(prompt=prompt, negative_prompt=negative_prompt, seed=int(seed), steps=int(steps),
                            strength=float(strength))
    opts.check()
    return opts


def texture_node(obj):
    """The Image Texture node of ``obj``'s active material that shows an image (its colour
    linked), or None (cheap: for the operators' polls)."""
    mat = obj.active_material if obj is not None and obj.type == "MESH" else None
    if mat is None or mat.node_tree is None:
        return None
    return next((node for node in mat.node_tree.nodes if node.type == "TEX_IMAGE" and node.image is not None
                 and node.outputs["Color"].is_linked), None)


def _texture_node(obj):
    """The result material's Image Texture node feeding Base Color, or UsageError."""
    mat = obj.active_material if obj is not None and obj.type == "MESH" else None
    if mat is None or mat.node_tree is None:
        raise UsageError("select a textured SHERT result (it has no material)")
    node = texture_node(obj)
    if node is None:
        raise UsageError(f"{obj.name}: no image texture to repaint")
    return node


def add_mask_image(obj):
    """Create (or reuse) the black mask image ``<result>_repaint_mask`` at the texture's size,
    as an unconnected Image Texture node of the result's material made active, so Texture
    Paint paints into it. Returns the image."""
    tex = _texture_node(obj)
    return mask_image(obj.name + MASK_SUFFIX, tuple(tex.image.size), node_near=tex)


def _mask_of(obj, region: str, shape) -> np.ndarray:
    if region == "all":
        return np.ones(shape, bool)
    img = image_named(obj.name + MASK_SUFFIX)
    if img is None:
        raise UsageError(f"{obj.name}: paint a repaint mask first (Paint Repaint Mask), or choose Whole Texture")
    m = image_pixels(img)[..., 0] > 0.5
    if m.shape != shape:
        raise UsageError(f"{img.name}: the mask is {m.shape[1]}x{m.shape[0]}, the texture {shape[1]}x{shape[0]}")
    if not m.any():
        raise UsageError(f"{img.name}: nothing painted (paint white where the texture is to be repainted)")
    return m


def prepare_repaint(obj, weights_folder, options: DiffusionOptions, region: str = "painted"):
    """Main thread: check the weights folder, read the texture and the region. Returns the job
    ``work(progress) -> texture`` for the worker thread (no bpy in it)."""
    if region not in REGIONS:
        raise UsageError(f"region {region!r}: choose one of {', '.join(REGIONS)}")
    options.check()
    weights = check_weights(weights_folder)
    node = _texture_node(obj)
    texture = image_pixels(node.image)[..., :3].copy()
    mask = _mask_of(obj, region, texture.shape[:2])

    def work(progress):
        progress(0.0, "loading the diffusion models")
        return repaint(texture, mask, weights, options, progress)

    return work


def apply_repaint(obj, texture: np.ndarray) -> None:
    """Main thread: write ``texture`` (R, R, 3) sRGB into the result's texture image (same size)."""
    node = _texture_node(obj)
    img = node.image
    w, h = img.size
    if texture.shape[:2] != (h, w):
        raise UsageError(f"{img.name}: the texture changed size while repainting")
    rgba = np.concatenate([np.clip(texture, 0, 1), np.ones(texture.shape[:2] + (1,), np.float32)], axis=2)
    img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], np.float32).ravel())
    img.update()
    if img.packed_file is not None or not img.filepath:
        img.pack()
    else:
        img.save()


def current_texture(obj) -> np.ndarray | None:
    """(R, R, 3) sRGB of the result's texture, or None (for checks)."""
    tex = scan_texture(obj)
    return None if tex is None else tex["image"][..., :3]
