"""The follow step's solve and fold control, shared by its two phases (follow.py along the
template normals, follow_closest.py to the closest point): the smooth change of the free
vertices, the folded / stretched face test, and the pull-back of a change that folds faces.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..mesh_ops import face_normals
from .sparse_solve import SamePatternSolver


class SmoothSolve:
    """The smooth change of one free set (K,) int: x (K,) or (K, 3) minimising
    sum w (x - target)^2 + lam |L x|^2, the other vertices' change 0 (the sampled detail
    stays), for any weights (K,): L's free columns, lam L^T L and the system's upper
    triangle formed once (a new weight changes its diagonal alone), one symbolic
    factorisation for all the solves (``sparse_solve.SamePatternSolver``); the same bits as
    assembling and factoring each system afresh."""

    def __init__(self, free: np.ndarray, laplacian_csc: sp.csc_matrix, lam: float):
        lap = laplacian_csc[:, free]  # the fixed vertices' change is 0: their columns drop out
        self.free, self._b, self._solver = free, lam * (lap.T @ lap), SamePatternSolver()
        self._upper = sp.triu(self._system(np.zeros(len(free))), format="csc").astype(np.float64)
        cols = np.repeat(np.arange(len(free)), np.diff(self._upper.indptr))
        self._diag = np.flatnonzero(self._upper.indices == cols)  # (K,) the diagonal entries
        # w + 1e-9 > 0 keeps every diagonal entry stored, so a new weight never changes the pattern
        assert len(self._diag) == len(free), "the system's diagonal must be stored in full"
        self._b_diag = self._b.diagonal()

    def _system(self, weight: np.ndarray) -> sp.csc_matrix:
        return (sp.diags(weight + 1e-9) + self._b).tocsc()

    def __call__(self, target: np.ndarray, weight: np.ndarray) -> np.ndarray:
        rhs = _column(weight, target) * target
        data = self._upper.data.copy()
        data[self._diag] = (weight + 1e-9) + self._b_diag  # scipy's sum, (w + 1e-9) + B_ii
        upper = sp.csc_matrix((data, self._upper.indices, self._upper.indptr), self._upper.shape)  # indices shared
        return self._solver.solve(lambda: self._system(weight), rhs, upper=upper)


def _column(values: np.ndarray, like: np.ndarray) -> np.ndarray:
    """``values`` (K,) shaped to broadcast against ``like`` (K,) or (K, 3) (a 3-D change)."""
    return values if like.ndim == 1 else values[:, None]


def _bad_faces(vertices: np.ndarray, faces: np.ndarray, template_normals: np.ndarray, template_area: np.ndarray,
               max_turn: float, max_area: float = 3.0) -> np.ndarray:
    """(M,) faces turned more than ``max_turn`` from the template's, or grown past ``max_area``."""
    n = face_normals(vertices, faces, normalize=False)
    area = np.linalg.norm(n, axis=1)
    cos = np.einsum("ij,ij->i", n, template_normals) / np.maximum(area, 1e-30)
    return (cos < np.cos(max_turn)) | (area > max_area * template_area) | (area < 1e-3 * template_area)


def _faces_touching(faces: np.ndarray, vertices: np.ndarray, n_vertices: int) -> np.ndarray:
    """(K,) indices of the faces (M, 3) with a corner among ``vertices``."""
    mark = np.zeros(n_vertices, bool)
    mark[vertices] = True
    return np.flatnonzero(mark[faces].any(axis=1))


def _levels(seed: np.ndarray, adjacency: sp.csr_matrix, depth: int, n: int) -> np.ndarray:
    """(N,) int8: each vertex's ring from ``seed`` (int indices; 0 on it) over the (N, N)
    vertex adjacency (its non-zero entries, as ``mesh_ops.grow_vertex_set``), up to
    ``depth``; -1 beyond. A breadth-first walk over the CSR rows of the fronts alone."""
    level = np.full(n, -1, np.int8)
    front = np.unique(seed)
    level[front] = 0
    ptr, idx, data = adjacency.indptr, adjacency.indices, adjacency.data
    for r in range(1, depth + 1):
        if not len(front):
            break
        count = ptr[front + 1] - ptr[front]
        at = np.repeat(ptr[front] - np.cumsum(count) + count, count) + np.arange(int(count.sum()))
        near = idx[at][data[at] != 0]
        front = np.unique(near[level[near] < 0])
        level[front] = r
    return level


def _taper(levels: np.ndarray, inner: int, rings: int) -> np.ndarray:
    """1 within ``inner`` rings (``levels`` from :func:`_levels`), falling linearly to 0 over
    the ``rings`` rings beyond (ring ``inner`` + r: 1 - r / (rings + 1)); 0 farther."""
    values = np.zeros(inner + rings + 2)  # [-1] (beyond): 0
    values[:inner + 1] = 1.0
    for r in range(1, rings + 1):
        values[inner + r] = 1.0 - r / (rings + 1)
    return values[levels]


def _pull_back(x, d, free, goal, w, faces, tn, ta, bad_before, solve, adjacency, s, pos, pulled,
               extra=None):
    """The change ``x`` (K,) of the ``free`` vertices with no face it folds or stretches (never
    one folded before), or None if it cannot be mended; ``solve``: the free set's
    :class:`SmoothSolve`. ``pullback`` "resolve": the hits of
    the vertices around such faces (one ring) are dropped and the smooth change solved again
    (``resolves`` times at most), then, as "scale", the change around what is left is scaled down (x0.3,
    6 times, then undone), tapered over ``taper_rings`` rings ("scale" alone: not tapered).
    ``pulled`` [int]: the faces found, summed over the loops. ``d`` (N,) offsets and ``x``
    (K,), or (N, 3) and (K, 3) changes (the closest-point phase); ``extra``: a further
    test with ``around`` (e.g. ``follow_closest.ShardTest``: faces touching the free vertices
    -> (those faces and the others whose test they can change, a test over them))."""
    n = len(d)
    adjacency = adjacency.tocsr()
    # only the faces with a free vertex move: the others keep their state (none of them is bad
    # but those bad before: the change accepted last had none)
    near = _faces_touching(faces, free, n)
    if extra is not None:
        near, extra = extra.around(near)
    faces, tn, ta, bad_before = faces[near], tn[near], ta[near], bad_before[near]
    dropped = np.zeros(len(free), bool)
    resolves = s.resolves if s.pullback == "resolve" else 0
    rings = s.taper_rings if s.pullback == "resolve" else 0
    for loop in range(16 + resolves):
        trial = d.copy()
        trial[free] += x
        moved = pos(trial)
        bad = _bad_faces(moved, faces, tn, ta, s.max_turn)
        if extra is not None:
            bad |= extra(moved)
        bad &= ~bad_before
        if not bad.any():
            return x
        pulled[0] += int(bad.sum())
        seed = faces[bad].ravel()
        if loop < resolves:
            dropped |= _levels(seed, adjacency, 1, n)[free] >= 0  # the bad faces' corners and one ring
            x = solve(goal, w * ~dropped)
            continue
        back = _taper(_levels(seed, adjacency, 2 + rings, n)[free], 2, rings)  # 2 rings, then the taper
        x = x * _column(1.0 - (0.7 if loop < resolves + 6 else 1.0) * back, x)  # scaled down, then (still folded) undone
    return None
