"""The body-model interface shared by every provider (anny, SMPL-X).

Coordinates: metres, Z up, the body facing -Y, its left side (``.L`` /
``left_*`` bones) at +X: Blender's conventions.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from . import lbs


class BodyModelError(ValueError):
    """A body model file is missing or malformed (message says what to fix)."""


@dataclass
class Pose:
    """Bone rotations (J, 3) as axis-angle in each bone's rest frame (radians) and the
    root's translation (3,) in metres, armature space."""

    rotations: np.ndarray
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @staticmethod
    def zero(n_bones: int) -> "Pose":
        return Pose(np.zeros((n_bones, 3)), np.zeros(3))

    def matrices(self) -> np.ndarray:
        return lbs.rotvec_to_matrix(self.rotations)


@dataclass
class PosedBody:
    """A posed evaluation: vertices (N, 3), world bone frames (J, 4, 4),
    skinning transforms (J, 4, 4), rest vertices (N, 3), rest frames (J, 4, 4)."""

    vertices: np.ndarray
    world_frames: np.ndarray
    skinning: np.ndarray
    rest_vertices: np.ndarray
    rest_frames: np.ndarray

    @property
    def joints(self) -> np.ndarray:
        """(J, 3) posed bone heads."""
        return self.world_frames[:, :3, 3]


class BodyModel(ABC):
    """A skinned parametric body: shape parameters -> rest mesh and skeleton, pose -> LBS.

    Attributes every provider sets:
      name (str), faces (F, 3) int32, corner_uvs (F, 3, 2) float32 (V up),
      skin_indices (N, K) int, skin_weights (N, K) float32 (rows sum to 1),
      bone_names (list[str], J), parents (J,) int (-1 root, parents first),
      shape_names (list[str], S), vertex_part (N,) int8 into part_labels,
      hip_bones (left, right) bone names used by the star pose;
      uv_source (str): where corner_uvs came from (what report.json says).
    """

    name: str
    faces: np.ndarray
    corner_uvs: np.ndarray
    skin_indices: np.ndarray
    skin_weights: np.ndarray
    bone_names: list[str]
    parents: np.ndarray
    shape_names: list[str]
    vertex_part: np.ndarray
    part_labels: list[str]
    hip_bones: tuple[str, str]
    uv_source: str = "model file"

    @property
    def n_vertices(self) -> int:
        return len(self.skin_indices)

    @property
    def n_bones(self) -> int:
        return len(self.bone_names)

    @abstractmethod
    def default_shape(self) -> np.ndarray:
        """(S,) the neutral shape parameters."""

    def shape_limits(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(low (S,), high (S,)) beyond which the model clamps shape values, or None (unbounded)."""
        return None

    @abstractmethod
    def rest_vertices(self, shape: np.ndarray) -> np.ndarray:
        """(N, 3) rest-pose vertices for shape parameters (S,)."""

    @abstractmethod
    def rest_frames(self, shape: np.ndarray) -> np.ndarray:
        """(J, 4, 4) rest bone frames (Blender EditBone.matrix) for shape (S,)."""

    def bone_lengths(self, frames: np.ndarray) -> np.ndarray:
        """(J,) display lengths: distance to the child head along the bone (min 1 cm)."""
        heads = frames[:, :3, 3]
        lengths = np.full(self.n_bones, np.nan)
        for j in range(1, self.n_bones):  # J ~ 100: metadata, not vertex data
            p = self.parents[j]
            d = float(np.dot(heads[j] - heads[p], frames[p, :3, 1]))
            if d > 1e-3 and (np.isnan(lengths[p]) or d < lengths[p]):
                lengths[p] = d
        for j in range(self.n_bones):
            if np.isnan(lengths[j]):
                lengths[j] = 0.5 * lengths[self.parents[j]] if self.parents[j] >= 0 and not np.isnan(lengths[self.parents[j]]) else 0.05
        return np.maximum(lengths, 0.01)

    def bone_index(self, name: str) -> int:
        return self.bone_names.index(name)

    def pose(self, shape: np.ndarray, pose: Pose, rest_vertices: np.ndarray | None = None) -> PosedBody:
        """LBS of the rest mesh (or of given ``rest_vertices`` with this model's weights)."""
        rest = self.rest_vertices(shape) if rest_vertices is None else rest_vertices
        frames = self.rest_frames(shape)
        world, skinning = lbs.forward_kinematics(frames, self.parents, pose.matrices(), pose.translation)
        verts = lbs.skin_vertices(rest, self.skin_indices, self.skin_weights, skinning)
        return PosedBody(verts, world, skinning, rest, frames)

    def star_pose(self, shape: np.ndarray, angle: float = 0.5) -> Pose:
        """SHERT's canonical "star" pose: the rest pose with both hips rotated by
        ``angle`` radians about the forward axis so the legs spread."""
        frames = self.rest_frames(shape)
        rot = np.zeros((self.n_bones, 3))
        for name, sign in zip(self.hip_bones, (-1.0, 1.0)):
            j = self.bone_index(name)
            world_axis = np.array([0.0, sign * angle, 0.0])  # about +/-Y: left foot to +X
            rot[j] = frames[j, :3, :3].T @ world_axis  # the same rotation in the bone's frame
        return Pose(rot, np.zeros(3))

    def height(self, shape: np.ndarray) -> float:
        """Rest-pose extent along Z, metres."""
        z = self.rest_vertices(shape)[:, 2]
        return float(z.max() - z.min())


def orthonormal_frames(heads: np.ndarray, directions: np.ndarray, forward=(0.0, -1.0, 0.0)) -> np.ndarray:
    """(J, 4, 4) right-handed frames at ``heads`` (J, 3): Y along ``directions`` (J, 3),
    X = Y x forward (world up when forward is -Y and Y points along a limb), Z = X x Y."""
    y = directions / np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), 1e-12)
    ref = np.broadcast_to(np.asarray(forward, dtype=np.float64), y.shape).copy()
    parallel = np.abs(np.sum(y * ref, axis=1)) > 0.95
    ref[parallel] = (0.0, 0.0, 1.0)
    x = np.cross(y, ref)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    z = np.cross(x, y)
    frames = np.tile(np.eye(4), (len(heads), 1, 1))
    frames[:, :3, 0], frames[:, :3, 1], frames[:, :3, 2], frames[:, :3, 3] = x, y, z, heads
    return frames
