"""Targets of the registration: the surfaces that template vertices are moved onto.

A target answers one query, ``cast_pair``: the nearest surface point along +n and -n of
each query point within a range.  ``MeshTarget`` (a triangle mesh in one Embree BVH),
``ImplicitTarget`` (ray marching of a signed distance: a callable or an ``SDFGrid``).
``nearest_along_normals`` is the one +/-normal query that SNS and the texture lookup share.

Pure numpy / embreex; never imports bpy.
"""
from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Optional, Protocol, Union

import numpy as np

_F32 = np.float32


class Target(Protocol):
    """What the registration needs of a target surface (see ``MeshTarget``)."""

    oriented: bool

    def cast_pair(self, points: np.ndarray, normals: np.ndarray, query_range: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ...


_CAST_THREADS = max(1, min(4, os.cpu_count() or 1))
_RAYS_PER_THREAD = 50_000
_POOL: ThreadPoolExecutor | None = None


def _cast_pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(_CAST_THREADS, thread_name_prefix="shert-rays")
    return _POOL


#: How many scan acceleration structures this process has built, by kind ("embree_bvh",
#: "closest_point_index", "kdtree"): ``index_builds()`` reads it, the report records it.
INDEX_BUILDS: dict[str, int] = {}


def count_index_build(kind: str) -> None:
    INDEX_BUILDS[kind] = INDEX_BUILDS.get(kind, 0) + 1


def index_builds() -> dict[str, int]:
    """A copy of the per-kind build counts (compare two copies to count one run's builds)."""
    return dict(INDEX_BUILDS)


class MeshTarget:
    """Triangle-mesh target: one Embree BVH (embreex's public ``EmbreeScene`` and
    ``TriangleMesh``), built and committed once; every Embree ray cast of the package goes
    through it.

    vertices (V, 3) metres, faces (T, 3) int.  ``oriented`` says whether face winding is
    consistent (CCW seen from outside); if False, normal agreement tests use |cos|.
    ``robust``: Embree's watertight traversal (embreex's default; the only build option
    embreex exposes).  ``build_time``: seconds of the copy into Embree and the commit
    (docs/benchmarks.md, "Portable ray casting").
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, oriented: bool = True, robust: bool = True):
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh

        t0 = time.perf_counter()
        self.vertices = np.ascontiguousarray(vertices, dtype=_F32)
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)
        self.oriented = oriented
        self.build_options = {"robust": bool(robust)}
        self._scene = rtcs.EmbreeScene(robust=bool(robust))
        TriangleMesh(self._scene, self.vertices, self.faces)
        # Embree commits lazily on the first query: force it so build time is honest.
        self._scene.run(np.zeros((1, 3), _F32), np.array([[0, 0, 1]], _F32), dists=np.zeros(1, _F32), output=1)
        self.build_time = time.perf_counter() - t0
        self._vertex_tree = None
        self._cache: dict[str, object] = {}
        count_index_build("embree_bvh")

    @property
    def vertex_tree(self):
        """scipy cKDTree of ``vertices``, built on first use (the texture lookup's fallback)."""
        if self._vertex_tree is None:
            from scipy.spatial import cKDTree

            self._vertex_tree = cKDTree(self.vertices)
            count_index_build("scan_kdtree")
        return self._vertex_tree

    def cached(self, key: str, build: Callable[[], object]):
        """``build()``, made on the first call for ``key`` and kept with the target (e.g. the
        exact closest-point index that the follow step and the metrics share:
        ``metrics.measures.target_index``)."""
        if key not in self._cache:
            self._cache[key] = build()
        return self._cache[key]

    def has_cached(self, key: str) -> bool:
        """Whether ``cached(key, ...)`` was made."""
        return key in self._cache

    def forget(self, key: str) -> None:
        """Drop what ``cached(key, ...)`` made (none: nothing)."""
        self._cache.pop(key, None)

    def cast(self, origins: np.ndarray, dirs: np.ndarray,
             max_dist: Optional[Union[float, np.ndarray]] = None):
        """Nearest hits of K rays in one batched call.

        origins, dirs (K, 3) (dirs unit); max_dist scalar or (K,) limits the
        search (much faster for misses).  Rays with a non-finite origin, direction or
        limit are not cast (misses).  Returns t (K,) float32 (inf on miss),
        face (K,) int32 (-1 on miss), unit geometric hit normal (K, 3) float32
        (outward for CCW faces, zero on miss).
        """
        t, face, ng, _ = self._cast(origins, dirs, max_dist)
        return t, face, ng

    def cast_uv(self, origins: np.ndarray, dirs: np.ndarray,
                max_dist: Optional[Union[float, np.ndarray]] = None):
        """``cast`` plus Embree's hit coordinates uv (K, 2) float32: the hit point is
        (1 - u - v) a + u b + v c of the hit face's corners (zero on miss)."""
        return self._cast(origins, dirs, max_dist)

    def _cast(self, origins, dirs, max_dist) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t, face, normal, uv) of ``cast_uv``."""
        o = np.ascontiguousarray(origins, dtype=_F32)
        d = np.ascontiguousarray(dirs, dtype=_F32)
        k = len(o)
        limit = None if max_dist is None else np.array(np.broadcast_to(np.asarray(max_dist, _F32), (k,)))
        # Embree may never return on a non-finite ray: such rays (and non-finite or negative limits) miss
        if np.isfinite(o).all() and np.isfinite(d).all() and (limit is None or (np.isfinite(limit) & (limit >= 0)).all()):
            good = None  # the usual case, told by whole-array tests (no per-row reductions)
        else:
            good = np.isfinite(o).all(axis=1) & np.isfinite(d).all(axis=1)
            if limit is not None:
                good &= np.isfinite(limit) & (limit >= 0)
        if good is not None:
            out = (np.full(k, np.inf, _F32), np.full(k, -1, np.int32), np.zeros((k, 3), _F32), np.zeros((k, 2), _F32))
            if good.any():
                for whole, part in zip(out, self._cast(o[good], d[good], None if limit is None else limit[good])):
                    whole[good] = part
            return out
        res = self._run(o, d, limit)
        face = res["primID"]
        hit = face >= 0
        t = np.where(hit, res["tfar"], np.inf).astype(_F32, copy=False)
        ng = res["Ng"]
        ng /= np.maximum(np.sqrt(np.einsum("ij,ij->i", ng, ng)), 1e-30)[:, None]
        uv = np.where(hit[:, None], np.stack([res["u"], res["v"]], axis=1), _F32(0))
        return t, face, ng, uv

    def _run(self, o: np.ndarray, d: np.ndarray, limit: np.ndarray | None) -> dict:
        """embreex's ``scene.run`` (output=1), split over the cores for large batches: it
        casts one ray at a time but releases the GIL, and Embree queries a committed scene
        from any thread. Same hits as one call."""
        k = len(o)
        n = min(_CAST_THREADS, k // _RAYS_PER_THREAD)
        if n < 2:
            return self._scene.run(o, d, output=1, **({} if limit is None else {"dists": limit}))
        bounds = np.linspace(0, k, n + 1).astype(int)
        chunks = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        parts = list(_cast_pool().map(
            lambda c: self._scene.run(o[c], d[c], output=1, **({} if limit is None else {"dists": limit[c]})),
            chunks))
        return {key: np.concatenate([p[key] for p in parts]) for key in ("primID", "tfar", "Ng", "u", "v")}

    def cast_pair(self, points: np.ndarray, normals: np.ndarray, query_range: float):
        """First hit along +n and -n of each point, within query_range.

        Returns t (2, N) unsigned distances (inf = none; row 0: +n, row 1: -n),
        hit face (2, N) int32 (-1 = none) and unit hit normals (2, N, 3).
        """
        n = len(points)
        o = np.concatenate([points, points]).astype(_F32, copy=False)
        nf = np.asarray(normals, dtype=_F32)
        d = np.concatenate([nf, -nf])
        t, face, ng = self.cast(o, d, max_dist=query_range)
        return t.reshape(2, n), face.reshape(2, n), ng.reshape(2, n, 3)


class SDFGrid:
    """Signed distance sampled on a regular grid, trilinearly interpolated.

    values (X, Y, Z) (negative inside, each size >= 2), origin (3,) = position
    of values[0,0,0], spacing float (metres).  Queries outside the grid are
    clamped to its border.
    """

    def __init__(self, values: np.ndarray, origin, spacing: float):
        self.values = np.ascontiguousarray(values, dtype=_F32)
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        self.spacing = float(spacing)
        self._flat = self.values.ravel()
        self._shape = np.array(self.values.shape)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(K,) interpolated SDF at points (K, 3)."""
        g = (np.asarray(points, np.float64) - self.origin) / self.spacing
        g = np.clip(g, 0.0, self._shape - 1.0)
        i0 = np.minimum(np.floor(g).astype(np.int64), self._shape - 2)
        f = (g - i0).astype(_F32)
        stride_x, stride_y = self._shape[1] * self._shape[2], self._shape[2]
        base = i0[:, 0] * stride_x + i0[:, 1] * stride_y + i0[:, 2]
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        out = np.zeros(len(g), _F32)
        for dx in (0, 1):
            wx = fx if dx else 1 - fx
            for dy in (0, 1):
                wxy = wx * (fy if dy else 1 - fy)
                for dz in (0, 1):
                    w = wxy * (fz if dz else 1 - fz)
                    out += w * self._flat[base + dx * stride_x + dy * stride_y + dz]
        return out


class ImplicitTarget:
    """Implicit target: constant-step ray marching of a signed distance.

    sdf: callable f(points (K, 3)) -> (K,) signed distance (negative inside) or
    an SDFGrid.  step (metres): marching step; None -> grid spacing for an
    SDFGrid, else query_range / 50.  chunk: max points evaluated per batch.
    """

    oriented = True

    def __init__(self, sdf: Union[Callable, SDFGrid], step: Optional[float] = None,
                 chunk: int = 2_000_000):
        self.sdf = sdf
        self.step = step
        self.chunk = int(chunk)

    def _step(self, query_range: float) -> float:
        if self.step is not None:
            return float(self.step)
        if isinstance(self.sdf, SDFGrid):
            return self.sdf.spacing
        return query_range / 50.0

    def _march(self, points, normals, ts):
        """SDF values (N, S) at points + ts[None, :, None] * normals, chunked."""
        n, s = len(points), len(ts)
        out = np.empty((n, s), _F32)
        rows = max(1, self.chunk // s)
        for a in range(0, n, rows):
            b = min(n, a + rows)
            q = points[a:b, None, :] + ts[None, :, None] * normals[a:b, None, :]
            out[a:b] = np.asarray(self.sdf(q.reshape(-1, 3)), _F32).reshape(b - a, s)
        return out

    def _gradient(self, x: np.ndarray, h: float) -> np.ndarray:
        """(K, 3) unit SDF gradient by central differences of half-width h."""
        off = np.concatenate([np.eye(3), -np.eye(3)]) * h
        f = np.asarray(self.sdf((x[:, None, :] + off[None]).reshape(-1, 3)), np.float64)
        f = f.reshape(len(x), 6)
        g = f[:, :3] - f[:, 3:]
        return (g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-30)).astype(_F32)

    def cast_pair(self, points: np.ndarray, normals: np.ndarray, query_range: float):
        """Nearest zero crossing along +n and -n within query_range.

        Returns t (2, N) unsigned distances (inf = none), face (2, N) (always -1:
        an implicit surface has no faces) and unit hit normals (2, N, 3) (SDF gradient).  Crossings are refined linearly between the
        bracketing samples; without a crossing the sample of smallest |sdf| is
        taken only if |sdf| < step and it is a grazing touch inside the ray, not the
        ray's origin (``_first_crossing``).
        """
        step = self._step(query_range)
        k = max(1, int(np.floor(query_range / step + 1e-6)))
        ts = (np.arange(-k, k + 1) * step).astype(_F32)
        p = np.asarray(points, _F32)
        nrm = np.asarray(normals, _F32)
        f = self._march(p, nrm, ts)
        # the origin itself is a grazing touch only where |f| is least there along the whole line
        # and no sign changes beside it (an unsigned distance within half a step)
        a = np.abs(f[:, k - 1:k + 2])
        same = (np.sign(f[:, k - 1:k + 2]) == np.sign(f[:, k:k + 1])).all(axis=1)
        origin = same & (a[:, 1] <= a[:, 0]) & (a[:, 1] <= a[:, 2])
        t = np.stack([_first_crossing(f[:, k:], step, origin), _first_crossing(f[:, k::-1], step, origin)])
        t[t > query_range] = np.inf
        ng = np.zeros((2,) + p.shape, _F32)
        for side, sign in ((0, 1.0), (1, -1.0)):
            ok = np.isfinite(t[side])
            x = p[ok] + (sign * t[side, ok])[:, None] * nrm[ok]
            ng[side, ok] = self._gradient(x, 0.5 * step)
        return t, np.full(t.shape, -1, np.int32), ng


def _first_crossing(f: np.ndarray, step: float, origin: np.ndarray | None = None) -> np.ndarray:
    """Distance of the first sign change along rows of samples f (N, S) taken
    at 0, step, 2 step, ... (linear refinement); fallback (a ray that grazes the
    surface without crossing it): argmin |f| if |f| < step and the minimum lies
    inside the row, not at its far end nor at its origin (a row whose |f| only
    falls toward its origin points away from the surface, which lies on the
    other side: docs/benchmarks.md "Issue 23, fourth pass"), unless f is 0 there
    or ``origin`` (N,) bool says the origin is the touch; inf otherwise.
    (N,) float32."""
    neg = f < 0
    change = neg[:, :-1] != neg[:, 1:]
    has = change.any(axis=1)
    j = change.argmax(axis=1)
    rows = np.arange(len(f))
    fa, fb = f[rows, j], f[rows, j + 1]
    frac = fa / np.where(fa != fb, fa - fb, 1.0)
    t = (j + np.clip(frac, 0.0, 1.0)) * step
    jm = np.abs(f).argmin(axis=1)
    fm = np.abs(f[rows, jm])
    at_origin = (fm == 0) if origin is None else (fm == 0) | origin
    near = (fm < step) & (((jm > 0) & (jm < f.shape[1] - 1)) | ((jm == 0) & at_origin))
    return np.where(has, t, np.where(near, jm * step, np.inf)).astype(_F32)


def _acceptable(t: np.ndarray, ng: np.ndarray, normals: np.ndarray, query_range: float,
                normal_agreement: Optional[float], oriented: bool) -> np.ndarray:
    """(..., N) bool: hits (t (..., N), unit hit normals (..., N, 3)) within range whose
    normal agrees with the query normals (N, 3) (cos >= ``normal_agreement``; |cos| when
    not ``oriented``)."""
    ok = np.isfinite(t) & (t <= query_range)
    if normal_agreement is not None:
        cos = np.einsum("...nk,nk->...n", ng, normals.astype(_F32, copy=False))
        if not oriented:
            cos = np.abs(cos)
        ok &= cos >= normal_agreement
    return ok


def _mesh_pair(target: "MeshTarget", points: np.ndarray, normals: np.ndarray, query_range: float,
               normal_agreement: Optional[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``MeshTarget.cast_pair`` as ``nearest_along_normals`` uses it: the +n rays first, then
    each -n ray only as far as its +n ray's acceptable hit (the -n hit matters only when it
    is nearer: ties go to +n). The same nearest hits as casting both to ``query_range``
    (Embree's nearest hit within a shorter range is the same hit when it lies inside it);
    the -n row only lacks hits that lose anyway. Short rays traverse less of the BVH."""
    o = np.asarray(points, dtype=_F32)
    nf = np.asarray(normals, dtype=_F32)
    tp, fp, gp = target.cast(o, nf, max_dist=query_range)
    okp = _acceptable(tp, gp, normals, query_range, normal_agreement, target.oriented)
    limit = np.where(okp, tp, np.float32(query_range)).astype(_F32)
    tn, fn, gn = target.cast(o, -nf, max_dist=limit)
    return np.stack([tp, tn]), np.stack([fp, fn]), np.stack([gp, gn])


@dataclass
class NormalHits:
    """Nearest acceptable hits along +/- the query normals.

    distance (N,) float32 signed metres (positive along +n; 0 where none), valid (N,) bool,
    face (N,) int64 hit face of a mesh target (-1 where none, or for implicit targets).
    """

    distance: np.ndarray
    valid: np.ndarray
    face: np.ndarray


def nearest_along_normals(target: Target, points: np.ndarray, normals: np.ndarray, query_range: float,
                          normal_agreement: Optional[float] = None,
                          cast_mask: Optional[np.ndarray] = None) -> NormalHits:
    """One batched query: for each point (N, 3) with unit normal (N, 3), the nearer target
    hit along +n or -n within ``query_range`` metres (ties go to +n).

    With ``normal_agreement`` a hit counts only if cos(hit normal, query normal) >= it
    (|cos| for unoriented targets).  ``cast_mask`` (N,) bool: False -> not cast, invalid.
    """
    points = np.asarray(points)
    normals = np.asarray(normals)
    n_all = len(points)
    idx = None if cast_mask is None else np.flatnonzero(cast_mask)
    if idx is not None:
        points, normals = points[idx], normals[idx]
    oriented = getattr(target, "oriented", True)
    if isinstance(target, MeshTarget):
        t, face, ng = _mesh_pair(target, points, normals, query_range, normal_agreement)
    else:
        t, face, ng = target.cast_pair(points, normals, query_range)
    ok = _acceptable(t, ng, normals, query_range, normal_agreement, oriented)
    t = np.where(ok, t, np.inf)
    use_neg = t[1] < t[0]
    d = np.where(use_neg, -t[1], t[0])
    valid = np.isfinite(d)
    d = np.where(valid, d, 0.0).astype(_F32)
    f = np.where(valid, np.where(use_neg, face[1], face[0]), -1).astype(np.int64)
    if idx is None:
        return NormalHits(d, valid, f)
    out = NormalHits(np.zeros(n_all, _F32), np.zeros(n_all, bool), np.full(n_all, -1, np.int64))
    out.distance[idx], out.valid[idx], out.face[idx] = d, valid, f
    return out
