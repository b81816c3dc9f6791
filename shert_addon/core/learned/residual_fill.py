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

Feature sets (``FEATURE_SETS``, the weights' ``meta["feature_set"]``, "v1" when absent):
"v1" above (issue 24, next pass); "v2" relative to the hole (:func:`fill_features_v2`,
third pass); "v3" v2 plus the vertex's place in its hole and the hole's inradius
(:func:`fill_features_v3`, sixth pass). The guard (third pass): the correction is shrunk toward 0 where a row leaves
the training range of any feature (``lo`` / ``hi``, :func:`guard`) and clipped to
+-``clip``; the weights' ``meta["scale"]`` multiplies it (chosen on validation).

Weights: an ``.npz`` (``W0, b0, W1, b1, ...``, ``mean``, ``std`` of the features, optional
``lo``, ``hi``, ``clip``, ``meta`` json), read with numpy alone (Blender zips carry no
torch); shapes are checked on loading (:func:`check_weights`).
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..mesh_ops import dilate_vertex_mask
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


def _constraints(data: CompletionInput, settings: CompletionSettings, active: np.ndarray | None):
    """(values, fixed, parts) of the classical fill; ``active`` (N,) bool: only the free
    components holding an active vertex stay free, the others are held fixed at 0 (and marked
    as parts: neither data nor free)."""
    _, adj = data.operators()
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
    return values, fixed, parts


def _roughness(lap, adj, values, free, data_ok):
    inner = data_ok & ((adj @ (~data_ok).astype(np.float64)) == 0)
    rough = np.where(inner, np.abs(_umbrella(adj, values)), 0.0)
    return smooth_fill(lap, rough, ~(free | (data_ok & ~inner)), 1) if inner.any() else rough


def fill_features(data: CompletionInput, settings: CompletionSettings, active: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features (N, F) float32, biharmonic fill b (N,) metres, free (N,) bool: where the
    correction applies). ``active`` (N,) bool (training): only the free components holding
    an active vertex are solved, the others are held fixed (at 0) and come back not free."""
    lap, adj = data.operators()
    values, fixed, parts = _constraints(data, settings, active)
    b = smooth_fill(lap, values, fixed, 2)
    h = smooth_fill(lap, values, fixed, 1)
    free = ~fixed & ~parts
    rough = _roughness(lap, adj, values, free, fixed & ~parts)
    n_comp, label = connected_components(adj[free][:, free], directed=False)
    size = np.zeros(len(values))
    size[free] = np.bincount(label, minlength=n_comp)[label]
    sv = data.star_vertices
    pos = sv - 0.5 * (sv.min(axis=0) + sv.max(axis=0))
    s = DISP_SCALE
    f = np.column_stack([(h - b) / s, b / s, 10.0 * _umbrella(adj, b) / s, ring_depth(adj, fixed) / 10.0,
                         np.log1p(size) / 5.0, 10.0 * rough / s, data.star_normals, pos])
    return f.astype(np.float32), b, free


FEATURES_V2 = ("harmonic-biharmonic", "dilated-biharmonic", "biharmonic-rim", "lap_biharmonic", "depth",
               "rim_distance", "roughness", "rim_mean", "rim_std", "curvature",
               "nx", "ny", "nz", "arm", "leg", "torso")
MORE_RINGS = 2  # the "dilated" fill: this many rings more at the rims (a rim the cut spoilt)


def _rim_stats(adj, label: np.ndarray, free: np.ndarray, rim: np.ndarray, values: np.ndarray):
    """(mean, std) (N,) of ``values`` over the ``rim`` vertices touching each free component
    (``label``: its index per free vertex), 0 off ``free``."""
    n_comp = int(label.max()) + 1 if label.size else 0
    fi, ri = np.flatnonzero(free), np.flatnonzero(rim)
    touch = (adj[fi][:, ri] > 0).astype(np.float64).tocoo()
    m = sp.csr_matrix((np.ones(touch.nnz), (label[touch.row], touch.col)), shape=(n_comp, len(ri)))
    m.sum_duplicates()
    m.data[:] = 1.0  # component x rim vertex: touches or not
    count = np.maximum(np.asarray(m.sum(axis=1)).ravel(), 1.0)
    mu = (m @ values[ri]) / count
    var = np.maximum((m @ values[ri] ** 2) / count - mu ** 2, 0.0)
    mean, std = np.zeros(len(values)), np.zeros(len(values))
    mean[fi], std[fi] = mu[label], np.sqrt(var)[label]
    return mean, std


_SHAPES: dict = {}


def template_shape(data: CompletionInput, adj) -> tuple[np.ndarray, np.ndarray]:
    """(curvature (N,) 1/m: the star template's umbrella along its normal over the squared mean
    edge length, region (N, 3): arm / leg / torso of the star pose by bounding-box thresholds);
    the last few templates' are kept (one subject's fills share them)."""
    import hashlib

    key = hashlib.sha1(np.ascontiguousarray(data.star_vertices, np.float32).tobytes()).hexdigest()
    if key not in _SHAPES:
        if len(_SHAPES) >= 4:
            _SHAPES.pop(next(iter(_SHAPES)))
        _SHAPES[key] = _template_shape(data, adj)
    return _SHAPES[key]


def _template_shape(data: CompletionInput, adj) -> tuple[np.ndarray, np.ndarray]:
    sv = data.star_vertices
    coo = adj.tocoo()
    edge = np.bincount(coo.row, weights=np.linalg.norm(sv[coo.col] - sv[coo.row], axis=1), minlength=len(sv))
    edge = edge / np.maximum(np.bincount(coo.row, minlength=len(sv)), 1)
    degree = np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1.0)
    curv = -np.einsum("ij,ij->i", sv - (adj @ sv) / degree[:, None], data.star_normals) / np.maximum(edge, 1e-4) ** 2
    lo, hi = sv.min(axis=0), sv.max(axis=0)
    u = np.abs(sv[:, 0] - 0.5 * (lo[0] + hi[0])) / max(0.5 * (hi[0] - lo[0]), 1e-6)
    w = (sv[:, 2] - lo[2]) / max(hi[2] - lo[2], 1e-6)
    arm = (u > 0.22) & (w > 0.5)
    leg = ~arm & (w < 0.47)
    return curv, np.column_stack([arm, leg, ~arm & ~leg]).astype(np.float64)


def fill_features_v2(data: CompletionInput, settings: CompletionSettings, active: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``fill_features`` with features relative to the hole (``FEATURES_V2``, issue 24 third
    pass): the fill's shape (harmonic and a fill with ``MORE_RINGS`` more rings dilated, minus
    b), b less its rim's mean, rim distance (star pose, /5 cm), the rim's mean and spread,
    the template's curvature and coarse body region; no position and no hole size (with them
    the MLP told the training holes apart and fitted each one's offset: it overfitted)."""
    from dataclasses import replace as _replace
    from scipy.spatial import cKDTree

    lap, adj = data.operators()
    values, fixed, parts = _constraints(data, settings, active)
    b = smooth_fill(lap, values, fixed, 2)
    h = smooth_fill(lap, values, fixed, 1)
    free = ~fixed & ~parts
    data_ok = fixed & ~parts
    v4, f4, _ = fill_constraints(data, _replace(settings, dilate_rings=settings.dilate_rings + MORE_RINGS))
    grown = dilate_vertex_mask(free, adj, MORE_RINGS)
    f4 = (f4 & grown) | ~grown  # only around the solved components; elsewhere as the main fill
    b4 = smooth_fill(lap, np.where(grown, v4, values), f4 | parts, 2)
    rough = _roughness(lap, adj, values, free, data_ok)
    _, label = connected_components(adj[free][:, free], directed=False)
    rim = data_ok & ((adj @ free.astype(np.float64)) > 0)
    rim_mean, rim_std = _rim_stats(adj, label, free, rim, values)
    sv = data.star_vertices
    dist = np.zeros(len(values))
    if data_ok.any() and free.any():
        dist[free] = cKDTree(sv[data_ok]).query(sv[free])[0]
    curv, region = template_shape(data, adj)
    s = DISP_SCALE
    f = np.column_stack([(h - b) / s, (b4 - b) / s, np.where(free, b - rim_mean, 0.0) / s,
                         10.0 * _umbrella(adj, b) / s, ring_depth(adj, fixed) / 10.0, dist / 0.05, 10.0 * rough / s, rim_mean / s, 5.0 * rim_std / s,
                         np.clip(curv / 20.0, -5.0, 5.0), data.star_normals, region])
    return f.astype(np.float32), b, free


FEATURES_V3 = FEATURES_V2 + ("rim_distance_rel", "hole_radius")


def fill_features_v3(data: CompletionInput, settings: CompletionSettings, active: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``fill_features_v2`` plus where a vertex lies in its hole and how big the hole is
    (issue 24, sixth pass): the rim distance over its component's largest (0 at the rim, 1 at
    the centre) and that largest rim distance (the hole's inradius, star pose, /5 cm)."""
    f, b, free = fill_features_v2(data, settings, active)
    _, adj = data.operators()
    n_comp, label = connected_components(adj[free][:, free], directed=False)
    dist = f[free, FEATURES_V2.index("rim_distance")].astype(np.float64)
    radius = np.zeros(n_comp)
    np.maximum.at(radius, label, dist)
    rel, rad = np.zeros(len(b)), np.zeros(len(b))
    rel[free] = dist / np.maximum(radius[label], 1e-6)
    rad[free] = radius[label]
    return np.column_stack([f, rel, rad]).astype(np.float32), b, free


FEATURE_SETS = {"v1": (FEATURES, fill_features), "v2": (FEATURES_V2, fill_features_v2),
                "v3": (FEATURES_V3, fill_features_v3)}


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


def guard(params: dict, x: np.ndarray) -> np.ndarray:
    """(M,) factor in [0, 1] that shrinks the correction where rows ``x`` (M, F) leave the
    training distribution: 1 inside every feature's training range [``lo``, ``hi``], falling
    linearly to 0 at ``GUARD_WIDTH`` range widths outside it (the worst feature counts). No
    ``lo`` / ``hi`` in ``params``: 1."""
    if "lo" not in params:
        return np.ones(len(x))
    lo, hi = params["lo"], params["hi"]
    width = np.maximum(hi - lo, 1e-6)
    excess = np.maximum(np.maximum(lo - x, x - hi), 0.0) / width
    return np.clip(1.0 - excess.max(axis=1) / GUARD_WIDTH, 0.0, 1.0)


GUARD_WIDTH = 0.5


def guarded_correction(params: dict, x: np.ndarray) -> np.ndarray:
    """(M,) correction (units DISP_SCALE): the MLP's output times :func:`guard`, clipped to
    +-``clip`` (the weights' bound; none when absent)."""
    r = mlp_forward(params, x) * guard(params, x)
    if "clip" in params:
        r = np.clip(r, -float(params["clip"][0]), float(params["clip"][0]))
    return r


def check_weights(params: dict, n_features: int, path="") -> None:
    """Raise ValueError, naming the file and the array, unless ``params`` is an MLP on
    ``n_features`` features with one output."""
    n = sum(1 for k in params if k.startswith("W"))
    need = ["mean", "std"] + [f"{a}{i}" for i in range(n) for a in "Wb"]
    missing = [k for k in need if k not in params]
    if n == 0 or missing:
        raise ValueError(f"{path}: not a residual-fill weights file (missing {missing or ['W0']})")
    width = n_features
    for k in ("mean", "std", "lo", "hi"):
        if k in params and params[k].shape != (n_features,):
            raise ValueError(f"{path}: {k} has shape {params[k].shape}, the features need ({n_features},)")
    for i in range(n):
        w, b = params[f"W{i}"], params[f"b{i}"]
        if w.ndim != 2 or w.shape[0] != width or b.shape != (w.shape[1],):
            raise ValueError(f"{path}: layer {i} has W{i} {w.shape}, b{i} {b.shape}; expected ({width}, k) and (k,)")
        width = w.shape[1]
    if width != 1:
        raise ValueError(f"{path}: the last layer has {width} outputs, expected 1")


def read_residual_weights(path: str | Path) -> tuple[dict, dict]:
    """(params, meta) of a residual ``.npz`` (the fill's or the refinement's); a missing or
    unreadable file is a ``weights.WeightsError`` saying which."""
    from .weights import WeightsError

    if not Path(path).is_file():
        raise WeightsError(f"{path}: no such weights file (train one with `python -m shert_addon train ...`)")
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            params = {k: z[k].astype(np.float64) for k in z.files if k != "meta"}
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise WeightsError(f"{path}: not a readable weights .npz ({type(e).__name__}: {e})") from None
    return params, meta


def write_residual_weights(path: str | Path, params: dict, meta: dict) -> None:
    np.savez(Path(path), meta=np.asarray(json.dumps(meta)), **{k: np.asarray(v, np.float32) for k, v in params.items()})


class ResidualCompleter:
    """``Completer``: the biharmonic fill plus the learned correction (module docstring).
    ``params`` None: no correction (the biharmonic fill itself)."""

    name = "residual"

    def __init__(self, weights_path: str | Path | None, settings: CompletionSettings | None = None,
                 smooth_sweeps: int | None = None, scale: float | None = None):
        self.params, self.meta = read_residual_weights(weights_path) if weights_path else (None, {})
        self.meta["path"] = str(weights_path) if weights_path else None
        names = self.meta.get("feature_set", "v1")
        if names not in FEATURE_SETS:
            raise ValueError(f"{weights_path}: unknown feature set {names!r} (known: {sorted(FEATURE_SETS)})")
        self.features = FEATURE_SETS[names][1]
        if self.params is not None:
            check_weights(self.params, len(FEATURE_SETS[names][0]), weights_path)
        self.settings = settings or CompletionSettings()
        self.smooth_sweeps = int(self.meta.get("smooth_sweeps", 4) if smooth_sweeps is None else smooth_sweeps)
        self.scale = float(self.meta.get("scale", 1.0) if scale is None else scale)

    def complete(self, data: CompletionInput) -> np.ndarray:
        """(N,) completed displacement (metres)."""
        feats, b, free = self.features(data, self.settings)
        if self.params is None or not free.any():
            return b
        r = np.zeros(len(b))
        r[free] = guarded_correction(self.params, feats[free].astype(np.float64)) * DISP_SCALE * self.scale
        _, adj = data.operators()
        return b + smooth_correction(adj, r, free, self.smooth_sweeps)
