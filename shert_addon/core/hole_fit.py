"""Completed regions that follow the scan where it is there (a data-weighted fill).

SNS leaves holes where its hits are culled as unreliable: under loose clothes (armpits,
inside the elbows, between baggy trouser legs), along folds, at grazing angles. Completion
fills them smoothly from the hole border, which is right where the scan is missing but
leaves the result centimetres inside a garment the scan does show. This stage casts again
from the *completed* surface along the template normals, over a short range, and solves
the smooth fill once more with the hits as soft data: the fill bends toward the scan
where the hits agree with their neighbours and ignores hits the smooth solution cannot
reach (iteratively reweighted: a hit farther than ``max_residual`` from the last solution
is dropped). Vertices the caller keeps fixed (sampled, replaced by the template, under a
detected skirt, masked by the user) never move.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .targets import Target, nearest_along_normals


@dataclass
class HoleFitSettings:
    """query_range: metres along +/- the normal from the completed surface; normal_agreement:
    min cos between hit and template normals; weight: data weight relative to the mean
    diagonal of the smoothness operator; max_residual: metres, hits farther than this from
    the smooth solution are dropped; iterations: solves (each after dropping hits); order:
    1 harmonic, 2 biharmonic smoothness."""

    query_range: float = 0.05
    normal_agreement: float = 0.5
    weight: float = 0.1
    max_residual: float = 0.01
    iterations: int = 2
    order: int = 2


@dataclass
class HoleFitResult:
    """displacement (N,) metres along the normals; fitted (N,) bool vertices whose hit was
    used as data in the last solve."""

    displacement: np.ndarray
    fitted: np.ndarray


def fit_holes(target: Target, posed_vertices: np.ndarray, normals: np.ndarray, displacement: np.ndarray,
              free: np.ndarray, laplacian: sp.csr_matrix, settings: HoleFitSettings | None = None) -> HoleFitResult:
    """Refill the ``free`` (N,) completed vertices of ``posed_vertices + displacement * normals``
    (N, 3; unit normals (N, 3); displacement (N,) metres) with target hits as soft data;
    every other vertex keeps its displacement. ``laplacian`` (N, N) is the sub-template's."""
    s = settings or HoleFitSettings()
    d = np.asarray(displacement, np.float64).copy()
    free = np.asarray(free, bool)
    fitted = np.zeros(len(d), bool)
    if not free.any():
        return HoleFitResult(d, fitted)
    idx = np.flatnonzero(free)
    at = posed_vertices[idx] + d[idx, None] * normals[idx]
    hits = nearest_along_normals(target, at, normals[idx], s.query_range, s.normal_agreement)
    if not hits.valid.any():
        return HoleFitResult(d, fitted)
    goal = d[idx] + hits.distance.astype(np.float64)
    has = hits.valid.copy()
    op = laplacian if s.order == 1 else (laplacian @ laplacian).tocsr()
    rows = op[idx]
    a = rows[:, idx].tocsc()
    fixed = ~free
    rhs0 = -(rows[:, np.flatnonzero(fixed)] @ d[fixed])
    scale = s.weight * float(a.diagonal().mean())
    # a tiny ridge keeps free components with neither a fixed neighbour nor data well posed
    ridge = 1e-9 * float(a.diagonal().mean())
    for i in range(max(1, s.iterations)):
        if i:
            keep = has & (np.abs(y - goal) < s.max_residual)
            if keep.sum() == has.sum():
                break
            has = keep
        w = np.where(has, scale, 0.0)
        y = spla.spsolve((a + sp.diags(w + ridge)).tocsc(), rhs0 + w * goal)
    d[idx] = y
    fitted[idx[has]] = True
    return HoleFitResult(d, fitted)
