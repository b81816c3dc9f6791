"""Evaluation metrics for reconstructed / registered meshes.

Conventions follow :mod:`mesh_ops`: vertices (N, 3) float in metres, faces
(M, 3) int.  Distances returned by the ``*_cm`` functions are in centimetres
(metres x 100 x ``scale``); everything else keeps the input units.

Contents
--------
* :func:`sample_surface` - area-uniform point sampling.
* :class:`ClosestPointIndex` / :func:`closest_points` - exact point-to-surface
  distance (KD-tree over triangle proxies plus a provable stopping bound).
* :func:`p2s_cm`, :func:`chamfer_cm`, :func:`chamfer_cm_outside_holes`,
  :func:`icon_scale` - distance metrics.
* :func:`normal_consistency` (closest-point normals) and
  :func:`normal_image_error` (ICON-style rendered normal maps, embreex).
* :func:`mesh_quality`, :func:`hole_fraction`, :func:`registration_metrics`.
"""
from __future__ import annotations

from concurrent.futures import wait
from contextlib import contextmanager

import numpy as np
from scipy.spatial import cKDTree

from .. import mesh_ops
from ..registration.targets import MeshTarget, count_index_build

ICON_HEIGHT = 1.758  # target body height (up-axis extent) of ICON's evaluation normalisation


# ---------------------------------------------------------------------------
# sampling
# ---------------------------------------------------------------------------

_CHUNK = 1 << 18  # faces per chunk of the whole-mesh passes over large meshes
SMALL_QUERY = 4096  # k-d tree queries of fewer points run on one thread


def face_areas_chunked(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M,) ``mesh_ops.face_areas`` a chunk of faces at a time (the same values; a 2M-face
    scan's whole-mesh temporaries are ~0.4 GB)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    return np.concatenate([mesh_ops.face_areas(v, f[i:i + _CHUNK]) for i in range(0, len(f), _CHUNK)]
                          or [np.zeros(0)])


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n_points: int,
                   seed: int = 0, areas: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random points on a triangle mesh, deterministic by ``seed``; ``areas``
    (M,): the faces' areas when the caller has them (``face_areas_chunked``).

    Returns ``points`` (n, 3) float64 and ``face_index`` (n,) int64.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(face_areas_chunked(v, f) if areas is None else areas)
    if len(f) == 0 or cdf[-1] <= 0:
        raise ValueError("cannot sample a mesh without area")
    face = np.searchsorted(cdf, rng.random(n_points) * cdf[-1], side="right")
    face = np.minimum(face, len(f) - 1)
    r1, r2 = rng.random(n_points), rng.random(n_points)
    s = np.sqrt(r1)
    w = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    points = np.einsum("nk,nkd->nd", w, v[f[face]])
    return points, face


# ---------------------------------------------------------------------------
# exact point-triangle distance
# ---------------------------------------------------------------------------

def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product over the last axis (size 3)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _closest_on_segment(p, a, b):
    """Closest points on segments a-b to p, all (..., 3); returns (q, squared distance)."""
    ab = b - a
    t = np.clip(_dot(p - a, ab) / np.maximum(_dot(ab, ab), 1e-300), 0.0, 1.0)
    q = a + t[..., None] * ab
    d = p - q
    return q, _dot(d, d)


def point_triangle_closest(p: np.ndarray, a: np.ndarray, b: np.ndarray,
                           c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact closest point on triangles (a, b, c) to points p, all broadcastable (..., 3).

    Face region: the orthogonal projection when it lies inside the triangle;
    otherwise the nearest of the three edge (segment) points, which covers the
    vertex and edge regions and degenerate (zero-area) triangles.
    Returns ``q`` (..., 3) and squared distance (...).
    """
    e0, e1, w = b - a, c - a, p - a
    d00, d01, d11 = _dot(e0, e0), _dot(e0, e1), _dot(e1, e1)
    d20, d21 = _dot(w, e0), _dot(w, e1)
    den = d00 * d11 - d01 * d01
    ok = den > 1e-12 * d00 * d11
    inv = np.where(ok, 1.0 / np.where(ok, den, 1.0), 0.0)
    bv = (d11 * d20 - d01 * d21) * inv
    bw = (d00 * d21 - d01 * d20) * inv
    inside = ok & (bv >= 0) & (bw >= 0) & (bv + bw <= 1)
    q, d2 = _closest_on_segment(p, a, b)
    for s0, s1 in ((b, c), (c, a)):
        qe, de = _closest_on_segment(p, s0, s1)
        better = de < d2
        q = np.where(better[..., None], qe, q)
        d2 = np.where(better, de, d2)
    qf = a + bv[..., None] * e0 + bw[..., None] * e1
    df = _dot(p - qf, p - qf)
    q = np.where(inside[..., None], qf, q)
    d2 = np.where(inside, df, d2)
    return q, d2


# ---------------------------------------------------------------------------
# accelerated closest-point queries
# ---------------------------------------------------------------------------

def _subtriangle_centroids(s: int) -> np.ndarray:
    """(s*s, 2) barycentric (beta, gamma) of the centroids of the s*s sub-triangles
    obtained by cutting every edge into ``s`` equal parts."""
    i, j = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
    up = (i + j) <= s - 1
    down = (i + j) <= s - 2
    cu = np.stack([i[up] + 1 / 3, j[up] + 1 / 3], axis=1)
    cd = np.stack([i[down] + 2 / 3, j[down] + 2 / 3], axis=1)
    return np.concatenate([cu, cd]) / s


def _face_frames(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centroid (M, 3), covering radius (M,): the largest centroid-corner distance, unit
    normal (M, 3), 0 for a degenerate face) of the triangles ``vertices[faces]``, ``_CHUNK``
    faces at a time: a large scan's (M, 3, 3) corners are never held whole. Computed by
    coordinate column (contiguous (M,) arrays: the same operations as on (M, 3, 3) corners
    in the same order, so the same bits, about 3x cheaper than numpy's short-axis reductions)."""
    m = len(faces)
    centroid, radius, normal = np.empty((m, 3)), np.empty(m), np.empty((m, 3))
    vt = np.ascontiguousarray(vertices.T)
    for i in range(0, m, _CHUNK):
        f = faces[i:i + _CHUNK]
        p = [[vt[k][np.ascontiguousarray(f[:, c])] for k in range(3)] for c in range(3)]  # corner c, coordinate k
        cen = [(p[0][k] + p[1][k] + p[2][k]) / 3.0 for k in range(3)]
        far = None
        for c in range(3):
            d = [p[c][k] - cen[k] for k in range(3)]
            r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            far = r2 if far is None else np.maximum(far, r2)
        a = [p[1][k] - p[0][k] for k in range(3)]
        b = [p[2][k] - p[0][k] for k in range(3)]
        n = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
        length = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        ok = length > 0
        safe = np.maximum(length, 1e-300)
        for k in range(3):
            centroid[i:i + _CHUNK, k] = cen[k]
            normal[i:i + _CHUNK, k] = np.where(ok, n[k] / safe, 0.0)  # 0: h = 0, still valid
        radius[i:i + _CHUNK] = np.sqrt(far)
    return centroid, radius, normal


def _triangle_proxies(vertices: np.ndarray, faces: np.ndarray, centroid: np.ndarray, radius: np.ndarray,
                      max_split: int = 16) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """KD-tree sites for the triangles ``vertices[faces]`` (M) with ``centroid`` (M, 3) and
    covering ``radius`` (M,) (``_face_frames``).

    Triangles whose covering radius (max centroid-vertex distance) exceeds the
    90th percentile are split into s*s congruent sub-triangles (s <= max_split),
    whose centroids become sites with covering radius r/s.
    Returns sites (P, 3), owning face (P,) and covering radius (P,) of each site.
    """
    target = max(float(np.percentile(radius, 90)), 1e-12)
    split = np.clip(np.ceil(radius / target), 1, max_split).astype(np.int64)
    sites, owner = [centroid[split == 1]], [np.flatnonzero(split == 1)]
    for s in np.unique(split[split > 1]):
        idx = np.flatnonzero(split == s)
        bary = _subtriangle_centroids(int(s))
        t = vertices[faces[idx]]
        pts = (t[:, None, 0] + bary[None, :, :1] * (t[:, None, 1] - t[:, None, 0])
               + bary[None, :, 1:] * (t[:, None, 2] - t[:, None, 0]))
        sites.append(pts.reshape(-1, 3))
        owner.append(np.repeat(idx, len(bary)))
    owner = np.concatenate(owner)
    return np.concatenate(sites), owner, radius[owner] / split[owner]


def _spread_table(bits: int) -> np.ndarray:
    """(2**bits,) uint64: value i with bit b moved to bit 3 b (a Morton code's spacing)."""
    i = np.arange(2 ** bits, dtype=np.uint64)
    out = np.zeros_like(i)
    for b in range(bits):
        out |= ((i >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b)
    return out


_SPREAD10 = _spread_table(10)


def _morton_order(points: np.ndarray, bits: int = 10) -> np.ndarray:
    """(n,) permutation sorting points (n, 3) along a Z-order curve (cache-friendly queries)."""
    lo = np.array([points[:, a].min() for a in range(3)])  # by column: numpy's axis-0 reduce is ~10x slower
    span = max(float(max(points[:, a].max() - lo[a] for a in range(3))), 1e-30)
    grid = ((points - lo) / span * (2 ** bits - 1)).astype(np.uint64)
    if bits <= 10:  # bit b of axis a -> bit 3 b + a, through a 1024-entry table
        code = np.zeros(len(points), dtype=np.uint64)
        for a in range(3):
            code |= _SPREAD10[grid[:, a]] << np.uint64(a)
        if len(points) < 1 << 34:  # the stable order as one sort of distinct keys (code, index): 2x quicker
            code <<= np.uint64(34)
            code |= np.arange(len(points), dtype=np.uint64)
            code.sort()
            return (code & np.uint64((1 << 34) - 1)).astype(np.int64)
        return np.argsort(code, kind="stable")
    code = np.zeros(len(points), dtype=np.uint64)
    for b in range(bits):
        for a in range(3):
            code |= ((grid[:, a] >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b + a)
    return np.argsort(code, kind="stable")


class _SiteTree:
    """KD-tree over sites of one covering-radius class (see :class:`ClosestPointIndex`)."""

    def __init__(self, sites, owner, radius):
        o = _morton_order(sites)
        sites, owner, radius = sites[o], owner[o], radius[o]
        # the median-balanced default tree: a sliding-midpoint build is ~3x quicker but breaks ties
        # between equidistant faces otherwise, which changed the dressed family's generated scans
        self.tree, self.sites, self.owner = cKDTree(sites), sites, owner
        self.site_radius = radius
        self.radius = float(radius.max())
        self.n = len(sites)


class ClosestPointIndex:
    """Exact closest-point queries against one triangle mesh.

    Sites are triangle centroids (large triangles are split into congruent
    sub-triangles, one site each).  Site s lies in the plane of its triangle
    and covers its (sub-)triangle within radius r_s.  For a point p at height
    h above that plane the sub-triangle is at least
    ``lb_s = sqrt(h**2 + max(0, sqrt(|p-s|**2 - h**2) - r_s)**2)`` away.

    Query (per point p):

    1. k nearest sites of a KD-tree over all sites; u = exact distance to the
       nearest site's triangle, then exact distances for candidates with
       lb_s < u (u shrinks as better triangles are found).  Sites beyond the
       k-th one (distance d_k) cover nothing closer than d_k - R (R = max r_s),
       so p is settled - its answer proven exact - when d_k >= u + R.
    2. Unsettled points: sites are also grouped in classes of similar r_s
       (factor 2 apart, R_c = class maximum, one tree each).  Per class, all
       sites within u + R_c are counted (ball query) and fetched (k-nearest
       with k > count), and those with lb_s < u are evaluated exactly.  Any
       triangle closer than u has its closest point in a sub-triangle whose
       site lies in that ball, so after all classes the answer is exact (up
       to float rounding) for any point, far-away ones included (they only
       cost more candidates).

    Query points are processed in Z-order for cache locality and in chunks of
    about ``max_pairs`` point-site pairs to bound memory. The index keeps ``vertices``
    (float64) and ``faces`` without copying them: do not change them while it is in use.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, k: int = 16,
                 max_pairs: int = 1 << 19, workers: int = -1, n_classes: int = 4):
        f = np.asarray(faces)
        f = f if f.dtype.kind in "iu" else f.astype(np.int64)  # int32 faces index as they are (no int64 copy)
        self.vertices, self.faces = np.asarray(vertices, dtype=np.float64), f  # corners gathered when needed
        if len(f) == 0:
            raise ValueError("empty mesh")
        centroid, face_radius, normal = _face_frames(self.vertices, f)
        sites, owner, radius = _triangle_proxies(self.vertices, f, centroid, face_radius)
        del centroid, face_radius
        level = np.floor(np.log2(radius.max() / np.maximum(radius, 1e-300)))
        level = np.minimum(level, n_classes - 1).astype(np.int64)
        self.face_normal = normal  # (M, 3): a site's plane is its face's (looked up by owner, not copied per site)
        self.all = _SiteTree(sites, owner, radius)
        masks = [m for m in (level == c for c in range(n_classes)) if m.any()]
        self.classes = [self.all] if len(masks) == 1 else [
            _SiteTree(sites[m], owner[m], radius[m]) for m in masks]
        self.k, self.max_pairs, self.workers = k, max_pairs, workers
        count_index_build("closest_point_index")

    def _exact(self, p, cls, rows, sites, state) -> None:
        """Exact distances for pairs (point rows, sites of ``cls``); keeps per-row minima in ``state``."""
        d2, q, face = state
        f = cls.owner[sites]
        t = self.vertices[self.faces[f]]
        qq, dd = point_triangle_closest(p[rows], t[:, 0], t[:, 1], t[:, 2])
        order = np.lexsort((dd, rows))
        rows, qq, dd, f = rows[order], qq[order], dd[order], f[order]
        first = np.ones(len(rows), dtype=bool)
        first[1:] = rows[1:] != rows[:-1]
        r, qq, dd, f = rows[first], qq[first], dd[first], f[first]
        better = dd < d2[r]
        r = r[better]
        d2[r], q[r], face[r] = dd[better], qq[better], f[better]

    def _pass(self, p: np.ndarray, cls: _SiteTree, k: int, state) -> np.ndarray:
        """One k-nearest pass in class ``cls``; improves ``state`` in place, returns settled mask."""
        k = min(k, cls.n)
        dist, site = cls.tree.query(p, k=k, workers=self._workers(len(p)))
        dist, site = dist.reshape(len(p), k), site.reshape(len(p), k)
        seed = np.flatnonzero(~np.isfinite(state[0]))
        if len(seed):
            self._exact(p, cls, seed, site[seed, 0], state)
        u = np.sqrt(state[0])
        rows, cols = np.nonzero(dist - cls.site_radius[site] < u[:, None])
        s = site[rows, cols]
        h2 = _dot(p[rows] - cls.sites[s], self.face_normal[cls.owner[s]]) ** 2
        radial = np.sqrt(np.maximum(dist[rows, cols] ** 2 - h2, 0.0)) - cls.site_radius[s]
        keep = h2 + np.maximum(radial, 0.0) ** 2 < u[rows] ** 2
        if keep.any():
            self._exact(p, cls, rows[keep], s[keep], state)
        if k >= cls.n:
            return np.ones(len(p), dtype=bool)
        return dist[:, -1] >= self._reach(cls, np.sqrt(state[0]))

    def _workers(self, n: int) -> int:
        """Threads for a k-d tree query of ``n`` points: one below ``SMALL_QUERY`` (starting
        threads costs more than they save there; the answers are the same)."""
        return 1 if n < SMALL_QUERY else self.workers

    @staticmethod
    def _reach(cls: _SiteTree, u: np.ndarray) -> np.ndarray:
        """Radius u + R_c (with rounding slack) that must be searched to settle class ``cls``."""
        return u + cls.radius * (1 + 1e-9) + 1e-12

    def _run(self, p, cls, idx, k, arrays) -> np.ndarray:
        """Passes for points ``idx`` with per-point k (n,), in chunks; returns (n,) unsettled mask."""
        unsettled = np.zeros(len(idx), dtype=bool)
        for kk in np.unique(k):
            sel = np.flatnonzero(k == kk)
            step = max(1, self.max_pairs // int(kk))
            for s in range(0, len(sel), step):
                j = sel[s:s + step]
                i = idx[j]
                state = tuple(a[i] for a in arrays)
                unsettled[j] = ~self._pass(p[i], cls, int(kk), state)
                for a, b in zip(arrays, state):
                    a[i] = b
        return unsettled

    def _ball_k(self, p, cls, u, last_k):
        """Per-point k that surely spans the ball of radius u + R_c (0 where it is empty)."""
        count = cls.tree.query_ball_point(p, self._reach(cls, u) * (1 + 1e-7), workers=self._workers(len(p)),
                                          return_length=True)
        k = 2 ** np.ceil(np.log2(count + 1.0))
        k = np.where(count > 0, np.maximum(k, 2 * last_k), 0)
        return np.minimum(k, cls.n).astype(np.int64)

    def may_lie_within(self, points: np.ndarray, bound: float, k: int = 16) -> np.ndarray:
        """(n,) bool: False where the mesh is provably farther than ``bound`` from the point
        (points (n, 3)): every site within ``bound`` + R of it (the k nearest) covers nothing
        within ``bound`` (the plane bound lb_s above); a point with k such sites or more is
        kept. A cheap test before :meth:`query` when only the near points' answers matter."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        k, limit = min(k, self.all.n), bound * (1 + 1e-9) + 1e-9  # rounding slack: never drop a point within
        dist, site = self.all.tree.query(p, k=k, distance_upper_bound=limit + self.all.radius,
                                         workers=self._workers(len(p)))
        dist, site = dist.reshape(len(p), k), site.reshape(len(p), k)
        rows, cols = np.nonzero(np.isfinite(dist))
        s = site[rows, cols]
        h2 = _dot(p[rows] - self.all.sites[s], self.face_normal[self.all.owner[s]]) ** 2
        radial = np.sqrt(np.maximum(dist[rows, cols] ** 2 - h2, 0.0)) - self.all.site_radius[s]
        out = np.isfinite(dist[:, -1])
        out[rows[h2 + np.maximum(radial, 0.0) ** 2 <= limit * limit]] = True
        return out

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact distance (n,), closest point (n, 3) and face index (n,) for points (n, 3)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
        order = _morton_order(p)
        p = p[order]
        arrays = (np.full(len(p), np.inf), np.zeros((len(p), 3)), np.zeros(len(p), dtype=np.int64))
        todo = np.arange(len(p))
        k = np.full(len(p), min(self.k, self.all.n))
        left = self._run(p, self.all, todo, k, arrays)  # seeds the upper bound u
        for cls in self.classes:
            todo, k = np.flatnonzero(left), np.zeros(int(left.sum()), dtype=np.int64)
            while len(todo):  # search exactly the ball u + R_c (k doubles if rounding bites)
                k = self._ball_k(p[todo], cls, np.sqrt(arrays[0][todo]), k)
                todo, k = todo[k > 0], k[k > 0]
                unsettled = self._run(p, cls, todo, k, arrays)
                todo, k = todo[unsettled], k[unsettled]
        out = np.empty_like(order)
        out[order] = np.arange(len(order))
        d2, q, face = arrays
        return np.sqrt(d2)[out], q[out], face[out]


def target_index(target: MeshTarget) -> ClosestPointIndex:
    """The exact index of a ``MeshTarget``'s mesh (its vertices as the casts see them,
    float32 widened to float64), built once per target and kept with it: the follow step's
    closest points and the metrics against the scan share it. Started early by
    ``prebuild_target_index``: its build is waited for."""
    def build():
        pending = target.cached(_PENDING, lambda: None)
        return pending.result() if pending is not None else _index_of_target(target)

    return target.cached("closest_point_index", build)


_PENDING = "closest_point_index_pending"
_PREBUILD = []  # the one thread that builds a scan's exact index while the registration goes on


def prebuild_target_index(target: MeshTarget) -> None:
    """Start ``target_index(target)``'s build in a background thread, if not built or started:
    the k-d tree builds and the large array passes release the GIL, so on two cores it is
    ready, or nearly, when the follow step asks (the same index, built once)."""
    if not _PREBUILD:
        from concurrent.futures import ThreadPoolExecutor

        _PREBUILD.append(ThreadPoolExecutor(1, thread_name_prefix="shert-index"))
    if not target.has_cached("closest_point_index"):
        target.cached(_PENDING, lambda: _PREBUILD[0].submit(_index_of_target, target))


@contextmanager
def prebuilt_index(target: MeshTarget, on: bool = True):
    """``prebuild_target_index(target)`` (``on``) for the ``with`` block; where the block fails,
    the build is cancelled if not started, else waited for: the index thread never outlives a
    failed run (nor queues the next run's build behind a stale one). A cancelled build is
    forgotten (``target_index`` builds anew); a finished one, or its error, stays for it."""
    if on:
        prebuild_target_index(target)
    try:
        yield
    except BaseException:
        pending = target.cached(_PENDING, lambda: None) if on else None
        if pending is not None and pending.cancel():
            target.forget(_PENDING)
        elif pending is not None:
            wait([pending])  # returns once the build ended; its error, if any, is not this run's
        raise


def _index_of_target(target: MeshTarget) -> ClosestPointIndex:
    return ClosestPointIndex(target.vertices.astype(np.float64), target.faces)


def closest_points(points: np.ndarray, vertices: np.ndarray,
                   faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact closest points on mesh (V, F) to ``points`` (n, 3).

    Returns distance (n,), closest point (n, 3), face index (n,).  Build a
    :class:`ClosestPointIndex` directly to reuse the tree across queries.
    """
    return ClosestPointIndex(vertices, faces).query(points)


# ---------------------------------------------------------------------------
# distance metrics
# ---------------------------------------------------------------------------

def icon_scale(vertices: np.ndarray, up_axis: int = 2) -> float:
    """ICON evaluation normalisation: ``1.758 / extent`` of the ground-truth mesh
    along ``up_axis`` (so the body is 1.758 units tall).  Pass it as ``scale`` to
    the ``*_cm`` metrics to report distances comparable with ICON-style tables."""
    h = np.ptp(np.asarray(vertices)[:, up_axis])
    return float(ICON_HEIGHT / h)


def _directed(src_v, src_f, dst_index: ClosestPointIndex, n_points: int, seed: int, areas=None):
    """Sample src (its face ``areas`` (M,) if known); return (sample face (n,), distance to
    dst (n,), closest dst face (n,))."""
    pts, sface = sample_surface(src_v, src_f, n_points, seed, areas)
    d, _, dface = dst_index.query(pts)
    return sface, d, dface


def p2s_cm(src_vertices, src_faces, dst_vertices, dst_faces, n_points: int = 100_000,
           seed: int = 0, scale: float = 1.0) -> float:
    """Mean exact distance (cm) from ``n_points`` area-uniform samples on src to surface dst
    (the paper's P2S is ``p2s_cm(ground truth, result)``)."""
    _, d, _ = _directed(src_vertices, src_faces, ClosestPointIndex(dst_vertices, dst_faces),
                        n_points, seed)
    return float(d.mean() * 100.0 * scale)


def chamfer_cm(a_vertices, a_faces, b_vertices, b_faces, n_points: int = 100_000,
               seed: int = 0, scale: float = 1.0) -> float:
    """Symmetric point-to-surface Chamfer (cm): mean of p2s(a->b) and p2s(b->a)."""
    ab = p2s_cm(a_vertices, a_faces, b_vertices, b_faces, n_points, seed, scale)
    ba = p2s_cm(b_vertices, b_faces, a_vertices, a_faces, n_points, seed + 1, scale)
    return 0.5 * (ab + ba)


def hole_face_mask(vertex_hole_mask: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M,) True for faces with at least one hole vertex."""
    return np.asarray(vertex_hole_mask, dtype=bool)[faces].any(axis=1)


def _outside_holes_cm(res_face, d_res, gt_closest_face, d_gt, hole_faces, scale):
    """Chamfer (cm) restricted to non-hole result faces, from directed samples."""
    keep_r, keep_g = ~hole_faces[res_face], ~hole_faces[gt_closest_face]
    if not keep_r.any() or not keep_g.any():
        return float("nan")
    return float(0.5 * (d_res[keep_r].mean() + d_gt[keep_g].mean()) * 100.0 * scale)


def chamfer_cm_outside_holes(res_vertices, res_faces, gt_vertices, gt_faces,
                             vertex_hole_mask, n_points: int = 100_000, seed: int = 0,
                             scale: float = 1.0) -> float:
    """Chamfer (cm) ignoring the hole (inpainted) part of the result.

    * result -> GT: area-uniform samples of the result kept only on faces that
      touch no hole vertex (a uniform sample of the non-hole surface), distance
      to the whole GT surface;
    * GT -> result: area-uniform GT samples whose closest face on the whole
      result mesh is a non-hole face, distance to the result.
    The value is the mean of both means (``nan`` if a side is empty).
    ``vertex_hole_mask`` (N_res,) marks result vertices lying in scan holes.
    """
    gt_index = ClosestPointIndex(gt_vertices, gt_faces)
    res_index = ClosestPointIndex(res_vertices, res_faces)
    rf, dr, _ = _directed(res_vertices, res_faces, gt_index, n_points, seed)
    _, dg, gf = _directed(gt_vertices, gt_faces, res_index, n_points, seed + 1)
    return _outside_holes_cm(rf, dr, gf, dg, hole_face_mask(vertex_hole_mask, res_faces), scale)


# ---------------------------------------------------------------------------
# normals
# ---------------------------------------------------------------------------

def normal_consistency(src_vertices, src_faces, dst_vertices, dst_faces,
                       n_points: int = 100_000, seed: int = 0) -> float:
    """Point-based normal consistency in [0, 1] (1 = perfect): mean |n_src . n_dst|
    of face normals at src samples and their exact closest points on dst.
    Orientation-blind (a face-flipped copy scores 1); see :func:`normal_image_error`."""
    pts, sface = sample_surface(src_vertices, src_faces, n_points, seed)
    _, _, dface = closest_points(pts, dst_vertices, dst_faces)
    ns = mesh_ops.face_normals(np.asarray(src_vertices, np.float64), src_faces)[sface]
    nd = mesh_ops.face_normals(np.asarray(dst_vertices, np.float64), dst_faces)[dface]
    return float(np.abs(_dot(ns, nd)).mean())


def _view_frames(up_axis: int, n_views: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera right, up and towards-camera unit axes, each (n_views, 3), for views
    rotated by 0, 180, 90, 270 degrees about ``up_axis``.  For Z-up (Blender)
    the cameras sit at -Y, +Y, +X, -X (front, back, right, left views)."""
    a, b = (up_axis + 1) % 3, (up_axis + 2) % 3  # e_a x e_b = e_up
    angles = np.radians([0.0, 180.0, 90.0, 270.0][:n_views])
    right = np.zeros((n_views, 3))
    back = np.zeros((n_views, 3))
    right[:, a], right[:, b] = np.cos(angles), np.sin(angles)
    back[:, a], back[:, b] = np.sin(angles), -np.cos(angles)
    up = np.zeros((n_views, 3))
    up[:, up_axis] = 1.0
    return right, up, back


def _view_rays(center, half, resolution, right, up, back):
    """Orthographic ray origins / directions (V*R*R, 3) float32; row 0 is the image top."""
    t = (np.arange(resolution) + 0.5) / resolution * 2.0 - 1.0
    x = half * t[None, :]          # columns, left to right
    y = -half * t[:, None]         # rows, top to bottom
    pix = (center + 2.0 * half * back[:, None, None]
           + x[None, ..., None] * right[:, None, None] + y[None, ..., None] * up[:, None, None])
    dirs = np.broadcast_to(-back[:, None, None], pix.shape)
    return pix.reshape(-1, 3).astype(np.float32), np.ascontiguousarray(dirs.reshape(-1, 3), np.float32)


def _frame(vertex_sets) -> tuple[np.ndarray, float]:
    """Centre of the joint bounding box and a half-size covering every view (1% margin)."""
    allv = np.concatenate([np.asarray(v, np.float64) for v in vertex_sets])
    center = 0.5 * (allv.min(axis=0) + allv.max(axis=0))
    return center, float(np.linalg.norm(allv - center, axis=1).max() * 1.01)


def render_normal_images(vertices, faces, resolution: int = 256, up_axis: int = 2,
                         center=None, half_size=None, smooth: bool = True):
    """Orthographic camera-space normal images from 4 views (front, back, right, left).

    One ``MeshTarget.cast_uv`` casts all rays.  Normals are unit (x right, y up,
    z towards the camera), interpolated vertex normals if ``smooth`` else face
    normals, oriented as the mesh (no flipping); misses are zero vectors.
    ``center`` (3,) / ``half_size`` (half the image side, metres) default to the
    mesh's own frame.  Returns normals (4, R, R, 3) float64 and hit mask (4, R, R).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if center is None or half_size is None:
        center, half_size = _frame([v])
    right, up, back = _view_frames(up_axis)
    origins, dirs = _view_rays(np.asarray(center, np.float64), half_size, resolution, right, up, back)
    _, prim, _, uv = MeshTarget(v, f).cast_uv(origins, dirs)
    prim = prim.astype(np.int64)
    ok = prim >= 0
    pf = prim[ok]
    if smooth:
        vn = mesh_ops.vertex_normals(v, f)
        u, w = uv[ok, 0, None].astype(np.float64), uv[ok, 1, None].astype(np.float64)
        n_ok = (1 - u - w) * vn[f[pf, 0]] + u * vn[f[pf, 1]] + w * vn[f[pf, 2]]
        n_ok /= np.maximum(np.linalg.norm(n_ok, axis=1, keepdims=True), 1e-20)
    else:
        n_ok = mesh_ops.face_normals(v, f)[pf]
    n = np.zeros((len(prim), 3))
    n[ok] = n_ok
    n = n.reshape(4, resolution * resolution, 3)
    cam = np.stack([np.einsum("vpd,vd->vp", n, axis) for axis in (right, up, back)], axis=-1)
    return cam.reshape(4, resolution, resolution, 3), ok.reshape(4, resolution, resolution)


def normal_image_error(src_vertices, src_faces, dst_vertices, dst_faces,
                       resolution: int = 256, up_axis: int = 2, encoding: str = "raw",
                       smooth: bool = True) -> float:
    """ICON / SHERT-style normal error between rendered normal images (0 = identical).

    Both meshes are rendered (:func:`render_normal_images`) from the same 4
    orthographic views framing both.  Per pixel the squared L2 difference of the
    3-vector normals is averaged over pixels hit by either mesh; a miss counts
    as a zero vector (rendering onto a black background).  ``encoding="raw"``
    compares unit normals in [-1, 1] (range [0, 4]); ``"color"`` compares
    (n + 1) / 2 colours on hits (range [0, 3] between two hits).
    """
    center, half = _frame([src_vertices, dst_vertices])
    ns, hs = render_normal_images(src_vertices, src_faces, resolution, up_axis, center, half, smooth)
    nd, hd = render_normal_images(dst_vertices, dst_faces, resolution, up_axis, center, half, smooth)
    if encoding == "color":
        ns, nd = np.where(hs[..., None], 0.5 * (ns + 1), 0.0), np.where(hd[..., None], 0.5 * (nd + 1), 0.0)
    elif encoding != "raw":
        raise ValueError("encoding must be 'raw' or 'color'")
    union = hs | hd
    if not union.any():
        return 0.0
    return float(_dot(ns - nd, ns - nd)[union].mean())


# ---------------------------------------------------------------------------
# mesh quality and holes
# ---------------------------------------------------------------------------

def mesh_quality(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Triangle quality: ``g_avg`` mean G (1 = all equilateral, see
    :func:`mesh_ops.triangle_quality`) and ``theta_lt30_pct`` percentage of faces
    whose smallest angle is below 30 degrees."""
    g, min_angle = mesh_ops.triangle_quality(np.asarray(vertices, np.float64), faces)
    return {"g_avg": float(g.mean()), "theta_lt30_pct": float((min_angle < 30.0).mean() * 100.0)}


def hole_fraction(vertex_hole_mask: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                  areas: np.ndarray | None = None) -> float:
    """Fraction in [0, 1] of the surface AREA made of faces touching a hole vertex (``areas``
    (M,): the faces' areas when the caller has them)."""
    area = mesh_ops.face_areas(np.asarray(vertices, np.float64), faces) if areas is None else areas
    total = area.sum()
    return float(area[hole_face_mask(vertex_hole_mask, faces)].sum() / total) if total > 0 else 0.0


def hole_vertex_fraction(vertex_hole_mask: np.ndarray) -> float:
    """Fraction in [0, 1] of vertices flagged as hole vertices."""
    return float(np.asarray(vertex_hole_mask, dtype=bool).mean())


def distortion_fraction(template_vertices: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                        face_edges: np.ndarray | None = None, max_stretch: float = 3.0) -> float:
    """Share in [0, 1] of faces of ``vertices`` (N, 3) that are shards against the same
    topology's ``template_vertices`` (N, 3): stretched more than ``max_stretch`` x or
    folded against a neighbour (``mesh_ops.distorted_face_mask``)."""
    from ..mesh_ops import distorted_face_mask, face_pairs

    pairs = face_pairs(faces, face_edges)
    return float(distorted_face_mask(template_vertices, vertices, faces, pairs, max_stretch).mean())


def registration_metrics(res_vertices, res_faces, gt_vertices, gt_faces, vertex_hole_mask=None,
                         n_points: int = 100_000, seed: int = 0, scale: float = 1.0,
                         gt_index: ClosestPointIndex | None = None) -> dict:
    """All registration metrics in one pass (one tree per mesh, two samplings).

    Keys: ``p2s_cm`` (GT samples -> result surface: P2S as ICON and the SHERT paper
    define it), ``p2s_over_3cm_fraction`` (the share of those samples farther than 3 cm x
    ``scale``), ``p2s_result_to_gt_cm`` (result samples -> GT surface, the other
    direction), ``chamfer_cm`` (mean of both), ``g_avg``, ``theta_lt30_pct`` (result mesh), and with a
    hole mask ``hole_fraction`` (area) and ``chamfer_cm_outside_holes``
    (see :func:`chamfer_cm_outside_holes`; project target < 0.5 cm).
    Distances are cm x ``scale`` (e.g. ``icon_scale(gt_vertices)``). ``gt_index``: the GT
    mesh's index when the caller has one (the scan's, shared with the follow step:
    ``target_index``, whose float32 vertices move a distance by < 1e-6 cm).
    """
    gt_index = gt_index if gt_index is not None else ClosestPointIndex(gt_vertices, gt_faces)
    res_index = ClosestPointIndex(res_vertices, res_faces)
    res_areas = face_areas_chunked(res_vertices, res_faces)  # once: the sampler's and the hole fraction's
    rf, dr, _ = _directed(res_vertices, res_faces, gt_index, n_points, seed, res_areas)
    _, dg, gf = _directed(gt_vertices, gt_faces, res_index, n_points, seed + 1)
    cm = 100.0 * scale
    out = {"p2s_cm": float(dg.mean() * cm), "p2s_over_3cm_fraction": float((dg * cm > 3.0).mean()),
           "p2s_result_to_gt_cm": float(dr.mean() * cm)}
    out["chamfer_cm"] = 0.5 * (out["p2s_cm"] + out["p2s_result_to_gt_cm"])
    out.update(mesh_quality(res_vertices, res_faces))
    if vertex_hole_mask is not None:
        out["hole_fraction"] = hole_fraction(vertex_hole_mask, res_vertices, res_faces, res_areas)
        out["chamfer_cm_outside_holes"] = _outside_holes_cm(
            rf, dr, gf, dg, hole_face_mask(vertex_hole_mask, res_faces), scale)
    return out
