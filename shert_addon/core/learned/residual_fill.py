"""A learned correction to the biharmonic fill, on the mesh (issue 24, next pass; numpy only).

The classical biharmonic fill b of ``ClassicalCompleter`` (same dilation and part
replacement) is computed first; a small per-vertex MLP then predicts a residual r on the
free vertices (the hole after dilation, outside the replaced parts) from per-vertex
features of the fill and its surroundings (:func:`fill_features`); the result is b + r,
with r smoothed by ``smooth_sweeps`` Jacobi sweeps (0 on the fixed vertices). The last
layer starts at zero, so an untrained model IS the biharmonic fill.

Features (F = ``N_FEATURES``, each (N,), displacement in units of ``DISP_SCALE``):
harmonic minus biharmonic fill, the biharmonic fill, the biharmonic fill's umbrella
Laplacian, ring depth into the hole (/10, capped at ``MAX_DEPTH``), log size of the hole's
component, the known surface's roughness (mean |umbrella Laplacian| of the fixed data,
filled harmonically into the hole), star-pose normal (3) and position (3, bounding-box
centred, metres).

Weights: an ``.npz`` (``W0, b0, W1, b1, ...``, ``mean``, ``std`` of the features, ``meta``
json), read with numpy alone (Blender zips carry no torch).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import connected_components

from ..registration.completion import CompletionInput, CompletionSettings, fill_constraints, smooth_fill

DISP_SCALE = 0.02  # metres
MAX_DEPTH = 40  # vertex rings
N_FEATURES = 12
FEATURES = ("harmonic-biharmonic", "biharmonic", "lap_biharmonic", "depth", "log_hole_size", "roughness",
            "nx", "ny", "nz", "x", "y", "z")


def _umbrella(adj, x: np.ndarray) -> np.ndarray:
    degree = np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1.0)
    return x - (adj @ x) / degree


def ring_depth(adj, fixed: np.ndarray, cap: int = MAX_DEPTH) -> np.ndarray:
    """(N,) rings from the nearest ``fixed`` vertex (0 on them, ``cap`` beyond)."""
    depth = np.full(len(fixed), float(cap))
    reached = fixed.copy()
    depth[reached] = 0.0
    for k in range(1, cap):
        grown = reached | ((adj @ reached.astype(np.float64)) > 0)
        new = grown & ~reached
        if not new.any():
            break
        depth[new] = k
        reached = grown
    return depth


def fill_features(data: CompletionInput, settings: CompletionSettings, active: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features (N, F) float32, biharmonic fill b (N,) metres, free (N,) bool: where the
    correction applies). ``active`` (N,) bool (training): only the free components holding
    an active vertex are solved, the others are held fixed (at 0) and come back not free."""
    lap, adj = data.operators()
    values, fixed, parts = fill_constraints(data, settings)
    if active is not None:
        n_comp, label = connected_components(adj[~fixed][:, ~fixed], directed=False)
        keep = np.zeros(n_comp, bool)
        keep[label[active[~fixed]]] = True
        idle = np.flatnonzero(~fixed)[~keep[label]]
        fixed = fixed.copy()
        fixed[idle] = True
        values[idle] = 0.0
        parts = parts.copy()
        parts[idle] = True  # neither data nor free
    b = smooth_fill(lap, values, fixed, 2)
    h = smooth_fill(lap, values, fixed, 1)
    free = ~fixed & ~parts
    data_ok = fixed & ~parts
    inner = data_ok & ((adj @ (~data_ok).astype(np.float64)) == 0)
    rough = np.where(inner, np.abs(_umbrella(adj, values)), 0.0)
    rough = smooth_fill(lap, rough, ~(free | (data_ok & ~inner)), 1) if inner.any() else rough
    n_comp, label = connected_components(adj[free][:, free], directed=False)
    size = np.zeros(len(values))
    size[free] = np.bincount(label, minlength=n_comp)[label]
    sv = data.star_vertices
    pos = sv - 0.5 * (sv.min(axis=0) + sv.max(axis=0))
    s = DISP_SCALE
    f = np.column_stack([(h - b) / s, b / s, 10.0 * _umbrella(adj, b) / s, ring_depth(adj, fixed) / 10.0,
                         np.log1p(size) / 5.0, 10.0 * rough / s, data.star_normals, pos])
    return f.astype(np.float32), b, free


def mlp_forward(params: dict, x: np.ndarray) -> np.ndarray:
    """(M,) output of the MLP ``params`` (``W0, b0, ...``, ``mean``, ``std``) on rows ``x`` (M, F)."""
    h = (x - params["mean"]) / params["std"]
    n = sum(1 for k in params if k.startswith("W"))
    for i in range(n):
        h = h @ params[f"W{i}"] + params[f"b{i}"]
        if i < n - 1:
            h = h * (1.0 / (1.0 + np.exp(-h)))  # SiLU
    return h[:, 0]


def smooth_correction(adj, r: np.ndarray, free: np.ndarray, sweeps: int) -> np.ndarray:
    """``sweeps`` Jacobi sweeps of r[free] = mean of its neighbours, r = 0 off ``free``."""
    degree = np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1.0)
    r = np.where(free, r, 0.0)
    for _ in range(int(sweeps)):
        r = np.where(free, 0.5 * r + 0.5 * (adj @ r) / degree, 0.0)
    return r


def read_residual_weights(path: str | Path) -> tuple[dict, dict]:
    """(params, meta) of a residual-fill ``.npz``."""
    with np.load(Path(path), allow_pickle=False) as z:
        params = {k: z[k].astype(np.float64) for k in z.files if k != "meta"}
        meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
    return params, meta


def write_residual_weights(path: str | Path, params: dict, meta: dict) -> None:
    np.savez(Path(path), meta=np.asarray(json.dumps(meta)), **{k: np.asarray(v, np.float32) for k, v in params.items()})


class ResidualCompleter:
    """``Completer``: the biharmonic fill plus the learned correction (module docstring).
    ``params`` None: no correction (the biharmonic fill itself)."""

    name = "residual"

    def __init__(self, weights_path: str | Path | None, settings: CompletionSettings | None = None,
                 smooth_sweeps: int | None = None, scale: float = 1.0):
        self.params, self.meta = read_residual_weights(weights_path) if weights_path else (None, {})
        self.meta["path"] = str(weights_path) if weights_path else None
        self.settings = settings or CompletionSettings()
        self.smooth_sweeps = int(self.meta.get("smooth_sweeps", 4) if smooth_sweeps is None else smooth_sweeps)
        self.scale = float(scale)

    def complete(self, data: CompletionInput) -> np.ndarray:
        """(N,) completed displacement (metres)."""
        feats, b, free = fill_features(data, self.settings)
        if self.params is None or not free.any():
            return b
        r = np.zeros(len(b))
        r[free] = mlp_forward(self.params, feats[free].astype(np.float64)) * DISP_SCALE * self.scale
        _, adj = data.operators()
        return b + smooth_correction(adj, r, free, self.smooth_sweeps)
