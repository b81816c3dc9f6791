"""Per-vertex quantities <-> low-resolution UV maps for the networks (numpy only).

A map of resolution R is made by rasterising at 2R (``uvmap.UVRaster``) and averaging each
2x2 block over its covered texels, so the thousands of sub-template vertices per texel are
anti-aliased rather than point-sampled. Images are (R, R) / (R, R, C), row 0 = top (the
``uvmap`` convention). Back to vertices: bilinear lookups restricted to each corner's UV
island at R (``uvmap.resample_to_vertices``).
"""
from __future__ import annotations

import numpy as np

from ..texture.uvmap import UVRaster, rasterize, resample_to_vertices

DISP_SCALE = 0.02  # metres: displacement is given to / predicted by the networks in these units


def _pool2(image: np.ndarray) -> np.ndarray:
    """(2R, 2R, C) -> (R, R, C) sums of 2x2 blocks."""
    h, w, c = image.shape
    return image.reshape(h // 2, 2, w // 2, 2, c).sum(axis=(1, 3))


class UVSampler:
    """One body topology's UV layout at one network resolution R.

    faces (M, 3), corner_uvs (M, 3, 2), n_vertices N. ``coverage`` (R, R) float32: the share
    of each texel's 2x2 fine texels that a face covers (0 = outside every island).
    """

    def __init__(self, faces: np.ndarray, corner_uvs: np.ndarray, n_vertices: int, resolution: int):
        self.faces = np.asarray(faces)
        self.corner_uvs = np.asarray(corner_uvs)
        self.n_vertices = int(n_vertices)
        self.resolution = int(resolution)
        self.fine = UVRaster.from_uvs(self.corner_uvs, 2 * self.resolution)
        self.coarse = UVRaster.from_uvs(self.corner_uvs, self.resolution)
        self.coverage = _pool2(self.fine.mask[..., None].astype(np.float32))[..., 0] / 4.0

    def to_uv(self, values: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Weighted texel means of per-vertex ``values`` (N,) or (N, C) with ``weights`` (N,)
        (default 1). Returns image (R, R, C) float32 (0 where no weight) and the weight share
        (R, R) float32 (mean weight over the fine texels, 0..1)."""
        v = np.asarray(values, np.float64).reshape(self.n_vertices, -1)
        w = np.ones(self.n_vertices) if weights is None else np.asarray(weights, np.float64)
        img, _ = rasterize(np.concatenate([v * w[:, None], w[:, None]], axis=1), self.faces, self.fine)
        pooled = _pool2(img.astype(np.float64))
        total = pooled[..., -1]
        mean = pooled[..., :-1] / np.maximum(total, 1e-12)[..., None]
        mean[total <= 1e-12] = 0.0
        return mean.astype(np.float32), (total / 4.0).astype(np.float32)

    def to_vertices(self, image: np.ndarray) -> np.ndarray:
        """Per-vertex values (N,) or (N, C) float64 read back from an (R, R) / (R, R, C) map."""
        return resample_to_vertices(image, self.faces, self.corner_uvs, self.n_vertices, self.coarse)


def completion_channels(sampler: UVSampler, star_vertices: np.ndarray, star_normals: np.ndarray,
                        displacement: np.ndarray, known: np.ndarray) -> dict[str, np.ndarray]:
    """The UV maps one completion sample is made of (canonical star pose, metres):
    ``disp`` (R, R) mean displacement / DISP_SCALE over the known vertices, ``known`` (R, R)
    known share 0..1, ``pos`` (R, R, 3) star positions minus their bounding-box centre,
    ``nrm`` (R, R, 3) star normals, ``coverage`` (R, R)."""
    known = np.asarray(known, bool)
    d = np.where(known, np.asarray(displacement, np.float64), 0.0) / DISP_SCALE
    disp, known_share = sampler.to_uv(d, known.astype(np.float64))
    centre = 0.5 * (star_vertices.min(axis=0) + star_vertices.max(axis=0))
    geom, _ = sampler.to_uv(np.concatenate([star_vertices - centre, star_normals], axis=1))
    cov = sampler.coverage
    share = np.where(cov > 0, known_share / np.maximum(cov, 1e-6), 0.0)
    return {"disp": disp[..., 0], "known": share.astype(np.float32), "pos": geom[..., :3], "nrm": geom[..., 3:],
            "coverage": cov}


N_COMPLETION_INPUTS = 12


def completion_input(hole: np.ndarray, disp: np.ndarray, pos: np.ndarray, nrm: np.ndarray,
                     coverage: np.ndarray) -> np.ndarray:
    """Network input (12, R, R) float32 (numpy, also works batched with a leading axis on
    every argument): hole mask H (1 = hole, covered texels only), holed displacement
    d (1 - H), holed positions (pos + nrm d DISP_SCALE)(1 - H), template normals, template
    positions, UV coverage. ``hole`` / ``disp`` / ``coverage`` (..., R, R); ``pos`` / ``nrm``
    (..., R, R, 3)."""
    inside = (coverage > 0).astype(np.float32)
    h = np.asarray(hole, np.float32) * inside
    keep = 1.0 - h
    holed_pos = (pos + nrm * (disp * DISP_SCALE)[..., None]) * keep[..., None]
    chans = [h[..., None], (disp * keep)[..., None], holed_pos, nrm, pos, inside[..., None]]
    x = np.concatenate(chans, axis=-1).astype(np.float32)
    return np.moveaxis(x, -1, -3)
