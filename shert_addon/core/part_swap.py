"""Part substitution between two results of the same body model (same topology): the donor's
face and/or hands on the target, blended over a few vertex rings.

What moves is each result's offset from its own template (rest pose, its own shape), so the
donor's facial or hand detail lands on the target's head and hands at the target's size and
position: ``target_template + lerp(target_offset, donor_offset, w)``.

Pure numpy / scipy; never imports bpy.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

PART_GROUPS = {"face": ("face",), "hands": ("hand.L", "hand.R")}  # what --parts names -> body part labels
DEFAULT_RINGS = 6


class PartSwapError(ValueError):
    """Parts cannot be swapped (message says what to fix)."""


def part_weights(vertex_part: np.ndarray, part_labels: list[str], parts, adjacency: sp.spmatrix,
                 rings: int = DEFAULT_RINGS) -> np.ndarray:
    """(N,) float32 blend weight: 1 on the named parts (``PART_GROUPS`` keys), falling
    linearly to 0 over ``rings`` vertex rings outside them (``adjacency`` (N, N) sparse)."""
    unknown = [p for p in parts if p not in PART_GROUPS]
    if unknown or not parts:
        raise PartSwapError(f"parts {unknown or '(none)'}: choose from {', '.join(PART_GROUPS)}")
    labels = [part_labels.index(lab) for p in parts for lab in PART_GROUPS[p] if lab in part_labels]
    inside = np.isin(vertex_part, labels)
    if not inside.any():
        raise PartSwapError(f"the body model has no {' / '.join(parts)} part")
    w = inside.astype(np.float32)
    reached = inside.copy()
    a = adjacency.tocsr()
    for k in range(1, rings + 1):
        ring = (a @ reached.astype(np.float32) > 0) & ~reached
        w[ring] = 1.0 - k / (rings + 1.0)
        reached |= ring
    return w


def swap_offsets(target_rest: np.ndarray, target_template: np.ndarray, donor_rest: np.ndarray,
                 donor_template: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(N, 3) rest vertices: the target's template plus its offsets blended toward the donor's
    by ``weights`` (N,). All inputs (N, 3) metres in the same topology."""
    arrays = (target_rest, target_template, donor_rest, donor_template)
    if len({np.shape(a) for a in arrays}) != 1 or np.shape(weights) != (len(target_rest),):
        raise PartSwapError("the two results do not share one topology (different vertex counts): swap parts "
                            "between results of the same body model")
    t_off = np.asarray(target_rest, np.float64) - target_template
    d_off = np.asarray(donor_rest, np.float64) - donor_template
    w = np.asarray(weights, np.float64)[:, None]
    return target_template + (1.0 - w) * t_off + w * d_off


def blend_textures(target_image: np.ndarray, donor_image: np.ndarray, weights: np.ndarray, faces: np.ndarray,
                   corner_uvs: np.ndarray) -> np.ndarray:
    """The target's texture (H, W, C) with the donor's (same size and UV layout) blended in by
    the per-vertex ``weights`` (N,) rasterised in UV (faces (M, 3), corner_uvs (M, 3, 2))."""
    from .texture.uvmap import UVRaster, rasterize_vertex_mask

    if np.shape(target_image) != np.shape(donor_image) or target_image.shape[0] != target_image.shape[1]:
        raise PartSwapError(f"textures of {np.shape(target_image)} and {np.shape(donor_image)}: need two square "
                            "textures of one size")
    raster = UVRaster.from_uvs(corner_uvs, target_image.shape[0])
    w = rasterize_vertex_mask(weights, faces, raster, threshold=None)[..., None]
    return ((1.0 - w) * target_image + w * donor_image).astype(np.float32)
