"""Motion: AMASS-style SMPL-X motion files, and their retargeting onto a result's rig.

Motion file (``.npz``): ``poses`` (T, 165) SMPL-X axis-angle in SMPL-X joint order (55 x 3;
(T, 156) SMPL+H is taken too: no jaw / eyes) or split keys ``root_orient`` (T, 3),
``pose_body`` (T, 63), ``pose_hand`` (T, 90), ``pose_jaw`` (T, 3), ``pose_eye`` (T, 6);
``trans`` (T, 3) metres; ``mocap_frame_rate`` (or ``mocap_framerate``, default 30).
AMASS's world is Z up: ``root_orient`` stands the Y-up model up (``up="Z"``); a file in
SMPL-X's own Y-up world is read with ``up="Y"``.

Retargeting works with world rotations: G_j, each SMPL-X joint's rotation relative to the
upright body at rest (Blender's Z-up frame), drives the rig bone mapped to it (``ANNY_BONES``
for anny; SMPL-X rigs map every joint to its own bone, which reproduces SMPL-X posing
exactly); unmapped bones keep their rest rotation relative to their parent. For a rig whose
rest pose is not SMPL-X's T-pose (anny's arms hang at ~45 degrees), mapped bones are first
turned (minimal rotation) from their rest direction to SMPL-X's T-pose direction
(``T_POSE_DIRECTIONS``); the twist about the bone is not matched.

Pure numpy; never imports bpy.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..body.smplx import JOINT_NAMES
from ..body.lbs import matrix_to_rotvec, rotvec_to_matrix
from .scan_checks import Y_UP_TO_Z_UP

C = Y_UP_TO_Z_UP

# SMPL-X's kinematic tree (parent of each of the 55 joints in JOINT_NAMES order): needed to
# retarget onto rigs that are not SMPL-X (no model file at hand)
_TREE = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15]
SMPLX_PARENTS = np.array(_TREE + [20 if i % 3 == 0 else 25 + i - 1 for i in range(15)]
                         + [21 if i % 3 == 0 else 40 + i - 1 for i in range(15)])

# SMPL-X joint -> anny bone (documented in the README). Unlisted joints (jaw, left/right_foot:
# the toes) drive nothing; anny bones between mapped ones (spine04, spine02, neck02-03,
# upperarm02, ...) follow their parents.
ANNY_BONES = {
    "pelvis": "root", "left_hip": "upperleg01.L", "right_hip": "upperleg01.R", "spine1": "spine05",
    "left_knee": "lowerleg01.L", "right_knee": "lowerleg01.R", "spine2": "spine03", "left_ankle": "foot.L",
    "right_ankle": "foot.R", "spine3": "spine01", "neck": "neck01", "left_collar": "clavicle.L",
    "right_collar": "clavicle.R", "head": "head", "left_shoulder": "upperarm01.L", "right_shoulder": "upperarm01.R",
    "left_elbow": "lowerarm01.L", "right_elbow": "lowerarm01.R", "left_wrist": "wrist.L", "right_wrist": "wrist.R",
    "left_eye_smplhf": "eye.L", "right_eye_smplhf": "eye.R",
}
for _side, _s in (("left", "L"), ("right", "R")):
    for _finger, _k in (("thumb", 1), ("index", 2), ("middle", 3), ("ring", 4), ("pinky", 5)):
        for _i in (1, 2, 3):
            ANNY_BONES[f"{_side}_{_finger}{_i}"] = f"finger{_k}-{_i}.{_s}"


def _t_pose_direction(joint: str) -> np.ndarray | None:
    """Unit direction (Z up, facing -Y, left = +X) of a joint's bone in SMPL-X's rest T-pose,
    or None where the rest pose is kept (pelvis, ankles, eyes, jaw)."""
    side = 1.0 if joint.startswith("left_") else -1.0
    limb = joint.split("_", 1)[-1]
    if joint in ("spine1", "spine2", "spine3", "neck", "head"):
        return np.array([0.0, 0.0, 1.0])
    if limb in ("collar", "shoulder", "elbow", "wrist") or limb.rstrip("123") in ("index", "middle", "ring", "pinky"):
        return np.array([side, 0.0, 0.0])
    if limb.rstrip("123") == "thumb":
        return np.array([side, -1.0, 0.0]) / np.sqrt(2.0)
    if limb in ("hip", "knee"):
        return np.array([0.0, 0.0, -1.0])
    return None


T_POSE_DIRECTIONS = {j: d for j in JOINT_NAMES if (d := _t_pose_direction(j)) is not None}


class MotionError(ValueError):
    """A motion file cannot be used (message says what to fix)."""


@dataclass
class Motion:
    """full_pose (T, 55, 3) SMPL-X axis-angle, trans (T, 3) metres, both in the file's world
    (``up``: "Z" AMASS, "Y" SMPL-X); fps frames per second."""

    full_pose: np.ndarray
    trans: np.ndarray
    fps: float
    up: str = "Z"

    @property
    def n_frames(self) -> int:
        return len(self.full_pose)


def load_motion(path: str | Path, up: str = "Z") -> Motion:
    """Read an AMASS-style motion ``.npz`` (see the module docstring)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as exc:
        raise MotionError(f"cannot read motion {path}: {exc.strerror or exc}") from None
    if head != b"PK\x03\x04":
        raise MotionError(f"cannot read motion {path}: not an .npz file (a zip archive of arrays, as numpy.savez "
                          "writes)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise MotionError(f"cannot read motion {path}: {exc}") from None
    if "poses" in data:
        poses = np.asarray(data["poses"], np.float64)
        if poses.ndim != 2 or poses.shape[1] not in (156, 165):
            raise MotionError(f"{path.name}: 'poses' is {poses.shape}, expected (T, 165) SMPL-X or (T, 156) SMPL+H")
        if poses.shape[1] == 156:  # SMPL+H: 22 body joints, then the hands; no jaw / eyes
            poses = np.concatenate([poses[:, :66], np.zeros((len(poses), 9)), poses[:, 66:]], axis=1)
    elif "pose_body" in data:
        t = len(data["pose_body"])
        part = lambda k, n: np.asarray(data.get(k, np.zeros((t, n))), np.float64).reshape(t, n)  # noqa: E731
        poses = np.concatenate([part("root_orient", 3), part("pose_body", 63), part("pose_jaw", 3),
                                part("pose_eye", 6), part("pose_hand", 90)], axis=1)
    else:
        raise MotionError(f"{path.name}: no 'poses' (T, 165) or 'pose_body' (T, 63): not an AMASS-style motion")
    t = len(poses)
    if t == 0:
        raise MotionError(f"{path.name}: the motion has no frames")
    trans = np.asarray(data.get("trans", np.zeros((t, 3))), np.float64).reshape(-1, 3)
    if len(trans) != t:
        raise MotionError(f"{path.name}: {len(trans)} translations for {t} poses")
    fps = float(np.asarray(data.get("mocap_frame_rate", data.get("mocap_framerate", 30.0))).reshape(-1)[0])
    if not np.isfinite(poses).all() or not np.isfinite(trans).all() or not fps > 0:
        raise MotionError(f"{path.name}: non-finite poses / translations or frame rate {fps}")
    return Motion(poses.reshape(t, 55, 3), trans, fps, up.upper())


def world_rotations(motion: Motion, parents: np.ndarray) -> np.ndarray:
    """(T, 55, 3, 3) G_j: each SMPL-X joint's rotation in Blender's Z-up world relative to the
    upright body at rest (identity for an unposed, upright body)."""
    r = rotvec_to_matrix(motion.full_pose.reshape(-1, 3)).reshape(motion.n_frames, 55, 3, 3)
    local = C @ r @ C.T  # SMPL-X's world-aligned joint frames, seen in Z-up
    g = np.empty_like(local)
    # AMASS (Z up): root_orient already stands the model up: G_0 = R_0 C^T
    g[:, 0] = r[:, 0] @ C.T if motion.up == "Z" else local[:, 0]
    for j in range(1, 55):  # 55 joints, parents first: arrays over frames
        g[:, j] = g[:, parents[j]] @ local[:, j]
    return g


def retarget(g: np.ndarray, bone_names: list[str], parents: np.ndarray, rest_frames: np.ndarray,
             mapping: dict[str, str], align_rest: bool) -> np.ndarray:
    """(T, J, 3) rotvecs of a rig's bones in their rest frames (``lbs`` conventions) from the
    SMPL-X world rotations ``g`` (T, 55, 3, 3). ``mapping`` SMPL-X joint -> bone name;
    ``rest_frames`` (J, 4, 4) armature-space rest matrices (bone along local Y); ``align_rest``
    turns mapped bones from their rest direction to SMPL-X's T-pose direction first."""
    index = {n: i for i, n in enumerate(bone_names)}
    driver = {index[b]: JOINT_NAMES.index(j) for j, b in mapping.items() if b in index}
    if not driver:
        raise MotionError("no bone of this rig is mapped to an SMPL-X joint")
    f = np.asarray(rest_frames, np.float64)[:, :3, :3]
    t, n = len(g), len(bone_names)
    d = np.empty((t, n, 3, 3))
    out = np.zeros((t, n, 3))
    for b in range(n):  # J ~ 100 bones, parents first; arrays over frames
        p = parents[b]
        parent_d = d[:, p] if p >= 0 else np.broadcast_to(np.eye(3), (t, 3, 3))
        if b not in driver:
            d[:, b] = parent_d
            continue
        joint = JOINT_NAMES[driver[b]]
        align = np.eye(3)
        if align_rest and joint in T_POSE_DIRECTIONS:
            align = _min_rotation(f[b][:, 1], T_POSE_DIRECTIONS[joint])
        d[:, b] = g[:, driver[b]] @ align
        rel = np.swapaxes(parent_d, 1, 2) @ d[:, b]
        out[:, b] = matrix_to_rotvec(f[b].T @ rel @ f[b])
    return out


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation turning unit direction a onto b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return rotvec_to_matrix((np.pi * perp / np.linalg.norm(perp))[None])[0]
    return rotvec_to_matrix((axis / s * np.arctan2(s, c))[None])[0]


def root_translations(motion: Motion, pelvis_rest: np.ndarray | None, start: np.ndarray) -> np.ndarray:
    """(T, 3) root translations (armature space, Z up). With ``pelvis_rest`` (3,) the rig is
    SMPL-X: SMPL-X's own translation (rotation about the pelvis, then ``trans``); else (another
    rig) the motion's displacement from its first frame added to ``start`` (3,)."""
    tr = motion.trans if motion.up == "Z" else motion.trans @ C.T
    if pelvis_rest is None:
        return np.asarray(start, np.float64) + tr - tr[0]
    j0 = C.T @ np.asarray(pelvis_rest, np.float64)  # the pelvis in SMPL-X's Y-up model frame
    if motion.up == "Z":  # X = R (M - J0) + J0 + trans in AMASS's world, the body at C M
        return tr + j0 - C @ j0
    return tr
