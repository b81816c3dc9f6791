"""Armatures from the core's skeleton (rest frames = ``EditBone.matrix``), poses, binding.

Conventions are those of ``core.lbs``: a Pose holds each bone's rotation in its own
rest frame and the root's translation in armature space.
"""
from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from ..core.body import lbs
from ..core.body.base import Pose

BONE_ORDER_KEY = "shert_bone_names"


class _ActiveObject:
    """Make ``obj`` the active object in Object mode for the duration (works headless)."""

    def __init__(self, obj):
        self.obj = obj

    def __enter__(self):
        view_layer = bpy.context.view_layer
        if bpy.context.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        self.previous = view_layer.objects.active
        view_layer.objects.active = self.obj
        return self.obj

    def __exit__(self, *exc):
        if bpy.context.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        if self.previous is not None and self.previous.name in bpy.context.view_layer.objects:
            bpy.context.view_layer.objects.active = self.previous
        return False


def new_armature(name: str, bone_names, parents, rest_frames: np.ndarray, lengths: np.ndarray, collection=None):
    """An armature object whose bones' rest matrices (``Bone.matrix_local``) are the
    frames (J, 4, 4), with parents (J,) (-1: root), display lengths (J,), no connected
    bones. All Edit-mode work happens in one pass; returns in Object mode."""
    rest_frames = np.asarray(rest_frames, dtype=np.float64)
    parents = np.asarray(parents)
    lengths = np.asarray(lengths, dtype=np.float64)
    if not (len(bone_names) == len(parents) == len(rest_frames) == len(lengths)):
        raise ValueError("bone_names, parents, rest_frames and lengths must have one entry per bone")
    arm = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, arm)
    (collection or bpy.context.scene.collection).objects.link(obj)
    with _ActiveObject(obj):
        bpy.ops.object.mode_set(mode="EDIT")
        edit_bones = arm.edit_bones
        created = []
        for j, bone_name in enumerate(bone_names):  # J ~ 100 bones: metadata, not vertex data
            eb = edit_bones.new(bone_name)
            eb.head = (0.0, 0.0, 0.0)
            eb.tail = (0.0, float(lengths[j]), 0.0)
            eb.use_connect = False
            eb.matrix = Matrix(rest_frames[j].tolist())
            created.append(eb)
        for j, p in enumerate(parents):
            if p >= 0:
                created[j].parent = created[p]
        bpy.ops.object.mode_set(mode="OBJECT")
    obj[BONE_ORDER_KEY] = [str(s) for s in bone_names]
    return obj


def set_rest_frames(arm_obj, names, rest_frames: np.ndarray, lengths: np.ndarray) -> None:
    """Move existing bones' rest matrices to ``rest_frames`` (J, 4, 4) with display
    ``lengths`` (J,) in one Edit-mode pass (e.g. after a shape change)."""
    rest_frames = np.asarray(rest_frames, dtype=np.float64)
    with _ActiveObject(arm_obj):
        bpy.ops.object.mode_set(mode="EDIT")
        edit_bones = arm_obj.data.edit_bones
        for j, bone_name in enumerate(names):  # J ~ 100 bones
            eb = edit_bones[bone_name]
            eb.head = (0.0, 0.0, 0.0)
            eb.tail = (0.0, float(lengths[j]), 0.0)
            eb.roll = 0.0
            eb.matrix = Matrix(rest_frames[j].tolist())
        bpy.ops.object.mode_set(mode="OBJECT")


def bone_names(arm_obj) -> list[str]:
    """Bone order of a Pose for this armature: as created by ``new_armature``, else Blender's."""
    stored = arm_obj.get(BONE_ORDER_KEY)
    return [str(s) for s in stored] if stored is not None else [b.name for b in arm_obj.data.bones]


def rest_matrices(arm_obj, names=None) -> np.ndarray:
    """(J, 4, 4) bone rest matrices in armature space (``Bone.matrix_local``), Pose order."""
    names = bone_names(arm_obj) if names is None else list(names)
    bones = arm_obj.data.bones
    flat = np.empty(len(bones) * 16, dtype=np.float32)
    bones.foreach_get("matrix_local", flat)
    mats = flat.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)  # column-major storage
    return mats[_positions(bones, names)]


def _positions(collection, names) -> np.ndarray:
    """For each name, its index in a bpy collection of bones."""
    index = {b.name: i for i, b in enumerate(collection)}
    missing = [n for n in names if n not in index]
    if missing:
        raise ValueError(f"armature has no bones {missing[:5]}")
    return np.array([index[n] for n in names], dtype=np.int64)


def _roots(arm_obj, names) -> np.ndarray:
    bones = arm_obj.data.bones
    return np.array([bones[n].parent is None for n in names])


def set_pose(arm_obj, pose: Pose, names=None) -> None:
    """Pose the armature: rotations (J, 3) rotvecs in each bone's rest frame become
    quaternions (rotation_mode 'QUATERNION'); the root translation (armature space)
    becomes the root pose bones' local location. Other bones get zero location, unit scale."""
    names = bone_names(arm_obj) if names is None else list(names)
    pose_bones = arm_obj.pose.bones
    rotations = np.asarray(pose.rotations, dtype=np.float64)
    if rotations.shape != (len(names), 3):
        raise ValueError(f"pose has {rotations.shape} rotations for {len(names)} bones")
    order = _positions(pose_bones, names)  # pose bone order position of each Pose entry
    quats = np.zeros((len(pose_bones), 4))
    quats[:, 0] = 1.0
    quats[order] = lbs.matrix_to_quaternion(lbs.rotvec_to_matrix(rotations))
    rest = rest_matrices(arm_obj, names)
    local = np.zeros((len(names), 3))
    roots = _roots(arm_obj, names)
    local[roots] = np.einsum("jba,b->ja", rest[roots, :3, :3], np.asarray(pose.translation, dtype=np.float64))
    location = np.zeros((len(pose_bones), 3))
    location[order] = local
    for pb in pose_bones:  # J ~ 100: rotation_mode is an enum (no foreach)
        pb.rotation_mode = "QUATERNION"
    pose_bones.foreach_set("rotation_quaternion", quats.astype(np.float32).ravel())
    pose_bones.foreach_set("location", location.astype(np.float32).ravel())
    pose_bones.foreach_set("scale", np.ones(len(pose_bones) * 3, dtype=np.float32))
    arm_obj.update_tag()
    bpy.context.view_layer.update()


def get_pose(arm_obj, names=None) -> Pose:
    """The armature's current pose (any rotation mode) as a Pose; the translation is the
    first root bone's location in armature space (other bones' locations are ignored)."""
    names = bone_names(arm_obj) if names is None else list(names)
    pose_bones = arm_obj.pose.bones
    flat = np.empty(len(pose_bones) * 16, dtype=np.float32)
    pose_bones.foreach_get("matrix_basis", flat)
    basis = flat.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)[_positions(pose_bones, names)]
    lin = basis[:, :3, :3]
    u, _, vt = np.linalg.svd(lin)  # strip any scale
    rotations = lbs.matrix_to_rotvec(u @ vt)
    roots = np.flatnonzero(_roots(arm_obj, names))
    translation = np.zeros(3)
    if len(roots):
        r = roots[0]
        translation = rest_matrices(arm_obj, names)[r, :3, :3] @ basis[r, :3, 3]
    return Pose(rotations, translation)


def set_world_matrix(obj, matrix: np.ndarray) -> None:
    """``obj.matrix_world`` from a (4, 4) array."""
    obj.matrix_world = Matrix(np.asarray(matrix, dtype=np.float64).tolist())


def bind_mesh(mesh_obj, arm_obj, modifier_name: str = "Armature"):
    """Deform ``mesh_obj`` by ``arm_obj`` through its vertex groups (Armature modifier:
    no envelopes, no preserve volume) and parent it to the armature. The mesh's
    coordinates are taken in the armature's space (as every body mesh, result and level of
    detail stores them), so it lands where the armature is, placed, turned or scaled (a
    fitted body on a mm or Y-up scan). Returns the modifier."""
    mod = mesh_obj.modifiers.get(modifier_name)
    if mod is None or mod.type != "ARMATURE":
        mod = mesh_obj.modifiers.new(modifier_name, "ARMATURE")
    mod.object = arm_obj
    mod.use_vertex_groups = True
    mod.use_bone_envelopes = False
    mod.use_deform_preserve_volume = False
    mesh_obj.parent = arm_obj
    mesh_obj.parent_type = "OBJECT"
    mesh_obj.matrix_parent_inverse = Matrix.Identity(4)
    mesh_obj.matrix_basis = Matrix.Identity(4)
    bpy.context.view_layer.update()
    return mod
