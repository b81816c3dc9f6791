"""Which bones the fit may move, how far, and the body joints it is judged on.

Per body model (anny / SMPL-X bone names): ``STAGES`` lists the bones freed at each
coarse-to-fine stage; ``LIMITS`` gives each free bone's maximum rotation angle
(radians, total axis-angle in its rest frame) and a prior weight; every other bone
(fingers, toes, face, eyes) stays frozen at its rest rotation. ``JOINTS`` maps
semantic joint names to bone heads (the benchmark's "body joints").
"""
from __future__ import annotations

import numpy as np

SIDES = (".L", ".R")

_ANNY_LIMITS = {  # bone: (max angle rad, prior weight)
    "spine05": (0.35, 1.0), "spine04": (0.35, 1.0), "spine03": (0.35, 1.0), "spine02": (0.35, 1.0),
    "spine01": (0.35, 1.0), "neck01": (0.5, 1.0), "neck02": (0.4, 2.0), "neck03": (0.4, 2.0), "head": (0.6, 1.0),
    "pelvis": (0.15, 5.0), "clavicle": (0.35, 3.0), "shoulder01": (0.35, 3.0),
    "upperarm01": (2.0, 0.05), "upperarm02": (0.6, 3.0), "lowerarm01": (2.4, 0.05), "lowerarm02": (0.8, 3.0),
    "wrist": (0.9, 1.0), "upperleg01": (1.6, 0.05), "upperleg02": (0.4, 3.0), "lowerleg01": (2.4, 0.05),
    "lowerleg02": (0.4, 3.0), "foot": (0.8, 1.0),
}
_SMPLX_LIMITS = {
    "spine1": (0.5, 1.0), "spine2": (0.5, 1.0), "spine3": (0.5, 1.0), "neck": (0.6, 1.0), "head": (0.6, 1.0),
    "collar": (0.4, 3.0), "shoulder": (2.0, 0.05), "elbow": (2.4, 0.05), "wrist": (0.9, 1.0),
    "hip": (1.6, 0.05), "knee": (2.4, 0.05), "ankle": (0.8, 1.0), "foot": (0.4, 3.0),
}
_ANNY_STAGES = [
    ["spine03", "spine01", "neck01", "upperarm01", "upperleg01", "lowerarm01", "lowerleg01"],
    list(_ANNY_LIMITS),
]
_SMPLX_STAGES = [
    ["spine1", "spine3", "neck", "shoulder", "hip", "elbow", "knee"],
    list(_SMPLX_LIMITS),
]
_ANNY_JOINTS = {
    "pelvis": "spine05", "spine": "spine03", "chest": "spine01", "neck": "neck01", "head": "head",
    "hip.L": "upperleg01.L", "hip.R": "upperleg01.R", "knee.L": "lowerleg01.L", "knee.R": "lowerleg01.R",
    "ankle.L": "foot.L", "ankle.R": "foot.R", "shoulder.L": "upperarm01.L", "shoulder.R": "upperarm01.R",
    "elbow.L": "lowerarm01.L", "elbow.R": "lowerarm01.R", "wrist.L": "wrist.L", "wrist.R": "wrist.R",
}
_SMPLX_JOINTS = {
    "pelvis": "pelvis", "spine": "spine1", "chest": "spine3", "neck": "neck", "head": "head",
    **{f"{j}{s}": f"{side}_{b}" for s, side in zip(SIDES, ("left", "right"))
       for j, b in (("hip", "hip"), ("knee", "knee"), ("ankle", "ankle"), ("shoulder", "shoulder"),
                    ("elbow", "elbow"), ("wrist", "wrist"))},
}
# the upper-arm bone (rotated by the arm hypotheses) and the bone at its far end
_ARM = {"anny": {".L": ("upperarm01.L", "lowerarm01.L"), ".R": ("upperarm01.R", "lowerarm01.R")},
        "smplx": {".L": ("left_shoulder", "left_elbow"), ".R": ("right_shoulder", "right_elbow")}}


def _expand(body, key: str) -> list[str]:
    """Bone names for a table key: sided keys become both sides ('.L'/'.R' or 'left_'/'right_')."""
    names = body.bone_names
    if key in names:
        return [key]
    if body.name == "anny":
        return [key + s for s in SIDES if key + s in names]
    return [f"{side}_{key}" for side in ("left", "right") if f"{side}_{key}" in names]


class PosePrior:
    """Per-bone angle limits and L2 weights; ``stage_mask(k)`` the free bones."""

    def __init__(self, body):
        limits = _ANNY_LIMITS if body.name == "anny" else _SMPLX_LIMITS
        stages = _ANNY_STAGES if body.name == "anny" else _SMPLX_STAGES
        j = body.n_bones
        self.limit = np.full(j, 0.0)
        self.weight = np.full(j, 0.0)
        for key, (lim, w) in limits.items():
            for n in _expand(body, key):
                self.limit[body.bone_index(n)], self.weight[body.bone_index(n)] = lim, w
        self.masks = []
        for keys in stages:
            m = np.zeros(j, bool)
            for key in keys:
                m[[body.bone_index(n) for n in _expand(body, key)]] = True
            self.masks.append(m)

    def stage_mask(self, k: int) -> np.ndarray:
        """(J,) bool: bones free at stage k (0: torso + limb roots, 1: all body bones)."""
        return self.masks[min(k, len(self.masks) - 1)]

    def energy(self, rotations: np.ndarray) -> tuple[float, np.ndarray]:
        """sum_b w_b |r_b|^2 + 100 * relu(|r_b| - limit_b)^2 over free bones (rad^2), and its
        gradient (J, 3) with respect to the rotvecs (J, 3)."""
        angle = np.sqrt((rotations * rotations).sum(1) + 1e-12)
        free = self.limit > 0
        over = np.maximum(angle - self.limit, 0.0) * free
        e = float((self.weight[free] * angle[free] ** 2).sum() + 100.0 * (over ** 2).sum())
        d_angle = np.where(free, 2.0 * self.weight * angle + 200.0 * over, 0.0)
        return e, (d_angle / angle)[:, None] * rotations


def joint_bones(body) -> dict[str, str]:
    """Semantic body joint -> bone name (its head is the joint)."""
    return dict(_ANNY_JOINTS if body.name == "anny" else _SMPLX_JOINTS)


def joint_indices(body) -> np.ndarray:
    """(K,) bone indices of the body joints the benchmark scores."""
    return np.array([body.bone_index(b) for b in joint_bones(body).values()])


def face_vertices(body) -> dict[str, int]:
    """Body vertices under the detector's face landmarks ("nose": the nose tip, "ear.L" /
    "ear.R": the outermost point of each ear), found on the rest mesh from the eye bones
    (the body faces -Y, its left at +X); {} for a body without eye bones."""
    names = {"anny": ("eye.L", "eye.R"), "smplx": ("left_eye_smplhf", "right_eye_smplhf")}.get(body.name)
    if names is None or any(n not in body.bone_names for n in names):
        return {}
    shape = body.default_shape()
    v = body.rest_vertices(shape)
    frames = body.rest_frames(shape)
    left, right = (frames[body.bone_index(n), :3, 3] for n in names)
    io = float(np.linalg.norm(left - right))  # interocular distance, the face's scale
    mid = 0.5 * (left + right)
    labels = np.array([body.part_labels[k] for k in body.vertex_part])
    head = np.isin(labels, ("head", "face"))
    front = np.flatnonzero(head & (np.abs(v[:, 0] - mid[0]) < 0.1 * io) & (np.abs(v[:, 2] - mid[2]) < 1.5 * io))
    out = {}
    if len(front):
        out["nose"] = int(front[np.argmin(v[front, 1])])
    side = np.flatnonzero(head & (np.abs(v[:, 2] - (mid[2] - 0.2 * io)) < 0.35 * io) & (v[:, 1] > mid[1] + 0.5 * io))
    if len(side):
        out["ear.L"], out["ear.R"] = int(side[np.argmax(v[side, 0])]), int(side[np.argmin(v[side, 0])])
    return out


def arm_pose(body, shape: np.ndarray, elevation_deg: float) -> np.ndarray:
    """(J, 3) rest-frame rotvecs that swing both upper arms (about the body's forward axis)
    so shoulder->elbow points ``elevation_deg`` above horizontal (-90 arms down, 0 T-pose)."""
    frames = body.rest_frames(shape)
    rot = np.zeros((body.n_bones, 3))
    for side, (arm, elbow) in _ARM[body.name].items():
        a, e = body.bone_index(arm), body.bone_index(elbow)
        d = frames[e, :3, 3] - frames[a, :3, 3]
        sign = 1.0 if side == ".L" else -1.0  # left arm at +X
        current = np.arctan2(d[2], sign * d[0])
        swing = np.radians(elevation_deg) - current  # positive lifts the arm
        world = np.array([0.0, -sign * swing, 0.0])  # about -Y lifts +X side up
        rot[a] = frames[a, :3, :3].T @ world  # the same rotation in the bone's rest frame
    return rot


def height_shape_index(body) -> int | None:
    """Index of the shape parameter that mostly controls stature (anny 'height', SMPL-X beta0)."""
    if "height" in body.shape_names:
        return body.shape_names.index("height")
    return 0 if len(body.shape_names) else None


__all__ = ["PosePrior", "joint_bones", "joint_indices", "face_vertices", "arm_pose", "height_shape_index"]
