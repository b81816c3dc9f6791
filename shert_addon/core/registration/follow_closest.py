"""The follow step's second phase: move the vertices the normal casts left off the scan
(armpits, a baggy crotch, hems and folds: the scan lies beside the vertex, not in front of
it) onto the scan's closest point, in 3-D, smoothly and with no fold.

Each iteration queries the closest scan point q of every movable vertex still off the scan
(``ClosestPointIndex``); q is a target when it lies within ``closest_reach``, the scan's
face there faces the way the result's vertex normal does (cos >= ``closest_agreement``: not
the other side of a thin sleeve, not the other leg's facing thigh), and no vertex already on
the scan that belongs elsewhere (more than ``claim_radius`` away in the rest pose) lies
within ``claim_gap`` of q (that scan is claimed by another part). The change X (K, 3) of the
free vertices (those off the scan and ``free_rings`` rings around them) solves the same
smooth problem as the first phase, per coordinate,

    min  sum_i w_i |X_i - (q_i - p_i)|^2 + lam * |L X|^2,   X = 0 on the fixed vertices,

anchors (vertices on the scan) held at 0 with ``anchor_weight``; targets the smooth change
misses by more than ``outlier`` are dropped. Faces it folds, turns, stretches or makes
shards of (``mesh_ops.shard_mask``, SNS's test) are pulled back as in the first phase
(``follow_solve._pull_back``). A vertex counts as on the scan when its closest point is a target
within ``on_scan``.

Its cost (issue 26, fourth pass; the same bits as the plain way, tests/test_follow_fast.py):
the scan's exact index is the target's, shared with the metrics; a vertex's closest point is
asked for once per position; the last test asks only where the scan may lie within
``on_scan``; the shard and fold tests cover the faces that can change; each free set's system
is formed and ordered once (``follow_solve.SmoothSolve``).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..mesh_ops import face_geometry_columns, face_normals, face_pairs, grow_vertex_set, pair_cosines, shard_mask, \
    unit_columns, vertex_normals
from .follow_solve import SmoothSolve, _bad_faces, _pull_back


def closest_targets(index, points: np.ndarray, normals: np.ndarray, reach: float, agreement: float,
                    oriented: bool, claimed_by: np.ndarray | None, rest: np.ndarray, rest_points: np.ndarray,
                    claim_gap: float, claim_radius: float, keys: np.ndarray | None = None,
                    bound: float | None = None) -> tuple[np.ndarray, ...]:
    """(offset q - p (K, 3), distance (K,), acceptable (K,) bool, claimed (K,) bool: rejected
    by the claim test alone, the scan's unit normal at q (K, 3)) of the closest scan points q
    of ``points`` (K, 3) with unit vertex normals (K, 3). ``index``: an :class:`ExactScanPoints`
    of the scan; ``claimed_by`` (S, 3): the result's vertices already on the scan, with their
    rest positions ``rest`` (S, 3); ``rest_points`` (K, 3): the rest positions of ``points``;
    ``keys`` (K,): the points' vertex indices (``ExactScanPoints.nearest``'s answers kept);
    ``bound``: only the points within it matter (None: ``reach``; the others may come back inf)."""
    dist, q, scan_normal = index.nearest(points, reach, keys, bound)
    cos = np.einsum("ij,ij->i", scan_normal, normals)
    ok = (dist <= reach) & ((cos if oriented else np.abs(cos)) >= agreement)
    far_part = np.zeros(len(points), bool)
    if claimed_by is not None and len(claimed_by) and ok.any():
        gap, who = cKDTree(claimed_by).query(q[ok], distance_upper_bound=claim_gap)
        near = np.isfinite(gap)
        rows = np.flatnonzero(ok)[near]
        far_part[rows] = np.linalg.norm(rest[who[near]] - rest_points[rows], axis=1) > claim_radius
    return q - points, dist, ok & ~far_part, far_part, scan_normal


class ExactScanPoints:
    """The scan's exact closest points and its face normals there: ``scan`` a
    ``targets.MeshTarget`` (its ``metrics.measures.target_index`` and ``vertex_tree``, shared
    with the metrics and the texture lookup) or (vertices (S, 3), faces (T, 3)) (a
    ``metrics.measures.ClosestPointIndex`` built on first use). Points whose nearest scan
    vertex (a KD-tree) lies more than ``margin`` beyond the reach are not queried (far points
    are the index's slow ones): distance inf. On a scan whose faces span more than about 2
    ``margin`` this may miss a point within reach (a target fewer, never a wrong one).
    ``n_keys``: points can be named by keys 0 .. n_keys - 1 (vertex indices): a point asked
    for again at the same position (bit for bit) is answered from its last answer (the
    index's answer depends on the point alone, so the answers are the same)."""

    def __init__(self, scan, margin: float = 0.01, n_keys: int = 0):
        if isinstance(scan, tuple):
            vertices, faces = scan
            self._tree, self._index = cKDTree(np.asarray(vertices, np.float64)), None
            self._build = lambda: _index_of(vertices, faces)  # noqa: E731
        else:
            self._tree, self._index, self._build = scan.vertex_tree, None, lambda: _target_index(scan)  # noqa: E731
        self.margin, self._reach = margin, None
        self._pos = np.zeros((n_keys, 3))  # the last asked position of each key
        self._bound = np.full(n_keys, -np.inf)  # the bound its answer holds to (-inf: never asked)
        self._answer = (np.full(n_keys, np.inf), np.zeros((n_keys, 3)), np.zeros((n_keys, 3)))
        self.queried = 0  # points sent to the exact index so far

    def nearest(self, points: np.ndarray, reach: float = np.inf, keys: np.ndarray | None = None,
                bound: float | None = None):
        """(distance (K,), closest point (K, 3), unit scan normal there (K, 3)) of points
        (K, 3), exact where the distance is at most ``bound`` (None: ``reach``); a point
        provably farther (``ClosestPointIndex.may_lie_within``) is not queried: inf, the point
        itself, 0. ``keys`` (K,) distinct ints below ``n_keys``: their names (answers kept)."""
        points = np.ascontiguousarray(points, np.float64)
        bound = reach if bound is None else bound
        if keys is None:
            return self._query(points, reach, bound)
        if reach != self._reach:
            self._bound[:], self._reach = -np.inf, reach
        same = (self._pos[keys].view(np.uint64) == points.view(np.uint64)).all(axis=1) & (self._bound[keys] >= bound)
        ask = keys[~same]
        if len(ask):
            self._pos[ask], self._bound[ask] = points[~same], bound
            for store, value in zip(self._answer, self._query(points[~same], reach, bound)):
                store[ask] = value
        return tuple(store[keys] for store in self._answer)

    def _query(self, points: np.ndarray, reach: float, bound: float):
        near = np.isfinite(self._tree.query(points, distance_upper_bound=reach + self.margin)[0])
        dist, q, normal = np.full(len(points), np.inf), points.copy(), np.zeros_like(points)
        if near.any():
            if self._index is None:
                self._index = self._build()
            if bound < reach:
                near[near] = self._index.may_lie_within(points[near], bound)
            dist[near], q[near], face = self._index.query(points[near])
            normal[near] = self._index.face_normal[face]
            self.queried += int(near.sum())
        return dist, q, normal


def _index_of(vertices: np.ndarray, faces: np.ndarray):
    from ..metrics.measures import ClosestPointIndex

    return ClosestPointIndex(np.asarray(vertices, np.float64), faces)


def _target_index(target):
    from ..metrics.measures import target_index

    return target_index(target)


class ShardTest:
    """SNS's shard test (a face stretched past ``max_stretch`` x the template's longest edge,
    or a folded pair of faces) against the posed template (N, 3), faces (M, 3); ``pairs``
    (P, 2): their ``mesh_ops.face_pairs`` if known (the sub-template keeps them)."""

    def __init__(self, template: np.ndarray, faces: np.ndarray, max_stretch: float = 3.0,
                 pairs: np.ndarray | None = None):
        self.faces_t = np.ascontiguousarray(np.asarray(faces, np.int32).T)
        self.pairs = face_pairs(faces) if pairs is None else pairs
        n, sq = face_geometry_columns(template, self.faces_t)
        self.longest = np.maximum(np.maximum(sq[0], sq[1]), sq[2])
        self.pair_cos = pair_cosines(unit_columns(n), self.pairs)
        self.max_stretch = max_stretch

    def __call__(self, vertices: np.ndarray) -> np.ndarray:
        """(M,) bool shards of ``vertices`` (N, 3)."""
        with np.errstate(invalid="ignore"):
            n, sq = face_geometry_columns(vertices, self.faces_t)
            return shard_mask(self.longest, self.pair_cos, n, sq, self.pairs, self.max_stretch)

    def around(self, touching: np.ndarray):
        """(faces (K,) sorted: the faces ``touching`` (int indices) and their edge neighbours,
        test: vertices (N, 3) -> (K,) bool shards among them) when only the corners of
        ``touching`` move: no other face's test can change (the same bits as ``__call__``
        on those faces)."""
        mark = np.zeros(self.faces_t.shape[1], bool)
        mark[touching] = True
        moving = mark[self.pairs].any(axis=1)
        mark[self.pairs[moving].ravel()] = True
        near = np.flatnonzero(mark)
        local = np.full(len(mark), -1, np.int64)
        local[near] = np.arange(len(near))
        pairs, pair_cos = local[self.pairs[moving]], self.pair_cos[moving]
        faces_t, longest = np.ascontiguousarray(self.faces_t[:, near]), self.longest[near]

        def test(vertices: np.ndarray) -> np.ndarray:
            with np.errstate(invalid="ignore"):
                n, sq = face_geometry_columns(vertices, faces_t)
                return shard_mask(longest, pair_cos, n, sq, pairs, self.max_stretch)

        return near, test


def follow_closest(template_vertices: np.ndarray, start: np.ndarray, faces: np.ndarray, scan, oriented: bool,
                   movable: np.ndarray, on_scan: np.ndarray, rest: np.ndarray, laplacian, adjacency, s,
                   counted: np.ndarray | None = None, pairs: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, dict]:
    """(vertices (N, 3), on_scan (N,) bool, figures) of the closest-point phase from the
    result ``start`` (N, 3) (the first phase's), the posed template (N, 3), faces (M, 3), the
    scan ``scan`` (a ``MeshTarget``, or its vertices (S, 3) and faces (T, 3); ``oriented``: its
    winding is consistent): its closest points by :class:`ExactScanPoints`. ``movable``
    (N,) bool; ``on_scan`` (N,) bool: vertices already on the scan (anchors, and the claims);
    ``rest`` (N, 3): the template's rest positions (the claim test's "elsewhere"); ``s``: a
    ``follow.FollowSettings``; ``counted``: the vertices tested for ``on_scan`` at the end
    (None: the movable ones); ``pairs``: the faces' ``face_pairs`` if known. Figures:
    vertices moved, the mean and largest move (mm), faces pulled back, targets rejected by
    the claim test (last iteration)."""
    s = dataclasses.replace(s, max_turn=s.closest_max_turn, outlier=s.closest_outlier,
                            smoothness=s.closest_smoothness, resolves=s.closest_resolves)
    movable = np.asarray(movable, bool)
    tn = face_normals(template_vertices, faces, normalize=False)
    ta = np.linalg.norm(tn, axis=1)
    tn = tn / np.maximum(ta, 1e-30)[:, None]
    shards = ShardTest(template_vertices, faces, getattr(s, "max_stretch", 3.0), pairs)
    lap = laplacian.tocsc()
    base = np.asarray(start, np.float64)
    total = np.zeros_like(base)
    pos = lambda change: base + change  # noqa: E731
    bad_before = _bad_faces(base, faces, tn, ta, s.max_turn) | shards(base)
    claiming = np.asarray(on_scan, bool).copy()  # on the scan: their scan is taken (fixed vertices too)
    anchored = claiming & movable
    idx = np.flatnonzero(movable)
    pulled, claimed = 0, 0
    exact = ExactScanPoints(scan, n_keys=len(base))
    incident = _incidence(faces, len(base))
    for _ in range(max(0, s.closest_iterations)):
        now = pos(total)
        off = idx[~anchored[idx]]
        if not len(off):
            break
        normals = _normals_at(now, faces, incident, off)
        claims = np.flatnonzero(claiming)
        h, dist, ok, taken, _ = closest_targets(exact, now[off], normals[off], s.closest_reach, s.closest_agreement,
                                             oriented, now[claims], rest[claims], rest[off], s.claim_gap,
                                             s.claim_radius, keys=off)
        claimed = int(taken.sum())
        h = h * np.minimum(1.0, s.closest_step / np.maximum(dist, 1e-12))[:, None]  # met part way
        anchored[off[ok & (dist <= 0.5 * s.on_scan)]] = True
        claiming |= anchored
        go = ok & (dist > 0.5 * s.on_scan)
        if not go.any():
            break
        free = grow_vertex_set(off[go], adjacency, s.free_rings)
        free = free[movable[free]]
        goal = np.zeros((len(free), 3))
        w = np.where(anchored[free], s.anchor_weight, 0.0)
        at = np.searchsorted(free, off[go])
        goal[at] = h[go]
        w[at] = 1.0
        solve = SmoothSolve(free, lap, s.smoothness)
        x = solve(goal, w)
        w = w * ((np.linalg.norm(x - goal, axis=1) < s.outlier) | anchored[free])
        x = solve(goal, w)
        found = [0]
        x = _pull_back(x, total, free, goal, w, faces, tn, ta, bad_before, solve, adjacency, s, pos, found,
                       extra=shards)
        pulled += found[0]
        if x is None:
            break
        total = total.copy()
        total[free] += x
    final = pos(total)
    tested = idx if counted is None else np.flatnonzero(counted)
    normals = _normals_at(final, faces, incident, tested)
    claims = np.flatnonzero(claiming)
    _, dist, ok, _, _ = closest_targets(exact, final[tested], normals[tested], s.closest_reach, s.closest_agreement,
                                        oriented, final[claims], rest[claims], rest[tested], s.claim_gap,
                                        s.claim_radius, keys=tested, bound=s.on_scan)
    on = np.zeros(len(base), bool)
    on[tested[ok & (dist <= s.on_scan)]] = True
    moved = np.linalg.norm(total, axis=1)
    some = moved > 1e-4
    figures = {"closest_moved": int(some.sum()),
               "closest_mean_move_mm": round(float(moved[some].mean() * 1e3) if some.any() else 0.0, 3),
               "closest_max_move_mm": round(float(moved.max() * 1e3), 2), "closest_pulled_back_faces": pulled,
               "closest_claimed": claimed}
    return final, on, figures


def _incidence(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """(N, M) vertex-face incidence (CSR: a row's faces in index order)."""
    m = len(faces)
    return sp.csr_matrix((np.ones(3 * m, bool), (np.asarray(faces).ravel(), np.repeat(np.arange(m), 3))), (n, m))


def _normals_at(vertices: np.ndarray, faces: np.ndarray, incident: sp.csr_matrix, which: np.ndarray) -> np.ndarray:
    """``mesh_ops.vertex_normals`` (N, 3), right (the same bits) at the vertices ``which``
    alone: from the faces around them, summed in the same order."""
    around = np.unique(incident[which].indices)
    return vertex_normals(vertices, faces[around])
