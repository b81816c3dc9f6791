"""Poses over time -> a Blender Action on an armature (layered actions, Blender 4.4+: one layer,
one keyframe strip, one slot; legacy F-curves before), written with ``foreach_set`` per F-curve."""
from __future__ import annotations

import bpy
import numpy as np

from ..core.body import lbs
from .armature import _positions, _roots, bone_names, rest_matrices


def _continuous(q: np.ndarray) -> np.ndarray:
    """(T, J, 4) quaternions with signs chosen so consecutive frames agree (no flips when interpolated)."""
    dots = np.einsum("tjk,tjk->tj", q[1:], q[:-1])
    sign = np.concatenate([np.ones((1, q.shape[1])), np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)])
    return q * sign[..., None]


def pose_action(arm_obj, rotations: np.ndarray, translations: np.ndarray, fps: float, name: str,
                names=None, frame_start: int = 1):
    """Key ``rotations`` (T, J, 3) rotvecs in each bone's rest frame (``lbs`` conventions, bones
    ``names``) and root ``translations`` (T, 3, armature space) on frames frame_start.. as a new
    Action assigned to ``arm_obj``; sets the scene's frame rate and range. Returns the action."""
    names = bone_names(arm_obj) if names is None else list(names)
    t, j = rotations.shape[:2]
    q = _continuous(lbs.matrix_to_quaternion(lbs.rotvec_to_matrix(rotations.reshape(-1, 3))).reshape(t, j, 4))
    rest = rest_matrices(arm_obj, names)
    roots = np.flatnonzero(_roots(arm_obj, names))
    loc = np.einsum("jba,tb->tja", rest[roots, :3, :3], np.asarray(translations, np.float64))  # (T, R, 3)
    action = bpy.data.actions.new(name)
    layered = hasattr(action, "slots")  # Blender 4.4+; 4.2-4.3 have the legacy action.fcurves
    if layered:
        slot = action.slots.new(id_type="OBJECT", name=arm_obj.name)
        bag = action.layers.new("Layer").strips.new(type="KEYFRAME").channelbag(slot, ensure=True)
    frames = frame_start + np.arange(t, dtype=np.float64)

    def curve(path: str, index: int, values: np.ndarray, group: str) -> None:
        fc = (bag.fcurves.new(path, index=index, group_name=group) if layered
              else action.fcurves.new(path, index=index, action_group=group))
        fc.keyframe_points.add(t)
        fc.keyframe_points.foreach_set("co", np.stack([frames, values], axis=1).astype(np.float32).ravel())
        fc.keyframe_points.foreach_set("interpolation", np.full(t, 1, np.int32))  # LINEAR
        fc.update()

    for b, bone in enumerate(names):  # J ~ 100 bones x 4 curves; frames are arrays
        path = f'pose.bones["{bone}"].'
        for k in range(4):
            curve(path + "rotation_quaternion", k, q[:, b, k], bone)
    for r, b in enumerate(roots):
        for k in range(3):
            curve(f'pose.bones["{names[b]}"].location', k, loc[:, r, k], names[b])
    order = _positions(arm_obj.pose.bones, names)
    for i in order:
        arm_obj.pose.bones[int(i)].rotation_mode = "QUATERNION"
    if arm_obj.animation_data is None:
        arm_obj.animation_data_create()
    arm_obj.animation_data.action = action
    if layered:
        arm_obj.animation_data.action_slot = slot
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = max(1, int(round(fps))), max(1, int(round(fps))) / fps
    scene.frame_start, scene.frame_end = frame_start, frame_start + t - 1
    scene.frame_set(frame_start)
    return action


def action_fcurves(action) -> list:
    """Every F-curve of an Action (all layers, strips and slots; legacy ``action.fcurves`` before 4.4)."""
    if not hasattr(action, "layers"):
        return list(action.fcurves)
    return [fc for layer in action.layers for strip in layer.strips for bag in getattr(strip, "channelbags", ())
            for fc in bag.fcurves]


def scale_locations(action, factor: float) -> None:
    """Multiply the values (and handles) of an Action's ``location`` F-curves by ``factor``
    (unit change of an armature that moves with its Action)."""
    for fc in action_fcurves(action):  # ~ a few curves per root bone; keys move in bulk
        if not fc.data_path.endswith(".location"):
            continue
        points = fc.keyframe_points
        for prop in ("co", "handle_left", "handle_right"):
            xy = np.empty(len(points) * 2, dtype=np.float32)
            points.foreach_get(prop, xy)
            xy[1::2] *= factor
            points.foreach_set(prop, xy)
        fc.update()


def shift_frames(action, offset: float) -> None:
    """Move every key (and its handles) of an Action by ``offset`` frames."""
    for fc in action_fcurves(action):
        points = fc.keyframe_points
        for prop in ("co", "handle_left", "handle_right"):
            xy = np.empty(len(points) * 2, dtype=np.float32)
            points.foreach_get(prop, xy)
            xy[0::2] += offset
            points.foreach_set(prop, xy)
        fc.update()
