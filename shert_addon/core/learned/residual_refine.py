"""A learned correction on top of Laplacian smoothing (issue 24, fifth pass; numpy only).

The registration's complete mesh P is smoothed as ``refine_maps.smoothed_surface`` does (its
offset from the posed template, along the template normals, smoothed ``base_smooth``
times): S, with vertex normals N. A small per-vertex MLP then predicts how far the clean
surface lies from S along N (units ``REFINE_SCALE``) from what the scan and the mesh give
(:func:`refine_features`); the prediction is shrunk toward 0 where a vertex leaves the
training range of any feature (``residual_fill.guard``), clipped, scaled (the weights'
``meta["scale"]``, chosen on validation) and smoothed by ``smooth_sweeps`` Jacobi sweeps.
Refined: S + N r. The last layer starts at zero, so an untrained model IS the smoothing.

Features (``FEATURES``, each (N,); offsets in units of ``REFINE_SCALE``): the registration's
offset from its 40-step smoothing, the 40-step smoothing's from the 120-step one and from
the base, the base's offset from the template; the scan along +-N from S within
``QUERY_RANGE`` (signed offset, hit 0/1, |cos| of the scan normal there), that offset
averaged over ``NEAR_SWEEPS`` and ``FAR_SWEEPS`` neighbourhood sweeps (hits only) with its
spread and the share of hits; N . template normal; the mean curvature of S and of the
template (umbrella along the normal / squared mean edge length, / 20, clipped); the scan's
log mean edge length (its resolution: a coarse scan's surface lies inside the body).

Weights: the ``residual_fill`` ``.npz`` format (``W0, b0, ...``, ``mean``, ``std``, ``lo``,
``hi``, ``clip``, ``meta`` json with ``kind`` "refine_residual"), read with numpy alone.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..mesh_ops import laplacian_smooth, vertex_normals
from ..registration.targets import nearest_along_normals
from .refine_maps import REFINE_SCALE
from .weights import WeightsError
from .residual_fill import check_weights, guarded_correction, read_residual_weights, smooth_correction

FEATURES = ("reg-s40", "s40-s120", "s40-base", "base", "scan_z", "scan_hit", "scan_cos", "scan_near",
            "scan_far", "scan_spread", "hit_share", "n_dot_tn", "curv_s", "curv_t", "log_scan_edge")
N_FEATURES = len(FEATURES)
QUERY_RANGE = 0.05  # metres along +-N for the scan and (training) the ground truth
NEAR_SWEEPS, FAR_SWEEPS = 8, 40
KIND = "refine_residual"


def _mean_edge(adj, v: np.ndarray) -> np.ndarray:
    coo = adj.tocoo()
    e = np.bincount(coo.row, weights=np.linalg.norm(v[coo.col] - v[coo.row], axis=1), minlength=len(v))
    return e / np.maximum(np.bincount(coo.row, minlength=len(v)), 1)


def _curvature(adj, v: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(N,) umbrella of ``v`` along ``n`` over the squared mean edge length, / 20, clipped to +-5."""
    degree = np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1.0)
    lap = np.einsum("ij,ij->i", (adj @ v) / degree[:, None] - v, n)
    return np.clip(lap / np.maximum(_mean_edge(adj, v), 1e-4) ** 2 / 20.0, -5.0, 5.0)


def _masked_mean(adj, values: np.ndarray, weight: np.ndarray, sweeps: int) -> tuple[np.ndarray, np.ndarray]:
    """(mean of ``values`` over a ``sweeps``-step Laplacian neighbourhood, weighted by
    ``weight``; the smoothed weight itself) (N,)."""
    num = laplacian_smooth(np.column_stack([values * weight, values ** 2 * weight, weight]), adj, sweeps)
    w = np.maximum(num[:, 2], 1e-6)
    return num[:, 0] / w, num[:, 1] / w, num[:, 2]


def smoothed_offsets(context, positions: np.ndarray, base_smooth: int) -> dict:
    """The registration's offset d from the posed template along its normals and d smoothed
    40, 120 and ``base_smooth`` times (N,) metres."""
    t, tn = context.template, context.template_normals
    d = np.einsum("ij,ij->i", np.asarray(positions, np.float64) - t, tn)
    d40 = laplacian_smooth(d, context.adjacency, 40)
    d120 = laplacian_smooth(d40, context.adjacency, 80)
    base = {40: d40, 120: d120}.get(int(base_smooth))
    if base is None:
        base = laplacian_smooth(d, context.adjacency, int(base_smooth))
    return {"d": d, "d40": d40, "d120": d120, "base": base}


def refine_features(context, positions: np.ndarray, target, base_smooth: int = 40
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features (N, F) float32, S (N, 3) the base smoothing, N_S (N, 3) its unit normals) of
    the complete registration ``positions`` (N, 3) against the scan ``target`` (a
    ``targets.MeshTarget``) in ``context`` (``refine_maps.RefineContext``)."""
    adj, t, tn = context.adjacency, context.template, context.template_normals
    o = smoothed_offsets(context, positions, base_smooth)
    s = t + o["base"][:, None] * tn
    n = vertex_normals(s, context.faces)
    hits = nearest_along_normals(target, s, n, QUERY_RANGE)
    z = np.where(hits.valid, hits.distance, 0.0).astype(np.float64) / REFINE_SCALE
    hit = hits.valid.astype(np.float64)
    cos = np.zeros(len(s))
    if hits.valid.any():
        from ..mesh_ops import face_normals

        fn = face_normals(np.asarray(target.vertices, np.float64), np.asarray(target.faces))
        cos[hits.valid] = np.abs(np.einsum("ij,ij->i", fn[hits.face[hits.valid]], n[hits.valid]))
    near, near_sq, _ = _masked_mean(adj, z, hit, NEAR_SWEEPS)
    far, _, share = _masked_mean(adj, z, hit, FAR_SWEEPS)
    spread = np.sqrt(np.maximum(near_sq - near ** 2, 0.0))
    tv, tf = np.asarray(target.vertices, np.float64), np.asarray(target.faces)
    scan_edge = float(np.mean(np.linalg.norm(tv[tf[:, 0]] - tv[tf[:, 1]], axis=1))) if len(tf) else 0.005
    r = REFINE_SCALE
    f = np.column_stack([(o["d"] - o["d40"]) / r, (o["d40"] - o["d120"]) / r, (o["d40"] - o["base"]) / r,
                         o["base"] / r, z, hit, cos, near, far, spread, share, np.einsum("ij,ij->i", n, tn),
                         _curvature(adj, s, n), _curvature(adj, t, tn),
                         np.full(len(s), np.log(max(scan_edge, 1e-4) / 0.005))])
    return f.astype(np.float32), s, n


class ResidualRefiner:
    """``refine_maps.Refiner``: the base smoothing plus the learned correction (module
    docstring). ``weights_path`` None: no correction (the smoothing itself)."""

    name = "residual"

    def __init__(self, weights_path: str | Path | None, smooth_sweeps: int | None = None,
                 scale: float | None = None):
        self.params, self.meta = read_residual_weights(weights_path) if weights_path else (None, {})
        if weights_path and self.meta.get("kind") != KIND:
            raise WeightsError(f"{weights_path}: not refinement-residual weights (kind {self.meta.get('kind')!r}); "
                               "train them with `python -m shert_addon train refinement-residual`")
        if self.params is not None:
            check_weights(self.params, N_FEATURES, weights_path)
        self.meta["path"] = str(weights_path) if weights_path else None
        self.base_smooth = int(self.meta.get("base_smooth", 40))
        self.smooth_sweeps = int(self.meta.get("smooth_sweeps", 4) if smooth_sweeps is None else smooth_sweeps)
        self.scale = float(self.meta.get("scale", 1.0) if scale is None else scale)
        self.config = {"smooth_iterations": 40, "base_smooth": self.base_smooth}

    def correction(self, features: np.ndarray, adjacency) -> np.ndarray:
        """(N,) metres along N_S: the guarded, clipped, scaled and smoothed prediction."""
        if self.params is None:
            return np.zeros(len(features))
        r = guarded_correction(self.params, features.astype(np.float64)) * REFINE_SCALE * self.scale
        return smooth_correction(adjacency, r, np.ones(len(r), bool), self.smooth_sweeps)

    def refine(self, positions: np.ndarray, context, target, colors=None, iterations: int = 1) -> np.ndarray:
        """(N, 3) refined positions of the complete mesh ``positions`` (N, 3); ``colors`` unused."""
        p = np.asarray(positions, np.float64)
        for _ in range(max(int(iterations), 1)):
            f, s, n = refine_features(context, p, target, self.base_smooth)
            p = s + self.correction(f, context.adjacency)[:, None] * n
        return p
