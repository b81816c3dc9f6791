"""SMPL-X from the user's own model file (``SMPLX_NEUTRAL.npz`` / ``_FEMALE`` / ``_MALE``).

SMPL-X is licensed per user: nothing of it is bundled. The file's arrays
(v_template, f, vt, ft, shapedirs, J_regressor, weights, kintree_table) are read
with numpy (no pickle). Without vt / ft the UVs come from ``smplx_uv.obj`` beside the
file, else from an xatlas atlas of the base mesh (``uv_source`` says which). Eyeballs (vertices >= 9,383) are dropped, the mesh is
converted from SMPL-X's Y-up frame to Blender's Z-up frame, and the rest frames
point each bone at its child so the Blender armature looks natural. Pose
conversion to and from SMPL-X axis-angle parameters is exact.

Pose-corrective blend shapes (posedirs) are not applied by ``pose``: Blender's armature
cannot reproduce them, and plain LBS keeps the result's armature posing identical to the
core's. They are read on request (``pose_corrective_offsets``) to bake the correctives of
one pose as a shape key. Expression blend shapes are the columns of ``shapedirs`` from
``EXPRESSION_START`` on (the SMPL-X release: 300 shape + 100 expression components);
``expression_offsets`` gives the first ``n_expressions`` of them.
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from . import lbs
from ..inputs.scan_checks import Y_UP_TO_Z_UP
from ..texture.uv_atlas import read_obj_uvs, xatlas_uvs
from .base import BodyModel, BodyModelError, Pose, orthonormal_frames

EYEBALL_START = 9383
SMPLX_VERTEX_COUNT = 10475

JOINT_NAMES = [
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "jaw", "left_eye_smplhf", "right_eye_smplhf",
] + [f"{side}_{finger}{i}" for side in ("left", "right")
     for finger in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3)]
EXPRESSION_START = 300  # shapedirs columns from here on are expression components
POSE_BASIS = 9 * 54  # posedirs: (R_j - I) of joints 1..54, row-major
BODY_JOINTS = 21  # body_pose covers joints 1..21
REQUIRED_KEYS = ("v_template", "f", "shapedirs", "J_regressor", "weights", "kintree_table")
PART_LABELS = ["body", "head", "face", "hand.L", "hand.R", "foot.L", "foot.R"]
UV_FILE_NAME = "smplx_uv.obj"  # SMPL-X's official UV file, read when the model npz has no vt / ft
FILE_NAMES = {"neutral": "SMPLX_NEUTRAL.npz", "female": "SMPLX_FEMALE.npz", "male": "SMPLX_MALE.npz"}


def resolve_model_path(path: Path | str, gender: str = "neutral") -> Path:
    """A model file path, or a folder holding ``SMPLX_{NEUTRAL,FEMALE,MALE}.npz``."""
    p = Path(path).expanduser()
    if p.is_dir():
        p = p / FILE_NAMES.get(gender.lower(), FILE_NAMES["neutral"])
    if not p.exists():
        raise BodyModelError(f"SMPL-X model file not found: {p} (download SMPL-X yourself and point --smplx-model / "
                             "the add-on preferences at the folder with SMPLX_NEUTRAL.npz)")
    return p


def _load_npz(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in REQUIRED_KEYS if k not in z.files]
            if missing:
                raise BodyModelError(f"{path.name} is not an SMPL-X model file: missing {', '.join(missing)}")
            return {k: z[k] for k in z.files if k in REQUIRED_KEYS + ("vt", "ft")}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        if isinstance(exc, BodyModelError):
            raise
        raise BodyModelError(f"cannot read SMPL-X model {path}: {exc.__class__.__name__}: {exc} "
                             "(expected the .npz release of SMPL-X)") from None


class SMPLXBody(BodyModel):
    name = "smplx"
    hip_bones = ("left_hip", "right_hip")

    def __init__(self, path: Path | str, gender: str = "neutral", n_betas: int = 10, n_expressions: int = 10):
        path = resolve_model_path(path, gender)
        z = _load_npz(path)
        v = np.asarray(z["v_template"], dtype=np.float64)
        f = np.asarray(z["f"], dtype=np.int64)
        kintree = np.asarray(z["kintree_table"])
        weights = np.asarray(z["weights"], dtype=np.float64)
        regressor = np.asarray(z["J_regressor"], dtype=np.float64)
        shapedirs = np.asarray(z["shapedirs"], dtype=np.float64)
        n, j = len(v), kintree.shape[-1]
        if (v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or weights.shape != (n, j)
                or regressor.shape != (j, n) or shapedirs.shape[:2] != (n, 3) or j != len(JOINT_NAMES)):
            raise BodyModelError(f"{path.name}: inconsistent SMPL-X arrays (v_template {v.shape}, f {f.shape}, "
                                 f"weights {weights.shape}, J_regressor {regressor.shape}, {j} joints; expected 55)")
        if f.min() < 0 or f.max() >= n:
            raise BodyModelError(f"{path.name}: face indices out of range")
        self.path, self.gender = path, gender
        keep_n = EYEBALL_START if n == SMPLX_VERTEX_COUNT else n
        keep_face = (f < keep_n).all(axis=1)
        self.faces = f[keep_face].astype(np.int32)
        self.corner_uvs, self.uv_source = self._uvs(z, path, v[:keep_n], f, keep_face)
        c = Y_UP_TO_Z_UP
        self._template = v @ c.T
        self._regressor = regressor
        self.n_betas = min(n_betas, shapedirs.shape[2])
        self._shapedirs = np.einsum("ab,nbk->nak", c, shapedirs[:, :, : self.n_betas])[:keep_n].reshape(keep_n * 3, -1)
        self._full_shapedirs = np.einsum("ab,nbk->nak", c, shapedirs[:, :, : self.n_betas])  # for the joints
        expr = shapedirs[:keep_n, :, EXPRESSION_START: EXPRESSION_START + max(int(n_expressions), 0)]
        self._expression_dirs = np.einsum("ab,nbk->kna", c, expr).astype(np.float32)  # (E, N, 3), Z up
        self._posedirs = None  # read on demand (pose_corrective_dirs): ~120 MB as float64
        top = min(8, j)
        idx = np.argsort(-weights, axis=1)[:, :top]
        w = np.take_along_axis(weights, idx, axis=1)
        w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
        self.skin_indices = idx[:keep_n].astype(np.int32)
        self.skin_weights = w[:keep_n].astype(np.float32)
        parents = kintree[0].astype(np.int64)
        parents[0] = -1
        self.parents = parents
        self.bone_names = list(JOINT_NAMES)
        self.shape_names = [f"beta{i}" for i in range(self.n_betas)]
        self._keep_n = keep_n
        self.part_labels = PART_LABELS
        self.vertex_part = self._parts_from_weights(idx[:keep_n, 0])

    @staticmethod
    def _uvs(z: dict, path: Path, base_vertices: np.ndarray, f: np.ndarray, keep_face: np.ndarray
             ) -> tuple[np.ndarray, str]:
        """Corner UVs of the kept faces and their source: the model file's vt/ft, else
        ``smplx_uv.obj`` beside it, else an xatlas atlas of the eyeball-free base mesh."""
        if "vt" in z and "ft" in z and np.shape(z["ft"]) == f.shape:
            uv = np.asarray(z["vt"], dtype=np.float32)[np.asarray(z["ft"], dtype=np.int64)]
            return uv[keep_face], "model file"
        uv_file = path.parent / UV_FILE_NAME
        if uv_file.exists():
            try:
                return read_obj_uvs(uv_file, f)[keep_face], UV_FILE_NAME
            except (OSError, ValueError) as exc:
                raise BodyModelError(f"cannot use {uv_file}: {exc}") from None
        return xatlas_uvs(base_vertices, f[keep_face]), "xatlas"

    @staticmethod
    def _bone_part(name: str) -> int:
        """Body-part id of a bone name (head, hand, foot or body)."""
        if name in ("head", "jaw", "left_eye_smplhf", "right_eye_smplhf"):
            return PART_LABELS.index("head")
        side = "L" if name.startswith("left_") else "R" if name.startswith("right_") else None
        limb = name.split("_", 1)[-1]
        if side and (limb == "wrist" or limb.rstrip("123") in ("index", "middle", "pinky", "ring", "thumb")):
            return PART_LABELS.index(f"hand.{side}")
        if side and limb in ("ankle", "foot"):
            return PART_LABELS.index(f"foot.{side}")
        return 0

    def _parts_from_weights(self, dominant: np.ndarray) -> np.ndarray:
        """(N,) part ids from each vertex's dominant bone; "face" is the front of the head."""
        part = np.array([self._bone_part(n) for n in self.bone_names], dtype=np.int8)[dominant]
        rest = self._template[: self._keep_n]
        head = part == PART_LABELS.index("head")
        if head.any():
            part[head & (rest[:, 1] < np.median(rest[head, 1]) - 0.02)] = PART_LABELS.index("face")
        return part

    def default_shape(self) -> np.ndarray:
        return np.zeros(self.n_betas)

    @property
    def n_expressions(self) -> int:
        return len(self._expression_dirs)

    def expression_offsets(self) -> np.ndarray:
        """(E, N, 3) metres, Z up: each expression component's vertex offsets at coefficient 1
        (E = 0 when the model file has no expression columns)."""
        return self._expression_dirs

    def pose_corrective_dirs(self) -> np.ndarray:
        """(N, 3, 486) float32 pose-corrective directions in SMPL-X's Y-up frame (the model
        file's ``posedirs``, eyeballs dropped), read from the file on first use."""
        if self._posedirs is None:
            try:
                with np.load(self.path, allow_pickle=False) as z:
                    raw = np.asarray(z["posedirs"], dtype=np.float32) if "posedirs" in z.files else None
            except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
                raise BodyModelError(f"cannot read posedirs from {self.path}: {exc}") from None
            n = len(self._template)
            if raw is not None and raw.shape == (POSE_BASIS, n * 3):
                raw = raw.T.reshape(n, 3, POSE_BASIS)
            if raw is None or raw.shape != (n, 3, POSE_BASIS):
                raise BodyModelError(f"{self.path.name} has no pose correctives (posedirs of shape ({n}, 3, "
                                     f"{POSE_BASIS})): cannot bake them")
            self._posedirs = np.ascontiguousarray(raw[: self._keep_n])
        return self._posedirs

    def pose_corrective_offsets(self, shape: np.ndarray, pose: Pose) -> np.ndarray:
        """(N, 3) metres, Z up: SMPL-X's pose-corrective offsets of the rest mesh for ``pose``
        (added before skinning; zero for the zero pose)."""
        full_pose, _ = self.pose_to_smplx(self._check(shape), pose)
        r = lbs.rotvec_to_matrix(full_pose)[1:]  # (54, 3, 3): every joint but the root
        feature = (r - np.eye(3)).reshape(-1).astype(np.float32)
        offsets = np.einsum("nak,k->na", self.pose_corrective_dirs(), feature).astype(np.float64)
        return offsets @ Y_UP_TO_Z_UP.T

    def _check(self, shape: np.ndarray) -> np.ndarray:
        shape = np.asarray(shape, dtype=np.float64).ravel()
        if len(shape) > self.n_betas:
            shape = shape[: self.n_betas]
        return np.pad(shape, (0, self.n_betas - len(shape)))

    def rest_vertices(self, shape: np.ndarray) -> np.ndarray:
        b = self._check(shape)
        return self._template[: self._keep_n] + (self._shapedirs @ b).reshape(-1, 3)

    def joints(self, shape: np.ndarray) -> np.ndarray:
        """(55, 3) rest joints from the full (eyeballs included) shaped template."""
        b = self._check(shape)
        full = self._template + np.einsum("nak,k->na", self._full_shapedirs, b)
        return self._regressor @ full

    def rest_frames(self, shape: np.ndarray) -> np.ndarray:
        heads = self.joints(shape)
        direction = np.zeros_like(heads)
        primary_child = {}
        for c in range(1, len(self.parents)):
            primary_child.setdefault(int(self.parents[c]), c)
        primary_child[0] = JOINT_NAMES.index("spine1")
        primary_child[JOINT_NAMES.index("spine3")] = JOINT_NAMES.index("neck")
        for j in range(len(heads)):  # 55 bones
            if j in primary_child:
                direction[j] = heads[primary_child[j]] - heads[j]
            else:
                direction[j] = heads[j] - heads[self.parents[j]]
            if np.linalg.norm(direction[j]) < 1e-6:
                direction[j] = (0.0, 0.0, 1.0)
        return orthonormal_frames(heads, direction)

    # -- SMPL-X parameter conversion ------------------------------------------------
    def pose_from_smplx(self, shape: np.ndarray, full_pose: np.ndarray, transl: np.ndarray | None = None) -> Pose:
        """(55, 3) SMPL-X axis-angle (Y-up, world-aligned joint frames) -> a Pose."""
        frames = self.rest_frames(shape)[:, :3, :3]
        r = lbs.rotvec_to_matrix(np.asarray(full_pose, dtype=np.float64).reshape(-1, 3))
        c = Y_UP_TO_Z_UP
        local = np.swapaxes(frames, 1, 2) @ (c @ r @ c.T) @ frames
        t = np.zeros(3) if transl is None else c @ np.asarray(transl, dtype=np.float64).ravel()
        return Pose(lbs.matrix_to_rotvec(local), t)

    def pose_to_smplx(self, shape: np.ndarray, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of ``pose_from_smplx``: (55, 3) SMPL-X axis-angle and transl (3,)."""
        frames = self.rest_frames(shape)[:, :3, :3]
        c = Y_UP_TO_Z_UP
        world = frames @ pose.matrices() @ np.swapaxes(frames, 1, 2)
        return lbs.matrix_to_rotvec(c.T @ world @ c), c.T @ np.asarray(pose.translation, dtype=np.float64)
