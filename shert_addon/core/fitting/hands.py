"""Hand pose from the scan around each hand: closure (open hands or fists), the wrist's turn
and a small turn of the forearm that carries the hand, chosen by a two-way distance.

The fit keeps the fingers at rest (open hands) and rarely turns the wrist: no data term
sees a hand well enough. A capture with fists, a turned hand or a hand a few cm off its
fitted place then gets an open template hand beside the scan's, which the registration
replaces (template hands: the far points of dressed 100001, 100002 and 100008, a fitted
wrist 3-9 cm off and never turned; docs/benchmarks.md issue 23 third pass). Here each
hand's pose is searched in three steps, each scored by ``hand_cost``: (1) the forearm turned
about the elbow within ``FOREARM_TURN_DEG``, open or closed; (2) the wrist turned by a grid of
``WRIST_STEP_RAD`` about its three axes with every closure (0 open .. 1 fist: the four fingers
curled at every joint, the thumb folded less); (3) the same grid at half the step around
the best. The candidates of a step are scored together (``_HandScene.best``: the same costs
and choice as one at a time). The best is taken only when it beats the fitted hand by
``MIN_GAIN_M``. anny rig only (its finger bones curl about their local X axis); other bodies
keep their hands.
"""
from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

from ..body.lbs import matrix_to_rotvec, rotvec_to_matrix
from ..metrics.measures import sample_surface
from ..inputs.params import BodyParams, Pose
from .limbs import fibonacci_directions, forearm_vertices, shortest_turns

CURL_RAD = {"1": 1.1, "2": 1.4, "3": 0.9}  # per finger segment at closure 1 (knuckle, middle, tip)
THUMB_RAD = 0.5
CLOSURES = (0.0, 0.25, 0.5, 0.75, 1.0)
CLIP_M = 0.03  # distances are clipped here (the scan may have a hole at the hand)
EXPLAINED_M = 0.004  # a fitted hand this close (two-way) is not searched
MIN_GAIN_M = 0.002  # a new hand pose must beat the fitted one by this (summed mean distances) to be taken
MAX_COST_M = 0.025  # above: the scan does not show this hand clearly (under a skirt, in a hole): keep it
HAND_SAMPLES = 4000  # scan points sampled on the faces around each hand
OWN_M = 0.015  # a scan point this close to the rest of the body (not hand nor forearm) is that part's surface
FOREARM_TURN_DEG = 30.0  # forearm directions searched within this angle of the fitted one (the wrist moves ~8 cm)
FOREARM_DIRECTIONS = 1000  # of a Fibonacci sphere: ~30 fall within FOREARM_TURN_DEG
WRIST_STEP_RAD = 0.4  # wrist turns: {-1, 0, 1} x this about each local axis, then half of it around the best
MAX_MOVING = 600  # hand and forearm vertices scored (evenly subsampled)
MAX_NEAR = 1500  # scan samples around the hand scored (evenly subsampled)
SEARCH_M = 0.06  # scan points this far beyond the hand's reach (from its fitted centre) are scored


def curled(body, rotations: np.ndarray, side: str, closure: float) -> np.ndarray:
    """(J, 3) ``rotations`` with the fingers of hand ``side`` (".L" / ".R") curled by
    ``closure`` (0 open .. 1 fist); the other bones untouched."""
    rot = rotations.copy()
    for finger in range(2, 6):
        for seg, angle in CURL_RAD.items():
            name = f"finger{finger}-{seg}{side}"
            if name in body.bone_names:
                rot[body.bone_index(name)] = [closure * angle, 0.0, 0.0]
    for seg in ("2", "3"):
        name = f"finger1-{seg}{side}"
        if name in body.bone_names:
            rot[body.bone_index(name)] = [closure * THUMB_RAD, 0.0, 0.0]
    return rot


def hand_cost(moved: np.ndarray, tree: cKDTree, scan_owned: np.ndarray, near: np.ndarray,
              near_rest: np.ndarray) -> float:
    """Two-way clipped distance (metres) of a candidate hand: the moving vertices ``moved``
    (M, 3) to the scan samples (``tree``; a sample with ``scan_owned`` (P,) True belongs to the
    rest of the body and counts as ``CLIP_M``), plus the scan samples ``near`` (Q, 3) around
    the hand to the nearer of the candidate and the rest of the body (``near_rest`` (Q,))."""
    return _with_near(_to_scan(moved, tree, scan_owned).mean(), moved, near, near_rest)


def owned_samples(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int, rest: np.ndarray):
    """``count`` points sampled on the scan's ``faces`` (F, 3) of ``vertices`` (V, 3), their
    k-d tree, each point's distance (m) to the ``rest`` (R, 3) of the body (its vertices not
    moved), and whether that rest explains it (closer than ``OWN_M``)."""
    points, _ = sample_surface(vertices, faces, count, seed)
    d_rest = cKDTree(rest).query(points, k=1)[0]
    return points, cKDTree(points), d_rest, d_rest < OWN_M


def _to_scan(moved: np.ndarray, tree: cKDTree, scan_owned: np.ndarray) -> np.ndarray:
    """(M,) clipped distances (m) of points ``moved`` (M, 3) to the scan samples not ``scan_owned``."""
    d, at = tree.query(moved, k=1, distance_upper_bound=CLIP_M)
    hit = np.isfinite(d)
    hit[hit] = ~scan_owned[at[hit]]
    return np.where(hit, np.minimum(d, CLIP_M), CLIP_M)


def _with_near(b2s: float, moved: np.ndarray, near: np.ndarray, near_rest: np.ndarray) -> float:
    """``hand_cost`` from its scan term ``b2s`` (the mean of ``_to_scan``): plus the near samples' term."""
    if not len(near):
        return float(b2s)
    d_hand = cKDTree(moved).query(near, k=1, distance_upper_bound=CLIP_M)[0]
    return float(b2s + np.minimum(np.minimum(d_hand, near_rest), CLIP_M).mean())


def _wrist_grid(step: float) -> np.ndarray:
    """(27, 3, 3) turns: {-step, 0, step} about each axis, composed X then Y then Z."""
    out = []
    for a, b, c in itertools.product((-step, 0.0, step), repeat=3):
        out.append(rotvec_to_matrix(np.array([0.0, 0.0, c])) @ rotvec_to_matrix(np.array([0.0, b, 0.0]))
                   @ rotvec_to_matrix(np.array([a, 0.0, 0.0])))
    return np.asarray(out)


def _local(rotations: np.ndarray, bone: int, world: np.ndarray, turn: np.ndarray) -> np.ndarray:
    """Bone ``bone``'s local rotation vector (3,) composed with the world turn (3, 3) (``world``:
    the bone's posed world rotation)."""
    return matrix_to_rotvec(rotvec_to_matrix(rotations[bone]) @ world.T @ turn @ world)


class _HandScene:
    """One hand's search: the scan around it and its vertices posed at every closure; a
    candidate (forearm turn about the elbow, then wrist turn about the moved wrist, both world
    (3, 3), and a closure index) is scored rigidly (``hand_cost``) without posing the body."""

    def __init__(self, body, params: BodyParams, rotations: np.ndarray, side: str, vertices, faces, centroids,
                 labels, seed: int):
        self.body, self.side, self.rotations = body, side, rotations
        self.pose = lambda r: body.pose(params.shape, Pose(r, params.pose.translation))  # noqa: E731
        posed = self.pose(rotations)
        hand = np.flatnonzero(labels == f"hand{side}")
        moving = np.union1d(hand, forearm_vertices(body, side))
        moving = moving[np.linspace(0, len(moving) - 1, min(MAX_MOVING, len(moving))).astype(int)]
        self.moving, self.is_hand = moving, np.isin(moving, hand)
        rest = np.setdiff1d(np.arange(body.n_vertices), np.union1d(hand, forearm_vertices(body, side)))
        centre = posed.vertices[hand].mean(axis=0)
        reach = float(np.linalg.norm(posed.vertices[hand] - centre, axis=1).max())
        local = np.flatnonzero(np.linalg.norm(centroids - centre, axis=1) < reach + SEARCH_M + CLIP_M)
        self.ok = len(local) >= 20
        if not self.ok:
            return
        points, self.tree, d_rest, self.owned = owned_samples(vertices, faces[local], HAND_SAMPLES, seed,
                                                              posed.vertices[rest])
        in_reach = (np.linalg.norm(points - centre, axis=1) < reach + SEARCH_M) & ~self.owned
        near = np.flatnonzero(in_reach)
        near = near[np.linspace(0, len(near) - 1, min(MAX_NEAR, len(near))).astype(int)] if len(near) else near
        self.near, self.near_rest = points[near], d_rest[near]
        self.elbow_bone, self.wrist_bone = body.bone_index("lowerarm01" + side), body.bone_index("wrist" + side)
        self.elbow, self.wrist = posed.joints[self.elbow_bone], posed.joints[self.wrist_bone]
        self.elbow_world = posed.world_frames[self.elbow_bone, :3, :3]
        self.wrist_world = posed.world_frames[self.wrist_bone, :3, :3]
        self.by_closure = [self.pose(curled(body, rotations, side, c)).vertices[moving] for c in CLOSURES]

    def moved(self, arm_turn: np.ndarray, wrist_turn: np.ndarray, k: int) -> np.ndarray:
        """(M, 3) the moving vertices of a candidate, moved rigidly (the forearm about the elbow,
        the hand about the moved wrist)."""
        v = self.by_closure[k]
        e, w = self.elbow, self.wrist
        moved = e + (v - e) @ arm_turn.T
        w2 = e + arm_turn @ (w - e)
        moved[self.is_hand] = w2 + (v[self.is_hand] - w) @ (wrist_turn @ arm_turn).T
        return moved

    def cost(self, arm_turn: np.ndarray, wrist_turn: np.ndarray, k: int) -> float:
        return hand_cost(self.moved(arm_turn, wrist_turn, k), self.tree, self.owned, self.near, self.near_rest)

    def best(self, candidates: list[tuple[np.ndarray, np.ndarray, int]]) -> tuple[float, int]:
        """(cost, index) of the cheapest of ``candidates`` ((arm turn, wrist turn, closure index)
        each), as ``min((cost(*c), i) ...)`` finds it (the first of equal costs), with the same
        costs: every candidate's scan term (``hand_cost``'s first half) in one query, then the
        whole cost in the order of that term, stopping where the term alone exceeds the best
        whole cost (the other half is >= 0)."""
        moved = np.stack([self.moved(*c) for c in candidates])
        first = _to_scan(moved.reshape(-1, 3), self.tree, self.owned).reshape(len(candidates), -1).mean(axis=1)
        found = (np.inf, -1)
        for i in np.argsort(first, kind="stable"):
            if first[i] > found[0]:
                break
            found = min(found, (_with_near(first[i], moved[i], self.near, self.near_rest), int(i)))
        return found

    def rotations_of(self, arm_turn: np.ndarray, wrist_turn: np.ndarray, k: int) -> np.ndarray:
        """The bone rotations of a candidate (the forearm's and the wrist's local rotations, the fingers)."""
        rot = self.rotations.copy()
        rot[self.elbow_bone] = _local(rot, self.elbow_bone, self.elbow_world, arm_turn)
        wrist_world = self.pose(rot).world_frames[self.wrist_bone, :3, :3]
        rot[self.wrist_bone] = _local(rot, self.wrist_bone, wrist_world, wrist_turn)
        return curled(self.body, rot, self.side, CLOSURES[k])

    def true_cost(self, rotations: np.ndarray) -> float:
        """``hand_cost`` of the body posed by ``rotations`` (not the rigid approximation)."""
        return hand_cost(self.pose(rotations).vertices[self.moving], self.tree, self.owned, self.near, self.near_rest)


def _search_side(scene: _HandScene) -> tuple[np.ndarray, dict] | None:
    """The best rotations for the scene's hand and {"closure", "forearm_deg", "wrist_deg",
    "gain_mm"}, or None where no candidate beats the fitted hand by ``MIN_GAIN_M``."""
    eye = np.eye(3)
    fitted = scene.true_cost(scene.rotations)
    if fitted < EXPLAINED_M:  # the fitted hand lies on the scan already
        return None
    d0 = (scene.wrist - scene.elbow) / np.linalg.norm(scene.wrist - scene.elbow)
    dirs = fibonacci_directions(FOREARM_DIRECTIONS)
    dirs = np.vstack([d0, dirs[dirs @ d0 > np.cos(np.radians(FOREARM_TURN_DEG))]])
    arm_turns = shortest_turns(d0, dirs)
    # 1. the forearm about its elbow, the hand open or closed
    # (candidates in the order (turn, closure): the first of equal costs wins, as min over (cost, i, k) tuples)
    candidates = [(t, eye, k) for t in arm_turns for k in (0, len(CLOSURES) - 1)]
    arm, wrist, k = candidates[scene.best(candidates)[1]]
    # 2, 3. the wrist's turn with every closure, then a finer grid around the best
    closures = range(len(CLOSURES))
    for step in (WRIST_STEP_RAD, WRIST_STEP_RAD / 2.0):
        candidates = [(arm, t, kk) for t in _wrist_grid(step) @ wrist for kk in closures]
        _, wrist, k = candidates[scene.best(candidates)[1]]
        closures = range(max(k - 1, 0), min(k + 2, len(CLOSURES)))
    rotations = scene.rotations_of(arm, wrist, k)
    found = scene.true_cost(rotations)
    if fitted - found < MIN_GAIN_M or found > MAX_COST_M:
        return None
    deg = lambda m: round(float(np.degrees(np.linalg.norm(matrix_to_rotvec(m)))), 1)  # noqa: E731
    return rotations, {"closure": CLOSURES[k], "forearm_deg": deg(arm), "wrist_deg": deg(wrist),
                       "gain_mm": round(1000.0 * (fitted - found), 2)}


def fit_hand_closure(body, params: BodyParams, vertices: np.ndarray, faces: np.ndarray, seed: int = 0,
                     record: dict | None = None) -> tuple[BodyParams, dict[str, float]]:
    """Choose each hand's pose (``_search_side``: forearm turn, wrist turn, closure among
    ``CLOSURES``) against the scan (vertices (S, 3) metres in the frame of ``params``, faces
    (T, 3)), sampled densely on its faces around the hand. Returns (params with the chosen
    poses, {"hand.L": closure, ...}); ``record`` (a dict) receives per hand the turns
    {"closure", "forearm_deg", "wrist_deg", "gain_mm"} where the pose changed. Bodies without
    anny's finger bones come back unchanged, {}."""
    if body.name != "anny" or "finger2-1.L" not in body.bone_names:
        return params, {}
    vertices, faces = np.asarray(vertices, dtype=np.float64), np.asarray(faces)
    centroids = vertices[faces].mean(axis=1)
    labels = np.array(body.part_labels)[np.asarray(body.vertex_part)]
    rotations = np.asarray(params.pose.rotations, dtype=np.float64).copy()
    chosen = {}
    for side in (".L", ".R"):
        if not (labels == f"hand{side}").any():
            continue
        scene = _HandScene(body, params, rotations, side, vertices, faces, centroids, labels, seed)
        found = _search_side(scene) if scene.ok else None
        if found is None:  # the hand as fitted
            chosen[f"hand{side}"] = round(float(rotations[body.bone_index("finger3-2" + side), 0]) / CURL_RAD["2"], 2)
            continue
        rotations, info = found
        chosen[f"hand{side}"] = float(info["closure"])
        if record is not None:
            record[f"hand{side}"] = info
    return BodyParams(params.body_model, params.shape, Pose(rotations, params.pose.translation)), chosen


__all__ = ["curled", "fit_hand_closure", "hand_cost"]
