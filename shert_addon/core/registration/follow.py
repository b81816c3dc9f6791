"""The final follow step: move the completed result onto the scan wherever the scan lies
within reach (folds, a baggy crotch, sleeves, hems, completed bands a cm or two off it).

Each iteration casts from every movable result vertex along +/- its template normal (the
result keeps SNS's form, template + d * normal; the nearer hit within ``reach`` whose normal
agrees with the template normal by ``normal_agreement``), then solves for a smooth change x
(N,) of the displacement of the vertices off the scan and a few rings around them:

    min  sum_i w_i (x_i - h_i)^2 + lam * |L x|^2,   x = 0 on the fixed vertices,

h_i the hit's offset, w_i 1 where a hit was found (0 elsewhere), L the graph Laplacian: one
sparse SPD solve (``sparse_solve.solve_spd``), redone without the hits it misses by more
than ``outlier`` (another surface). Faces the step folds (their normal turned more than
``max_turn`` from the template face's) or stretches are pulled back until none is left: the
hits around them dropped and the smooth change solved again (``pullback`` "resolve"), then
the change around what still folds scaled down over a taper of rings. Vertices that end within ``on_scan`` of the scan count as sampled afterwards.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp  # noqa: F401 (the signatures' types)

from ..mesh_ops import face_normals, grow_vertex_set, vertex_normals
from .follow_closest import follow_closest
from .follow_solve import SmoothSolve, _bad_faces, _pull_back
from .targets import MeshTarget, Target


@dataclass
class FollowSettings:
    """enabled: run the step; reach (metres): the farthest a vertex is moved per iteration
    (and the cast range); normal_agreement: min cos between the hit's normal and the vertex
    normal; smoothness: lam of the Laplacian regulariser; iterations; on_scan (metres): a
    vertex this close to the scan afterwards counts as sampled; max_turn (radians): a face
    turned more than this from the template face is pulled back; outlier (metres): a hit
    the smooth solve misses by more is dropped (another surface) and the solve redone;
    anchor_weight: the data weight of vertices already on the scan (1 for those off it: the
    change bends in the completed band, not in the sampled patch beside it);
    parts: the body part labels that move (hands, feet, face and head keep their
    evidence-decided surface: a hat's brim or a shoe lies far from any template face)."""

    enabled: bool = True
    reach: float = 0.03
    normal_agreement: float = 0.5
    smoothness: float = 0.5
    iterations: int = 3
    on_scan: float = 0.002
    max_turn: float = 1.2
    outlier: float = 0.004
    anchor_weight: float = 20.0
    parts: tuple[str, ...] = ("body",)
    pullback: str = "resolve"  # "resolve": drop the hits around a folded face and solve again (the smooth
    # change fills them), then a tapered scale-down; "scale": the change around it x0.3 (the first version)
    taper_rings: int = 3  # a scale-down fades out over this many rings around the pulled-back vertices
    free_rings: int = 4  # the solve's free set: the vertices off the scan and this many rings around them
    resolves: int = 4  # "resolve": the solves without the dropped hits before the scale-down
    # the second phase (follow_closest.py): the vertices still off the scan moved in 3-D onto its closest point
    closest: bool = True
    closest_reach: float = 0.03  # metres: the farthest closest point taken
    closest_agreement: float = 0.5  # min cos between the scan's face there and the result's vertex normal
    closest_iterations: int = 4
    claim_gap: float = 0.004  # metres: a target this near a vertex on the scan from elsewhere is claimed
    claim_radius: float = 0.04  # metres (rest pose): "elsewhere" is farther than this from the vertex
    max_stretch: float = 3.0  # the shard test's stretch (SNS's t_stretch)
    closest_max_turn: float = 1.45  # radians: the second phase's face turn limit (< pi/2: never flipped; its
    # faces may lie on the scan beside the template's, an armpit's wall)
    closest_outlier: float = 0.01  # metres: the second phase's ``outlier``
    closest_parts: tuple[str, ...] = ("body",)  # the part labels the second phase moves (not the template parts)
    closest_smoothness: float = 0.5  # the second phase's lam
    closest_resolves: int = 4  # the second phase's ``resolves``
    closest_step: float = 0.008  # metres: the longest move an iteration aims at (a target farther is met part way)


def _hits(target: Target, vertices: np.ndarray, normals: np.ndarray, s: FollowSettings, start: float = 1e-3):
    """(signed distance along ``normals`` (K,), valid (K,)) from ``vertices`` (K, 3): the
    nearer acceptable hit of a ray along +n cast from ``start`` behind the vertex and one
    along -n cast from ``start`` ahead of it (a vertex on the scan is found at ~0)."""
    t_plus, _, n_plus = target.cast_pair(vertices - start * normals, normals, s.reach + start)
    t_minus, _, n_minus = target.cast_pair(vertices + start * normals, normals, s.reach + start)
    oriented = getattr(target, "oriented", True)
    d = np.stack([t_plus[0] - start, -(t_minus[1] - start)])  # (2, K) signed along +n
    cos = np.stack([np.einsum("ij,ij->i", n_plus[0], normals), np.einsum("ij,ij->i", n_minus[1], normals)])
    ok = np.isfinite(d) & ((cos if oriented else np.abs(cos)) >= s.normal_agreement)
    d = np.where(ok, d, np.inf)
    best = d[np.argmin(np.abs(d), axis=0), np.arange(len(vertices))]
    valid = np.isfinite(best)
    return np.where(valid, best, 0.0).astype(np.float64), valid


class _Casts:
    """:func:`_hits` of the vertices (N) along their template normals (N, 3), kept: a vertex
    asked for again at the same offset ``d`` (bit for bit) is answered from its last casts
    (targets cast ray by ray: a ray's hit does not depend on the others in its batch)."""

    def __init__(self, target: Target, template: np.ndarray, normals: np.ndarray, s: FollowSettings):
        self.target, self.template, self.normals, self.s = target, template, normals, s
        n = len(template)
        self._d, self._asked = np.zeros(n), np.zeros(n, bool)
        self._h, self._ok = np.zeros(n), np.zeros(n, bool)

    def __call__(self, rows: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(signed distance (K,), valid (K,)) of :func:`_hits` at the vertices ``rows`` (K,)
        offset by ``d`` (N,) along their normals."""
        ask = rows[~(self._asked[rows] & (self._d[rows].view(np.uint64) == d[rows].view(np.uint64)))]
        if len(ask):
            points = self.template[ask] + d[ask, None] * self.normals[ask]
            self._h[ask], self._ok[ask] = _hits(self.target, points, self.normals[ask], self.s)
            self._d[ask], self._asked[ask] = d[ask], True
        return self._h[rows], self._ok[rows]


def follow_scan(template_vertices: np.ndarray, template_normals: np.ndarray, displacement: np.ndarray,
                faces: np.ndarray, target: Target, movable: np.ndarray, laplacian: sp.csr_matrix,
                adjacency: sp.csr_matrix, settings: FollowSettings | None = None,
                counted: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """(new displacement (N,), on_scan (N,) bool, figures) of the follow step on the result
    ``template_vertices + displacement * template_normals`` (N, 3), faces (M, 3): each
    movable vertex is moved along its template normal (the result keeps SNS's form) onto the
    scan hit within reach, smoothly; ``movable`` (N,) bool; ``counted`` (N,) bool: the
    vertices tested for ``on_scan`` at the end (None: the movable ones). Figures: vertices moved, the mean
    and largest move (mm), faces pulled back, the share of movable vertices on the scan
    before and after."""
    s = settings or FollowSettings()
    d = np.asarray(displacement, np.float64).copy()
    movable = np.asarray(movable, bool)
    tn = face_normals(template_vertices, faces, normalize=False)
    ta = np.linalg.norm(tn, axis=1)
    tn = tn / np.maximum(ta, 1e-30)[:, None]
    lap = laplacian.tocsc()
    idx = np.flatnonzero(movable)
    pos = lambda dd: template_vertices + dd[:, None] * template_normals  # noqa: E731
    bad_before = _bad_faces(pos(d), faces, tn, ta, s.max_turn)
    casts = _Casts(target, template_vertices, template_normals, s)
    h, ok = casts(idx, d)  # the first iteration's casts too
    on_before = ok & (np.abs(h) <= s.on_scan)
    pulled = 0
    for it in range(max(0, s.iterations)):
        if it:
            h, ok = casts(idx, d)  # cast again where the last iteration moved a vertex
        off = ok & (np.abs(h) > 0.5 * s.on_scan)
        if not off.any():
            break
        # the free set: the vertices off the scan and a few rings around them (anchored by their hits)
        free = grow_vertex_set(idx[off], adjacency, s.free_rings)
        free = free[movable[free]]
        at = np.searchsorted(idx, free)
        goal = h[at] * ok[at]
        anchor = ok[at] & (np.abs(goal) <= 0.5 * s.on_scan)  # on the scan already: held firmly
        w = ok[at] * np.where(anchor, s.anchor_weight, 1.0)
        solve = SmoothSolve(free, lap, s.smoothness)
        x = solve(goal, w)
        # hits off the scan that the smooth change misses by more than ``outlier``: another surface
        # (vertices already on the scan stay anchors)
        w = w * ((np.abs(x - goal) < s.outlier) | anchor)
        x = solve(goal, w)
        found = [0]
        x = _pull_back(x, d, free, goal, w, faces, tn, ta, bad_before, solve, adjacency, s, pos, found)
        pulled += found[0]
        if x is None:
            break  # could not mend it: keep the displacement before this iteration
        d = d.copy()
        d[free] += x
    tested = idx if counted is None else np.flatnonzero(counted)
    h1, ok1 = casts(tested, d)
    on_scan = np.zeros(len(d), bool)
    on_scan[tested[ok1 & (np.abs(h1) <= s.on_scan)]] = True
    moved = np.abs(d - displacement)
    some = moved > 1e-4
    figures = {"moved": int(some.sum()), "mean_move_mm": round(float(moved[some].mean() * 1e3) if some.any() else 0.0, 3),
               "max_move_mm": round(float(moved.max() * 1e3), 2), "pulled_back_faces": pulled,
               "on_scan_before": round(float(on_before.mean()) if len(idx) else 0.0, 4),
               "on_scan": round(float(on_scan[idx].mean()) if len(idx) else 0.0, 4)}
    return d, on_scan, figures


def _closest_phase(result, start: np.ndarray, target: MeshTarget, movable: np.ndarray, on_scan: np.ndarray,
                   counted: np.ndarray, s: FollowSettings):
    """``follow_closest.follow_closest`` on the first phase's result ``start`` (N, 3): the
    vertices SNS sampled or the first phase put on the scan anchor it and claim their scan."""
    st = result.subtemplate
    sampled = (on_scan | ~np.asarray(result.hole_mask, bool)) & counted
    rest = st.rest_vertices(result.params.shape)
    return follow_closest(result.template_posed, start, st.faces, target, target.oriented, movable, sampled, rest,
                          st.laplacian, st.adjacency, s, counted=_changeable(result, counted, on_scan),
                          pairs=st.face_pairs)


def _changeable(result, counted: np.ndarray, on_scan: np.ndarray) -> np.ndarray:
    """(N,) bool: the ``counted`` vertices whose masks the closest-point phase's on-scan test
    can still change (in a hole or completed, and not on the scan after the first phase);
    the others' test would change nothing."""
    return counted & (np.asarray(result.hole_mask, bool) | np.asarray(result.completed_mask, bool)) & ~on_scan


def follow_result(result, target: Target, settings: FollowSettings | None = None, keep: np.ndarray | None = None):
    """Run :func:`follow_scan` on a ``pipeline.RegistrationResult`` in place: posed and rest
    vertices, the displacement (the offset along the template normal), the hole and
    completed masks (vertices now on the scan count as sampled), the hole fraction,
    ``result.follow`` (the figures) and ``timings["follow_s"]``. The template parts
    (``result.template_mask``), ``keep`` (N,) bool and ``result.excluded`` do not move."""
    import time

    from ..metrics.measures import hole_fraction

    s = settings or FollowSettings()
    if not s.enabled:
        return result
    t = time.perf_counter()
    st = result.subtemplate
    labels = [st.body.part_labels.index(p) for p in s.parts if p in st.body.part_labels]
    kept = np.zeros(st.n_vertices, bool)
    for mask in (result.template_mask, keep, result.excluded):
        if mask is not None:
            kept |= np.asarray(mask, bool)
    fixed = kept | ~np.isin(st.vertex_part, labels)
    normals = vertex_normals(result.template_posed, st.faces)
    displacement = np.einsum("ij,ij->i", result.posed_vertices - result.template_posed, normals)
    d, on_scan, figures = follow_scan(result.template_posed, normals, displacement, st.faces, target, ~fixed,
                                      st.laplacian, st.adjacency, s, counted=~kept)
    final = result.posed_vertices + (d - displacement)[:, None] * normals
    if s.closest and isinstance(target, MeshTarget):
        reach = kept | ~np.isin(st.vertex_part, [st.body.part_labels.index(p) for p in s.closest_parts
                                                 if p in st.body.part_labels])
        final, on_closest, more = _closest_phase(result, final, target, ~reach, on_scan, ~kept, s)
        on_scan |= on_closest
        figures.update(more)
        d = np.einsum("ij,ij->i", final - result.template_posed, normals)
    result.posed_vertices = final
    result.rest_vertices = st.unpose(final, result.params.shape, result.params.pose)
    result.displacement = d
    before = float(result.hole_fraction)
    result.hole_mask = result.hole_mask & ~on_scan
    result.completed_mask = result.completed_mask & ~on_scan
    result.hole_fraction = hole_fraction(result.hole_mask, result.template_posed, st.faces)
    result.follow = {**figures, "hole_fraction_before": round(before, 6), "hole_fraction": round(float(result.hole_fraction), 4)}
    result.timings["follow_s"] = time.perf_counter() - t
    return result
