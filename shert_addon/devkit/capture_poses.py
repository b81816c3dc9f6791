"""Poses of performance captures for the anny rig, drawn by seed: arms out at shoulder
height, crouch, jump (tucked or star), walking, hands on hips, arms crossed (``POSES``).

A pose is written in world terms (the body's frame: facing -Y, its left at +X, Z up):
a bone *aim* turns the segment from the bone's head to a named child's head toward a world
direction (the shortest turn from where its parent left it), a bone *turn* sets its world
rotation relative to rest (feet kept flat, head kept level); every other bone follows its
parent rigidly. Hands are placed by two-bone inverse kinematics (shoulder, elbow, wrist).
``posed_rotations`` turns that into the rig's local rotations (``Pose.rotations``).
"""
from __future__ import annotations

import numpy as np

from ..core.body import lbs
from ..core.body.base import BodyModel

POSES = ("arms_out", "crouch", "jump", "walk", "hands_on_hips", "arms_crossed")
SEGMENT_END = {"upperarm01": "lowerarm01", "lowerarm01": "wrist", "wrist": "finger3-1",
               "upperleg01": "lowerleg01", "lowerleg01": "foot", "foot": "toe3-1", "spine05": "spine01",
               "neck01": "head"}
SPINE = ("spine05", "spine04", "spine03", "spine02", "spine01")


def unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def shortest_turn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking direction a (3,) to direction b (3,)."""
    a, b = unit(a), unit(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return lbs.rotvec_to_matrix(unit(perp) * np.pi)
    return lbs.rotvec_to_matrix(axis / s * np.arctan2(s, c))


def axis_turn(axis, angle: float) -> np.ndarray:
    return lbs.rotvec_to_matrix(unit(axis) * angle)


def posed_rotations(body: BodyModel, shape: np.ndarray, aims: dict, turns: dict | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (J, 3) (axis-angle, ``Pose.rotations``) and posed bone heads (J, 3)
    (root at rest) from world ``aims`` {bone: direction (3,)} and ``turns`` {bone: (3, 3)}."""
    frames = body.rest_frames(shape)
    heads = frames[:, :3, 3]
    turns = turns or {}
    q = np.tile(np.eye(3), (body.n_bones, 1, 1))
    pos = heads.copy()
    rot = np.zeros((body.n_bones, 3))
    for j, name in enumerate(body.bone_names):  # J ~ 100 bones, parents first
        p = body.parents[j]
        qp = q[p] if p >= 0 else np.eye(3)
        if p >= 0:
            pos[j] = pos[p] + qp @ (heads[j] - heads[p])
        q[j] = turns.get(name, qp)
        if name in aims:
            end = body.bone_index(SEGMENT_END[name.split(".")[0]] + name[len(name.split(".")[0]):])
            q[j] = shortest_turn(q[j] @ (heads[end] - heads[j]), aims[name]) @ q[j]
        f = frames[j, :3, :3]
        rot[j] = lbs.matrix_to_rotvec(f.T @ qp.T @ q[j] @ f)
    return rot, pos


def two_bone_aims(shoulder, target, upper: float, lower: float, pole) -> tuple[np.ndarray, np.ndarray]:
    """Directions (3,) of the upper and lower segment (lengths in metres) that put the chain's
    end at ``target`` (or as near as the lengths allow), bending toward ``pole`` (3,)."""
    to = np.asarray(target, np.float64) - shoulder
    d = float(np.clip(np.linalg.norm(to), abs(upper - lower) + 1e-3, upper + lower - 1e-3))
    u = unit(to)
    side = np.asarray(pole, np.float64) - (np.asarray(pole) @ u) * u
    side = unit(side) if np.linalg.norm(side) > 1e-9 else unit(np.cross(u, [0.0, 0.0, 1.0]))
    x = (upper ** 2 - lower ** 2 + d ** 2) / (2 * d)
    elbow = shoulder + x * u + np.sqrt(max(upper ** 2 - x ** 2, 0.0)) * side
    return unit(elbow - shoulder), unit(shoulder + d * u - elbow)


def _jitter(rng, v, degrees: float) -> np.ndarray:
    """``v`` turned by a random angle up to ``degrees`` about a random axis."""
    return axis_turn(rng.normal(size=3), np.radians(rng.uniform(0, degrees))) @ unit(v)


def _mirror(v, side: float) -> np.ndarray:
    return np.array([side * v[0], v[1], v[2]], np.float64)


def _legs_standing(rng, aims: dict) -> None:
    for side, s in ((".L", 1.0), (".R", -1.0)):
        aims["upperleg01" + side] = _jitter(rng, _mirror((0.09, -0.02, -1.0), s), 4)
        aims["lowerleg01" + side] = _jitter(rng, _mirror((0.03, 0.04, -1.0), s), 3)


def _flat_feet(turns: dict) -> None:
    turns["foot.L"] = turns["foot.R"] = np.eye(3)


def _spine_lean(turns: dict, forward: float, twist: float = 0.0) -> None:
    """Spread a forward lean and a twist about up (radians) over the spine bones."""
    for k, name in enumerate(SPINE, 1):
        f = k / len(SPINE)
        turns[name] = axis_turn([0.0, 0.0, 1.0], twist * f) @ axis_turn([1.0, 0.0, 0.0], forward * f)


def _torso_points(body: BodyModel, shape: np.ndarray) -> dict:
    """Landmarks of the rest body for hand targets: waist sides and the chest front (metres)."""
    v = body.rest_vertices(shape)
    frames = body.rest_frames(shape)
    hip_z = frames[body.bone_index("upperleg01.L"), 2, 3]
    chest_z = frames[body.bone_index("spine01"), 2, 3]
    torso = np.abs(v[:, 0]) < 0.25 * np.ptp(v[:, 0]) + 0.05
    waist = torso & (np.abs(v[:, 2] - (hip_z + 0.1)) < 0.02)
    chest = torso & (np.abs(v[:, 2] - chest_z) < 0.03) & (np.abs(v[:, 0]) < 0.08)
    side = np.percentile(np.abs(v[waist, 0]), 98)
    return {"waist_side": float(side), "waist_z": float(hip_z + 0.1), "waist_y": float(np.median(v[waist, 1])),
            "chest_front": float(v[chest, 1].min()), "chest_z": float(chest_z)}


def capture_pose(body: BodyModel, shape: np.ndarray, name: str, rng) -> np.ndarray:
    """Local rotations (J, 3) of pose ``name`` (``POSES``) with random variation, for the
    anny rig. The root stays at rest; the caller puts the feet on the floor."""
    aims, turns = {}, {}
    frames = body.rest_frames(shape)
    head = {n: frames[body.bone_index(n), :3, 3] for n in body.bone_names}
    arm = np.linalg.norm(head["lowerarm01.L"] - head["upperarm01.L"])
    fore = np.linalg.norm(head["wrist.L"] - head["lowerarm01.L"])
    if name == "arms_out":
        _legs_standing(rng, aims)
        for side, s in ((".L", 1.0), (".R", -1.0)):
            aims["upperarm01" + side] = _jitter(rng, _mirror((1.0, -0.1, 0.05), s), 10)
            aims["lowerarm01" + side] = _jitter(rng, _mirror((1.0, -0.15, 0.1), s), 12)
    elif name == "crouch":
        depth = rng.uniform(0.5, 1.0)  # 1: deep
        _flat_feet(turns)
        _spine_lean(turns, rng.uniform(0.25, 0.5) * (0.6 + 0.4 * depth), rng.uniform(-0.2, 0.2))
        turns["head"] = np.eye(3)
        for side, s in ((".L", 1.0), (".R", -1.0)):
            aims["upperleg01" + side] = _jitter(rng, _mirror((0.3, -0.45 - 0.45 * depth, -0.85 + 0.45 * depth), s), 5)
            aims["lowerleg01" + side] = _jitter(rng, _mirror((0.08, 0.25 + 0.35 * depth, -0.95), s), 5)
            aims["upperarm01" + side] = _jitter(rng, _mirror((0.25, -0.9, -0.35), s), 15)
            aims["lowerarm01" + side] = _jitter(rng, _mirror((0.1, -0.95, 0.0), s), 15)
    elif name == "jump":
        if rng.random() < 0.5:  # tucked, arms up
            for side, s in ((".L", 1.0), (".R", -1.0)):
                aims["upperleg01" + side] = _jitter(rng, _mirror((0.12, -0.6, -0.8), s), 6)
                aims["lowerleg01" + side] = _jitter(rng, _mirror((0.05, 0.55, -0.84), s), 6)
                aims["upperarm01" + side] = _jitter(rng, _mirror((0.4, -0.15, 0.9), s), 10)
                aims["lowerarm01" + side] = _jitter(rng, _mirror((0.3, -0.1, 0.95), s), 10)
        else:  # star jump
            for side, s in ((".L", 1.0), (".R", -1.0)):
                aims["upperleg01" + side] = _jitter(rng, _mirror((0.35, 0.0, -0.94), s), 5)
                aims["lowerleg01" + side] = _jitter(rng, _mirror((0.35, 0.05, -0.94), s), 5)
                aims["upperarm01" + side] = _jitter(rng, _mirror((0.75, -0.05, 0.65), s), 10)
                aims["lowerarm01" + side] = _jitter(rng, _mirror((0.6, -0.05, 0.8), s), 10)
        for side in (".L", ".R"):
            turns["foot" + side] = axis_turn([1.0, 0.0, 0.0], rng.uniform(0.3, 0.7))  # toes down
    elif name == "walk":
        stride = rng.uniform(0.8, 1.3)
        lead = 1.0 if rng.random() < 0.5 else -1.0  # +1: the left leg forward
        for side, s in ((".L", 1.0), (".R", -1.0)):
            fwd = lead * s > 0
            aims["upperleg01" + side] = _mirror((0.05, -0.45 * stride if fwd else 0.35 * stride, -0.9), s)
            aims["lowerleg01" + side] = _mirror((0.03, -0.1 * stride if fwd else 0.6 * stride, -0.9), s)
            turns["foot" + side] = axis_turn([1.0, 0.0, 0.0], (-0.15 if fwd else 0.35) * stride)  # + toes down
            aims["upperarm01" + side] = _jitter(rng, _mirror((0.25, 0.35 * stride if fwd else -0.4 * stride, -0.9), s), 6)
            aims["lowerarm01" + side] = _jitter(rng, _mirror((0.15, 0.1 if fwd else -0.65 * stride, -0.85), s), 6)
        _spine_lean(turns, rng.uniform(0.0, 0.1), -lead * rng.uniform(0.05, 0.15))
    elif name in ("hands_on_hips", "arms_crossed"):
        _legs_standing(rng, aims)
        _, pos = posed_rotations(body, shape, aims, turns)
        t = _torso_points(body, shape)
        for side, s in ((".L", 1.0), (".R", -1.0)):
            shoulder = pos[body.bone_index("upperarm01" + side)]
            if name == "hands_on_hips":
                target = np.array([s * (t["waist_side"] + 0.03), t["waist_y"] - 0.01, t["waist_z"] + 0.02])
                pole, hand = _mirror((1.0, 0.5, 0.0), s), _mirror((0.15, -0.6, -0.8), s)
            else:  # the left forearm over the right one, in front of the chest
                over = s > 0
                target = np.array([-s * 0.13, t["chest_front"] - (0.07 if over else 0.14),
                                   t["chest_z"] - (0.1 if over else 0.16)])
                pole, hand = _mirror((0.6, 0.2, -1.0), s), _mirror((-1.0, -0.1, 0.15), s)
            target = target + rng.uniform(-0.015, 0.015, 3)
            upper, lower = two_bone_aims(shoulder, target, arm, fore, pole)
            aims["upperarm01" + side], aims["lowerarm01" + side] = upper, lower
            aims["wrist" + side] = _jitter(rng, hand, 8)
    else:
        raise ValueError(f"unknown capture pose {name!r}: one of {', '.join(POSES)}")
    turns.setdefault("neck01", axis_turn(rng.normal(size=3), rng.uniform(0.0, 0.15)))
    return posed_rotations(body, shape, aims, turns)[0]
