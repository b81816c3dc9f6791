"""Midpoint subdivision that preserves the base vertex order (free levels of detail).

One level splits each triangle (a, b, c) into
``[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]`` where ``ab`` is the
midpoint of edge (a, b). The first N vertices of the result are the base
vertices; the midpoints follow in order of first appearance of their edge
(face-major). Face ``k`` of a level becomes faces ``4k .. 4k+3``.

Vertex attributes are carried by a sparse interpolation matrix ``P`` (N_sub, N):
``sub_values = P @ base_values`` (positions, blendshapes, skinning weights).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..mesh_ops import unique_edges


@dataclass(frozen=True)
class Subdivision:
    """A subdivided topology: faces (M', 3) int32, corner_uvs (M', 3, 2) float32 or None,
    interpolation (N', N) sparse float64 (rows sum to 1), levels int."""

    faces: np.ndarray
    corner_uvs: np.ndarray | None
    interpolation: sp.csr_matrix
    levels: int

    @property
    def n_vertices(self) -> int:
        return self.interpolation.shape[0]

    @property
    def n_base_vertices(self) -> int:
        return self.interpolation.shape[1]

    def apply(self, values: np.ndarray) -> np.ndarray:
        """Interpolate (N, ...) base-vertex values to (N', ...) subdivided values."""
        flat = values.reshape(values.shape[0], -1)
        return np.asarray(self.interpolation @ flat, dtype=values.dtype).reshape((-1,) + values.shape[1:])


def subdivide_once(faces: np.ndarray, n_vertices: int, corner_uvs: np.ndarray | None = None):
    """One midpoint level. Returns (faces (4M, 3), corner_uvs (4M, 3, 2) or None, edges (E, 2))."""
    edges, face_edges = unique_edges(faces)
    mid = n_vertices + face_edges  # (M, 3): midpoint of edges (0,1), (1,2), (2,0)
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    ab, bc, ca = mid[:, 0], mid[:, 1], mid[:, 2]
    new_faces = np.stack([
        np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
        np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)], axis=1).reshape(-1, 3)
    new_uvs = None
    if corner_uvs is not None:
        ua, ub, uc = corner_uvs[:, 0], corner_uvs[:, 1], corner_uvs[:, 2]
        uab, ubc, uca = (ua + ub) / 2, (ub + uc) / 2, (uc + ua) / 2
        new_uvs = np.stack([
            np.stack([ua, uab, uca], 1), np.stack([uab, ub, ubc], 1),
            np.stack([uca, ubc, uc], 1), np.stack([uab, ubc, uca], 1)], axis=1).reshape(-1, 3, 2)
    return new_faces.astype(np.int32), new_uvs, edges


def _interpolation_step(n_vertices: int, edges: np.ndarray) -> sp.csr_matrix:
    e = len(edges)
    rows = np.concatenate([np.arange(n_vertices), n_vertices + np.repeat(np.arange(e), 2)])
    cols = np.concatenate([np.arange(n_vertices), edges.ravel()])
    vals = np.concatenate([np.ones(n_vertices), np.full(2 * e, 0.5)])
    return sp.csr_matrix((vals, (rows, cols)), shape=(n_vertices + e, n_vertices))


def subdivide(faces: np.ndarray, n_vertices: int, corner_uvs: np.ndarray | None = None,
              levels: int = 2) -> Subdivision:
    """Apply ``levels`` midpoint subdivisions (no smoothing)."""
    faces = np.asarray(faces, dtype=np.int64)
    interp = sp.identity(n_vertices, format="csr")
    uvs = None if corner_uvs is None else np.asarray(corner_uvs, dtype=np.float64)
    n = n_vertices
    for _ in range(levels):
        faces, uvs, edges = subdivide_once(faces, n, uvs)
        faces = faces.astype(np.int64)
        step = _interpolation_step(n, edges)
        interp = (step @ interp).tocsr()
        n = step.shape[0]
    return Subdivision(faces.astype(np.int32), None if uvs is None else uvs.astype(np.float32), interp, levels)


def subdivide_skin_weights(sub: Subdivision, skin_indices: np.ndarray, skin_weights: np.ndarray,
                           n_bones: int, max_influences: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Carry sparse skinning weights (N, K) through the subdivision: a new vertex gets the
    mean of its edge's endpoint weights. Returns (indices (N', K'), weights (N', K')) with
    K' = max_influences (default K), renormalised to sum 1."""
    n, k = skin_indices.shape
    rows = np.repeat(np.arange(n), k)
    w = sp.csr_matrix((skin_weights.ravel().astype(np.float64), (rows, skin_indices.ravel().astype(np.int64))),
                      shape=(n, n_bones))
    dense = np.asarray((sub.interpolation @ w).todense(), dtype=np.float32)
    kk = max_influences or k
    top = np.argpartition(-dense, kk - 1, axis=1)[:, :kk] if kk < n_bones else np.tile(np.arange(n_bones), (len(dense), 1))
    vals = np.take_along_axis(dense, top, axis=1)
    order = np.argsort(-vals, axis=1)
    top, vals = np.take_along_axis(top, order, 1), np.take_along_axis(vals, order, 1)
    vals /= np.maximum(vals.sum(axis=1, keepdims=True), 1e-12)
    return top.astype(np.int32), vals.astype(np.float32)
