"""Hand placement: the wrist moved (shoulder and elbow solved, a two-bone IK) onto the scan's
hand where the fit left the hand a few cm beside it.

The hand search (``hands._search_side``) turns the forearm about its elbow and the wrist
about itself: it cannot move the wrist along the arm or across onto the other arm, and a
hand 3-9 cm off its scan (the dressed family's crossed arms, fists along the arm) keeps the
template's hand beside the scan's. Here wrist targets on a grid around the fitted wrist
(``GRID_M`` apart, within ``REACH_M``, then finer around the best) are reached by turning the
upper arm about the shoulder and the forearm about the new elbow, the elbow kept on the side it
bends to (the IK solution nearest the fitted elbow). Each candidate, open or fist, moves the
whole arm (upper arm, forearm, hand) rigidly and is scored by ``hands.hand_cost`` against the
scan sampled around the arm (points the rest of the body explains are its own). The placement
is tried only for a hand mostly off the scan (``OFF_SHARE``) and taken only when the body posed
by it beats the fitted arm by ``MIN_GAIN_M``, puts the hand on the scan (``ON_SHARE``), keeps the forearm on its own surface
(``FOREARM_WORSE_M``) and moves
the hand at least ``MIN_MOVE_M``; the hand search then runs from it. Two proposals: the best
wrist target of the grids (the hand keeps its turn on the forearm) and the hand (open, fist)
moved by a trimmed ICP onto the samples no part explains, the ICP's taken only when it beats
the grid's by ``MIN_GAIN_M``. anny rig only.
"""
from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

from ..body.lbs import rotvec_to_matrix, matrix_to_rotvec
from ..inputs.params import BodyParams, Pose
from .hands import CLIP_M, OWN_M, _local, _to_scan, curled, hand_cost, owned_samples
from .limbs import dominant_bones, forearm_vertices, shortest_turns

ENABLED = True  # False: the fitted arms are kept (the hand search alone, as before)
REACH_M = 0.10  # wrist targets within this distance of the fitted wrist
GRID_M = 0.025  # the first grid's step (open hand); then GRID_M / 2 and / 4 around the best (+-1 step), open or fist
SAMPLES = 6000  # scan samples on the faces around the arm
AROUND_M = 0.05  # scan faces this close to the arm reached by any target are sampled
MAX_MOVING = 700  # arm vertices scored (evenly subsampled)
MAX_NEAR = 1500  # scan samples scored (evenly subsampled)
CLOSURES = (0.0, 1.0)  # open hand or fist while placing (the hand search chooses the closure after)
FITTED_OK_M = 0.006  # a fitted arm this close (the cost) is not moved
ON_M = 0.01  # a hand vertex this close to a scan sample of its own lies on the scan
OFF_SHARE = 0.5  # only a hand with less than this share of its vertices on the scan is moved ...
FOREARM_WORSE_M = 0.003  # ... and not where the forearm leaves its own surface by more than this (mean)
ON_SHARE = 0.55  # ... and only to where at least this share is (hands on hips, a jacket's flap: kept)
MIN_GAIN_M = 0.005  # the placed arm must beat the fitted one by this (summed mean distances); the ICP's the grid's
MIN_MOVE_M = 0.015  # smaller moves (the hand's vertices, mean) are left to the hand search's own turns
MIN_LONE = 30  # fewer unexplained samples around the hand: no hand to move onto
ICP_FROM_M, ICP_TO_M, ICP_ITERS = 0.06, 0.015, 12  # the hand's ICP onto those samples: pair radius, iterations
STRAIGHT = 0.995  # the shoulder-wrist distance is kept under this share of the arm's length


def two_bone_ik(shoulder: np.ndarray, elbow: np.ndarray, wrist: np.ndarray, targets: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For wrist ``targets`` (C, 3): (C, 3, 3) world turns of the upper arm about ``shoulder`` and
    (C, 3, 3) of the forearm about the new elbow (applied after the first), and (C, 3) the wrists
    they reach (the targets pulled into the arm's reach). The bone lengths are kept; the elbow
    is the solution nearest the fitted ``elbow`` (3,)."""
    a, b = np.linalg.norm(elbow - shoulder), np.linalg.norm(wrist - elbow)
    rel = targets - shoulder
    d = np.linalg.norm(rel, axis=1)
    d_ok = np.clip(d, abs(a - b) + 1e-4, STRAIGHT * (a + b))
    u = rel / np.maximum(d, 1e-9)[:, None]
    reached = shoulder + u * d_ok[:, None]
    x = (a * a - b * b + d_ok * d_ok) / (2.0 * d_ok)
    r = np.sqrt(np.maximum(a * a - x * x, 0.0))
    e0 = elbow - shoulder
    perp = e0 - (u @ e0)[:, None] * u
    n = np.linalg.norm(perp, axis=1)
    fallback = np.cross(u, [0.0, 0.0, 1.0])
    perp = np.where(n[:, None] > 1e-6, perp / np.maximum(n, 1e-12)[:, None],
                    fallback / np.maximum(np.linalg.norm(fallback, axis=1), 1e-12)[:, None])
    new_elbow = shoulder + x[:, None] * u + r[:, None] * perp
    upper = _turns_each(e0 / a, (new_elbow - shoulder) / a)
    fore_dir = np.einsum("cij,j->ci", upper, (wrist - elbow) / b)
    want = (reached - new_elbow) / b
    fore = _turns_each_pairs(fore_dir, want)
    return upper, fore, reached


def _turns_each(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(C, 3, 3) the smallest turns taking unit a (3,) to each unit b (C, 3)."""
    return shortest_turns(a, b / np.linalg.norm(b, axis=1, keepdims=True))


def _turns_each_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(C, 3, 3) the smallest turns taking each unit a (C, 3) to the unit b (C, 3) beside it."""
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=1)
    c = np.clip(np.einsum("ci,ci->c", a, b), -1.0, 1.0)
    axis = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], 0.0)
    return rotvec_to_matrix(axis * np.arctan2(s, c)[:, None])


class ArmScene:
    """One arm's placement: the scan sampled around the arm's reach, the arm's vertices posed
    open and as a fist, scored rigidly for (upper turn, forearm turn) candidates."""

    def __init__(self, body, params: BodyParams, rotations: np.ndarray, side: str, vertices, faces,
                 centroids, labels, seed: int):
        self.body, self.side, self.rotations = body, side, rotations
        self.pose = lambda r: body.pose(params.shape, Pose(r, params.pose.translation))  # noqa: E731
        posed = self.pose(rotations)
        dominant = dominant_bones(body)
        upper_bones = [body.bone_index(n + side) for n in ("upperarm01", "upperarm02")]
        hand = np.flatnonzero(labels == f"hand{side}")
        fore = np.union1d(hand, forearm_vertices(body, side))
        upper = np.setdiff1d(np.flatnonzero(np.isin(dominant, upper_bones)), fore)
        arm = np.union1d(fore, upper)
        moving = arm[np.linspace(0, len(arm) - 1, min(MAX_MOVING, len(arm))).astype(int)]
        self.moving, self.is_upper = moving, np.isin(moving, upper)
        self.ua, self.la = body.bone_index("upperarm01" + side), body.bone_index("lowerarm01" + side)
        self.wb = body.bone_index("wrist" + side)
        self.shoulder, self.elbow = posed.joints[self.ua], posed.joints[self.la]
        self.wrist = posed.joints[self.wb]
        rest = np.setdiff1d(np.arange(body.n_vertices), arm)
        around = cKDTree(posed.vertices[fore]).query(centroids, k=1, distance_upper_bound=REACH_M + AROUND_M)[0]
        local = np.flatnonzero(np.isfinite(around))
        self.ok = len(local) >= 20
        if not self.ok:
            return
        points, self.tree, d_rest, self.owned = owned_samples(vertices, faces[local], SAMPLES, seed,
                                                              posed.vertices[rest])
        self.anyone = np.zeros(len(points), dtype=bool)
        near = np.flatnonzero(~self.owned)
        near = near[np.linspace(0, len(near) - 1, min(MAX_NEAR, len(near))).astype(int)] if len(near) else near
        self.near, self.near_rest = points[near], d_rest[near]
        self.by_closure = [self.pose(curled(body, rotations, side, c)).vertices[moving] for c in CLOSURES]
        self.upper_tree = cKDTree(self.by_closure[0][self.is_upper])
        self.is_hand = np.isin(moving, hand)
        lower_bones = [body.bone_index(n + side) for n in ("lowerarm01", "lowerarm02")]
        self.forearm = np.setdiff1d(np.flatnonzero(np.isin(dominant, lower_bones)), hand)  # the forearm's skin
        centre = posed.vertices[hand].mean(axis=0)
        reach = float(np.linalg.norm(posed.vertices[hand] - centre, axis=1).max())
        d_arm = cKDTree(posed.vertices[np.setdiff1d(arm, hand)]).query(points, k=1)[0]
        lone = ~self.owned & (d_arm > OWN_M) & (np.linalg.norm(points - centre, axis=1) < reach + REACH_M)
        self.lone = points[lone]  # the samples neither the rest of the body nor the fitted arm explains
        self.fore_trees = [cKDTree(v[~self.is_upper]) for v in self.by_closure]

    def moved(self, upper: np.ndarray, fore: np.ndarray, k: int) -> np.ndarray:
        """(M, 3) the arm's vertices moved rigidly by one candidate (turns (3, 3) each)."""
        v, s, e = self.by_closure[k], self.shoulder, self.elbow
        new_elbow = s + upper @ (e - s)
        out = new_elbow + (v - e) @ (fore @ upper).T
        out[self.is_upper] = s + (v[self.is_upper] - s) @ upper.T
        return out

    def best(self, upper: np.ndarray, fore: np.ndarray, closures: tuple[int, ...]) -> tuple[int, int]:
        """(candidate, closure index) of the cheapest of the candidates (C turns each) with each of
        ``closures`` by ``hand_cost``, all in batched queries: the scan term on the moved vertices,
        the near term on the near samples taken back into each rigid piece's fitted frame."""
        s, e = self.shoulder, self.elbow
        new_elbow = s + np.einsum("cij,j->ci", upper, e - s)
        both = np.einsum("cij,cjk->cik", fore, upper)
        q = self.near
        up_back = s + np.einsum("cpi,cij->cpj", q[None] - s, upper)  # U^T (q - s), rows
        d_up = self.upper_tree.query(up_back.reshape(-1, 3), k=1, distance_upper_bound=CLIP_M)[0]
        d_up = d_up.reshape(len(upper), -1)
        fore_back = e + np.einsum("cpi,cij->cpj", q[None] - new_elbow[:, None], both)
        cost = np.full((len(upper), len(closures)), np.inf)
        for j, k in enumerate(closures):
            moved = np.stack([self.moved(u, f, k) for u, f in zip(upper, fore)])
            first = _to_scan(moved.reshape(-1, 3), self.tree, self.owned).reshape(len(upper), -1).mean(axis=1)
            d_fore = self.fore_trees[k].query(fore_back.reshape(-1, 3), k=1, distance_upper_bound=CLIP_M)[0]
            d = np.minimum(np.minimum(d_up, d_fore.reshape(len(upper), -1)), self.near_rest[None])
            cost[:, j] = first + (np.minimum(d, CLIP_M).mean(axis=1) if len(q) else 0.0)
        c, j = np.unravel_index(int(np.argmin(cost)), cost.shape)
        return int(c), closures[j]

    def rotations_of(self, upper: np.ndarray, fore: np.ndarray) -> np.ndarray:
        """The bone rotations of a candidate (the upper arm's and the forearm's local rotations)."""
        rot = self.rotations.copy()
        posed = self.pose(rot)
        rot[self.ua] = _local(rot, self.ua, posed.world_frames[self.ua, :3, :3], upper)
        posed = self.pose(rot)
        rot[self.la] = _local(rot, self.la, posed.world_frames[self.la, :3, :3], fore)
        return rot

    def true_cost(self, rotations: np.ndarray) -> float:
        """The best over ``CLOSURES`` of ``hand_cost`` with the body posed by ``rotations``."""
        return self.judge(rotations)[0]

    def forearm_off(self, rotations: np.ndarray) -> float:
        """Mean clipped distance (m) of the forearm's vertices (all, the hand left out) to the scan
        samples (any: the scene counts the fitted forearm's as the rest's), the body posed by ``rotations``."""
        return float(_to_scan(self.pose(rotations).vertices[self.forearm], self.tree, self.anyone).mean())

    def judge(self, rotations: np.ndarray) -> tuple[float, float]:
        """(cost, on-scan share): the best over ``CLOSURES`` of ``hand_cost`` and of the share of
        the hand's vertices within ``ON_M`` of a scan sample the rest of the body does not own,
        with the body posed by ``rotations``."""
        cost, share = np.inf, 0.0
        for c in CLOSURES:
            v = self.pose(curled(self.body, rotations, self.side, c)).vertices[self.moving]
            cost = min(cost, hand_cost(v, self.tree, self.owned, self.near, self.near_rest))
            share = max(share, float((_to_scan(v[self.is_hand], self.tree, self.owned) < ON_M).mean()))
        return cost, share


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,)) minimising |a R^T + t - b| over paired points a, b (N, 3)."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    r = vt.T @ fix @ u.T
    return r, cb - r @ ca


def hand_onto_lone(hand: np.ndarray, lone: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, t): the rigid move of the hand's vertices ``hand`` (H, 3) onto the scan samples
    ``lone`` (L, 3) no other part explains, by a trimmed ICP from the centroids' offset (each
    sample to its nearest hand vertex, pairs within a radius shrinking from ``ICP_FROM_M`` to
    ``ICP_TO_M``); None with too few samples."""
    if len(lone) < MIN_LONE:
        return None
    tree = cKDTree(hand)
    r, t = np.eye(3), lone.mean(axis=0) - hand.mean(axis=0)
    for radius in np.linspace(ICP_FROM_M, ICP_TO_M, ICP_ITERS):
        d, at = tree.query((lone - t) @ r, k=1)  # samples into the hand's fitted frame: R^T (q - t)
        keep = d < radius
        if keep.sum() < MIN_LONE:
            return None
        r, t = _kabsch(hand[at[keep]], lone[keep])
    return r, t


def _grid(step: float, reach: float) -> np.ndarray:
    """(G, 3) offsets on a cubic grid of ``step`` within the ball of radius ``reach``."""
    n = int(round(reach / step))
    g = np.array(list(itertools.product(range(-n, n + 1), repeat=3)), dtype=np.float64) * step
    return g[np.linalg.norm(g, axis=1) <= reach + 1e-9]


def _grid_proposal(scene: ArmScene) -> np.ndarray:
    """The rotations of the best wrist target on the grids (the hand keeps its turn on the forearm)."""
    centre, closures = scene.wrist, (0,)
    for step, reach in ((GRID_M, REACH_M), (GRID_M / 2, GRID_M), (GRID_M / 4, GRID_M / 2)):
        upper, fore, reached = two_bone_ik(scene.shoulder, scene.elbow, scene.wrist, centre + _grid(step, reach))
        best, _ = scene.best(upper, fore, closures)
        centre, closures = reached[best], tuple(range(len(CLOSURES)))
    return scene.rotations_of(upper[best], fore[best])


def _lone_proposals(scene: ArmScene) -> list[np.ndarray]:
    """The rotations that put the hand (open, or a fist) where ``hand_onto_lone`` moves it: the
    wrist reached by the IK, then turned so the hand takes the ICP's turn."""
    out = []
    for k in range(len(CLOSURES)):
        move = hand_onto_lone(scene.by_closure[k][scene.is_hand], scene.lone)
        if move is None:
            continue
        r, t = move
        upper, fore, _ = two_bone_ik(scene.shoulder, scene.elbow, scene.wrist, (r @ scene.wrist + t)[None])
        rot = scene.rotations_of(upper[0], fore[0])
        world = scene.pose(rot).world_frames[scene.wb, :3, :3]
        rot[scene.wb] = _local(rot, scene.wb, world, r @ (fore[0] @ upper[0]).T)
        out.append(rot)
    return out


def place_arm(scene: ArmScene) -> tuple[np.ndarray, dict] | None:
    """The rotations that bring the scene's wrist onto the scan's hand (the cheapest of the grid's
    and the ICP's proposals) and {"moved_cm" (the hand's vertices, mean), "gain_mm", "by", "on_scan" (before, after)}, or None where the fitted arm is kept."""
    fitted, share = scene.judge(scene.rotations)
    if fitted < FITTED_OK_M or share >= OFF_SHARE:
        return None
    proposals = [("grid", _grid_proposal(scene))] + [("hand ICP", r) for r in _lone_proposals(scene)]
    judged = [scene.judge(r) for _, r in proposals]
    costs = [c for c, _ in judged]
    pick = int(np.argmin(costs))
    if costs[0] - costs[pick] < MIN_GAIN_M:  # the ICP's only where clearly better than the grid's
        pick = 0
    (by, rotations), (found, on) = proposals[pick], judged[pick]
    moved = float(np.linalg.norm(scene.pose(rotations).vertices[scene.moving[scene.is_hand]]
                                 - scene.by_closure[0][scene.is_hand], axis=1).mean())
    if fitted - found < MIN_GAIN_M or moved < MIN_MOVE_M or on < ON_SHARE:
        return None
    worse = scene.forearm_off(rotations) - scene.forearm_off(scene.rotations)
    if worse > FOREARM_WORSE_M:  # the hand onto a fold at the cost of the forearm's own surface
        return None
    return rotations, {"moved_cm": round(100.0 * moved, 1), "gain_mm": round(1000.0 * (fitted - found), 2), "by": by,
                       "on_scan": [round(share, 2), round(on, 2)]}


def place_hands(body, params: BodyParams, vertices: np.ndarray, faces: np.ndarray, seed: int = 0,
                record: dict | None = None) -> BodyParams:
    """``place_arm`` on each side: params with the arms whose hand was moved onto the scan's
    (vertices (S, 3) metres in the frame of ``params``, faces (T, 3)); ``record`` receives per
    hand placed ``place_arm``'s {"moved_cm", "gain_mm", "by", "on_scan"}. Bodies without anny's
    arm bones come back unchanged."""
    needed = ("upperarm01.L", "lowerarm01.L", "wrist.L", "finger2-1.L")
    if not ENABLED or body.name != "anny" or any(n not in body.bone_names for n in needed):
        return params
    vertices, faces = np.asarray(vertices, dtype=np.float64), np.asarray(faces)
    centroids = vertices[faces].mean(axis=1)
    labels = np.array(body.part_labels)[np.asarray(body.vertex_part)]
    rotations = np.asarray(params.pose.rotations, dtype=np.float64).copy()
    for side in (".L", ".R"):
        if not (labels == f"hand{side}").any():
            continue
        scene = ArmScene(body, params, rotations, side, vertices, faces, centroids, labels, seed)
        found = place_arm(scene) if scene.ok else None
        if found is None:
            continue
        rotations, info = found
        if record is not None:
            record[f"hand{side}"] = info
    return BodyParams(params.body_model, params.shape, Pose(rotations, params.pose.translation))


__all__ = ["ArmScene", "place_arm", "place_hands", "two_bone_ik"]
