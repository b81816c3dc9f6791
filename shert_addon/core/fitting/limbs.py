"""Per-limb check of a fit: each forearm turned about its elbow to the direction the scan
shows best, where the fit left it off the scan.

A forearm crossed over the chest, or bent forward at the end of an outstretched arm, can
end a fit 10-15 cm from its surface: the wrist keypoint of such a pose is often wrong (14-16 cm
on the dressed family's crossed and forward-bent forearms), the landmark term pulls toward it, and the data terms, gated at a few centimetres, no longer see the
forearm's own surface. Here every forearm (forearm and palm vertices, fingers left out) is
turned rigidly about its elbow to each of ``N_DIRECTIONS`` directions, and each candidate is
scored by a local two-way truncated distance: the scan points around the elbow to the
nearest body vertex (the rest of the body fixed, the candidate forearm moved), plus the
candidate forearm's vertices to the scan. A forearm lying on the chest explains no scan
point of its own and is scored as such; one in free space is scored by its own distance.
Only a forearm mostly off the scan (``MIN_OFF``) is searched, and the best direction is taken
when it beats the fitted one by ``MIN_GAIN_CM``; the caller refits with that forearm held
(``arm_bones``: "held") and its wrist keypoint dropped when it disagrees (``KEYPOINT_DISAGREE_M``).
anny and SMPL-X bodies (``arm_bones`` names each one's arm bones).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..body.lbs import matrix_to_rotvec, rotvec_to_matrix
from ..inputs.params import BodyParams, Pose

N_DIRECTIONS = 400  # Fibonacci directions on the sphere (about 10 deg apart)
MAX_TURN_DEG = 150.0  # candidates within this angle of the fitted forearm
CLIP_CM = 5.0  # distances truncated here (the scan's other parts, holes)
MIN_GAIN_CM = 0.4  # the local energy must fall by this much for a forearm to be turned
MIN_EXPLAINED_CM = 0.05  # ... and its scan -> body part by this much (new surface explained)
MIN_TURN_DEG = 15.0  # smaller turns are the grid's own step: the fit's next stage refines those
OWN_CM = 1.5  # a scan point this close to the rest of the body is that part's surface
OFF_CM = 3.0  # a forearm vertex this far from the scan is off it
MIN_OFF = 0.8  # only a forearm with at least this share of its vertices off the scan is searched
KEYPOINT_DISAGREE_M = 0.08  # a wrist keypoint this far from the turned wrist is dropped
FOREARM_BONES = ("lowerarm01", "lowerarm02", "wrist", "metacarpal")
HELD_FOREARM_BONES = ("upperarm01", "upperarm02", "lowerarm01", "lowerarm02", "wrist")  # held by the refit after a turn
#: SMPL-X: the elbow joint turns the forearm, the wrist joint the palm (their vertices' heaviest bones)
SMPLX_FOREARM_BONES = ("elbow", "wrist")
SMPLX_HELD_BONES = ("shoulder", "elbow", "wrist")
MAX_VERTICES = 400


def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def shortest_turns(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(C, 3, 3) the smallest rotations taking unit a (3,) to each unit b (C, 3) (b = -a: about
    an axis perpendicular to a)."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=1)
    c = np.clip(b @ a, -1.0, 1.0)
    perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    axis = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], perp / np.linalg.norm(perp))
    return rotvec_to_matrix(axis * np.arctan2(s, c)[:, None])


def arm_bones(body, side: str) -> dict | None:
    """The bones of the arm on ``side`` (".L" / ".R") by the body model's names: {"elbow": the
    bone that turns the forearm about the elbow, "wrist": the hand's, "forearm": the forearm's
    and palm's bones (fingers left out), "held": the bones a refit holds after a turn}; None
    for a body without such bones. anny ("lowerarm01.L", ...) and SMPL-X ("left_elbow", ...)."""
    if body.name == "smplx":
        prefix = "left_" if side == ".L" else "right_"
        names = dict(elbow=prefix + "elbow", wrist=prefix + "wrist",
                     forearm=tuple(prefix + b for b in SMPLX_FOREARM_BONES),
                     held=tuple(prefix + b for b in SMPLX_HELD_BONES))
    else:  # the prefixes match names stripped of digits: "lowerarm01" never does, so this is the palm
        names = dict(elbow="lowerarm01" + side, wrist="wrist" + side,
                     forearm=tuple(n for n in body.bone_names if n.endswith(side) and n[:-len(side)].rstrip(
                         "0123456789").startswith(FOREARM_BONES)),
                     held=tuple(b + side for b in HELD_FOREARM_BONES))
    bones = set(body.bone_names)
    if names["elbow"] not in bones or names["wrist"] not in bones:
        return None
    names["held"] = tuple(b for b in names["held"] if b in bones)
    return names


def dominant_bones(body) -> np.ndarray:
    """(V,) int each body vertex's heaviest bone."""
    return np.asarray(body.skin_indices)[np.arange(body.n_vertices), np.argmax(np.asarray(body.skin_weights), 1)]


def forearm_vertices(body, side: str) -> np.ndarray:
    """Body vertices whose heaviest bone is the forearm or palm of ``side`` (".L" / ".R")."""
    arm = arm_bones(body, side)
    bones = [body.bone_index(n) for n in (arm["forearm"] if arm else ()) if n in body.bone_names]
    return np.flatnonzero(np.isin(dominant_bones(body), bones))


def local_energies(elbow: np.ndarray, arm: np.ndarray, rest: np.ndarray, turns: np.ndarray,
                   points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(C,) mean truncated scan -> body and (C,) body -> scan distances (cm) near the elbow (3,) with the
    forearm's vertices ``arm`` (F, 3) turned about it by each of ``turns`` (C, 3, 3); ``rest``
    (R, 3): the other body vertices; ``points`` (P, 3) the scan's samples. A forearm vertex whose
    nearest scan point lies within ``OWN_CM`` of the rest of the body (the torso's surface, not
    the forearm's own) counts as unexplained: a forearm laid along the chest scores as off."""
    clip = CLIP_CM / 100.0
    near = points[np.linalg.norm(points - elbow, axis=1) < radius]
    if len(near) == 0:
        return np.zeros(len(turns)), np.full(len(turns), CLIP_CM)
    d_rest = np.minimum(cKDTree(rest).query(near, k=1, distance_upper_bound=clip)[0], clip)
    rel = near - elbow
    # scan points into each candidate's forearm frame (inverse turn), one tree for all candidates
    back = np.einsum("cba,pb->cpa", turns, rel)  # R^T rel
    d_arm = np.minimum(cKDTree(arm - elbow).query(back.reshape(-1, 3), k=1, distance_upper_bound=clip)[0], clip)
    s2b = np.minimum(d_rest[None], d_arm.reshape(len(turns), -1)).mean(axis=1)
    moved = np.einsum("cab,fb->cfa", turns, arm - elbow) + elbow
    d, at = cKDTree(near).query(moved.reshape(-1, 3), k=1, distance_upper_bound=clip)
    own = np.isfinite(d)
    own[own] = d_rest[at[own]] > OWN_CM / 100.0
    b2s = np.where(own, np.minimum(d, clip), clip)
    return 100.0 * s2b, 100.0 * b2s.reshape(len(turns), -1).mean(axis=1)


def check_forearms(body, params: BodyParams, points: np.ndarray) -> tuple[BodyParams, dict]:
    """Turn each forearm of ``params`` (the scan's normalised frame) to the direction its local
    energy (``local_energies``, both terms) is lowest. Only a forearm with ``MIN_OFF`` of its
    vertices more than ``OFF_CM`` from the scan is searched, and a direction is taken when it
    beats the fitted one by ``MIN_GAIN_CM`` (``MIN_EXPLAINED_CM`` of it scan -> body) and turns
    it by at least ``MIN_TURN_DEG``. ``points`` (P, 3): the scan's surface samples (metres).
    Returns the new params and, per side turned, {"turn_deg", "off", "gain_cm", "wrist": (3,)}."""
    if arm_bones(body, ".L") is None or arm_bones(body, ".R") is None:
        return params, {}
    rotations = np.asarray(params.pose.rotations, dtype=np.float64).copy()
    out = {}
    for side in (".L", ".R"):
        posed = body.pose(params.shape, Pose(rotations, params.pose.translation))
        arm_names = arm_bones(body, side)
        j, w = body.bone_index(arm_names["elbow"]), body.bone_index(arm_names["wrist"])
        elbow, wrist = posed.joints[j], posed.joints[w]
        idx = forearm_vertices(body, side)
        keep = np.ones(body.n_vertices, bool)
        keep[idx] = False
        arm = posed.vertices[idx[np.linspace(0, len(idx) - 1, min(MAX_VERTICES, len(idx))).astype(int)]]
        off = float((cKDTree(points).query(arm, k=1)[0] > OFF_CM / 100.0).mean())
        if off < MIN_OFF:  # on the scan: a blob of a jacket and the arms in it must not lure it away
            continue
        d0 = (wrist - elbow) / np.linalg.norm(wrist - elbow)
        dirs = fibonacci_directions(N_DIRECTIONS)
        dirs = np.vstack([d0, dirs[dirs @ d0 > np.cos(np.radians(MAX_TURN_DEG))]])
        turns = shortest_turns(d0, dirs)
        reach = float(np.linalg.norm(arm - elbow, axis=1).max()) + 0.05
        s2b, b2s = local_energies(elbow, arm, posed.vertices[keep], turns, points, reach)
        e = s2b + b2s
        best = int(np.argmin(e))
        turn = float(np.degrees(np.arccos(np.clip(dirs[best] @ d0, -1.0, 1.0))))
        # the turned forearm must explain scan surface the fitted body leaves unexplained: a forearm
        # pressed to the chest in a tight suit (dressed 100007) has none, and is left to the fit
        if e[0] - e[best] < MIN_GAIN_CM or turn < MIN_TURN_DEG or s2b[0] - s2b[best] < MIN_EXPLAINED_CM:
            continue
        world = posed.world_frames[j, :3, :3]
        local = rotvec_to_matrix(rotations[j]) @ world.T @ turns[best] @ world
        rotations[j] = matrix_to_rotvec(local)
        out[side] = {"turn_deg": round(turn, 1), "off": round(off, 3),
                     "gain_cm": round(float(e[0] - e[best]), 3),
                     "wrist": elbow + turns[best] @ (wrist - elbow)}
    return BodyParams(params.body_model, params.shape, Pose(rotations, params.pose.translation)), out


__all__ = ["HELD_FOREARM_BONES", "arm_bones", "check_forearms", "dominant_bones", "fibonacci_directions", "forearm_vertices", "local_energies", "shortest_turns"]
