"""A range that follows the cloth: SNS cast again, farther, where the samples around a hole
already lie near the range's edge.

SNS looks ``query_range`` (5.9 cm for a 1.7 m body) along each template normal. Where the
cloth stands farther off the fitted body (a crouch stretches a jacket off the back), SNS
samples scattered islands near the range's edge and misses the rest; the completion fills
between them centimetres inside the cloth. Here the body's holes whose sampled neighbours
(``rings`` rings) lie at least ``edge`` x the range off the body are cast again with the range
``factor`` x longer, together with those neighbours (so the new faces connect to the sampled
ones and pass SNS's culling), and a new sample is kept only at a hole and only where it is as
smooth as ``max_roughness_mm`` against its sampled neighbours. Pure numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..mesh_ops import dilate_vertex_mask
from .parts import sample_roughness


@dataclass
class ReachSettings:
    """edge: share of the range the sampled neighbours' mean |d| must reach; factor: the longer
    range / the first; rings: the neighbourhood (edge rings) looked at and cast with the hole;
    max_roughness_mm: the smoothness a new sample needs; labels: the parts it applies to;
    passes: how many times (each reaches ``rings`` rings past the last one's samples)."""

    edge: float = 0.6
    factor: float = 1.8
    rings: int = 4
    max_roughness_mm: float = 3.0
    labels: tuple[str, ...] = ("body",)
    passes: int = 3  # each pass reaches ``rings`` rings past the last one's samples
    t_connect: int = 30  # the recast's smallest kept component (faces): its cast set is small islands


def near_edge_holes(displacement: np.ndarray, valid: np.ndarray, adjacency: sp.csr_matrix, on: np.ndarray,
                    query_range: float, s: ReachSettings) -> np.ndarray:
    """(N,) bool holes of ``on`` whose sampled vertices within ``s.rings`` rings lie on average at
    least ``s.edge * query_range`` (metres) off the body."""
    v = np.asarray(valid, np.float64)
    a = np.where(valid, np.abs(displacement), 0.0).astype(np.float64)
    reach = adjacency + sp.identity(adjacency.shape[0], format="csr")
    for _ in range(s.rings):
        v, a = reach @ v, reach @ a
    mean = a / np.maximum(v, 1e-12)
    return on & ~np.asarray(valid, bool) & (v > 0) & (mean >= s.edge * query_range)


def reach_further(run, displacement: np.ndarray, valid: np.ndarray, adjacency: sp.csr_matrix, on: np.ndarray,
                  query_range: float, settings: ReachSettings | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """(displacement (N,), valid (N,), new samples) with the near-edge holes of ``on`` (N,) bool
    sampled again at ``settings.factor`` x ``query_range``, ``settings.passes`` times at most.
    ``run(cast_mask, query_range) -> (d, valid)`` casts SNS on the vertices of ``cast_mask``
    with that range."""
    s = settings or ReachSettings()
    d, ok, count = displacement, np.asarray(valid, bool), 0
    for _ in range(s.passes):
        holes = near_edge_holes(d, ok, adjacency, on, query_range, s)
        if not holes.any():
            break
        cast = dilate_vertex_mask(holes, adjacency, s.rings) & on
        d_new, v_new = run(cast, s.factor * query_range)
        take = v_new & holes
        rough = sample_roughness(np.where(take, d_new, d), ok | take, adjacency)
        take &= ~(rough > s.max_roughness_mm / 1000.0)  # NaN (no sampled neighbour) passes: an island's own
        if not take.any():
            break
        d, ok, count = np.where(take, d_new, d), ok | take, count + int(take.sum())
    return np.asarray(d, displacement.dtype), ok, count
