"""Game-engine export presets: a result and its armature written for one engine, through a
temporary copy that the preset may change (units, influences per vertex) without touching
the user's objects.

Every preset: the body at the origin frame of its armature (object transforms dropped, so a
rig placed on a mm scan still exports a body in metres), no leaf bones, bones kept as
Blender has them (+Y along each bone, pointing at its child: what Unreal's IK Retargeter and
Unity's Humanoid map by name and world direction), deform bones only, at most
``max_influences`` bone weights per vertex (the smallest dropped, the rest renormalised to
sum 1), the texture inside the file (FBX embedded media, GLB buffer), shape keys kept, the
armature's current Action as the one take (FBX: the scene's frame range, starting at time 0;
glTF: the active Action only).

- ``unreal``: FBX in centimetres with every node at scale 1 (the data is scaled x100 and the
  file's UnitScaleFactor is 1), Z up, no axis rotation on any node, 8 influences.
- ``unity``: FBX in metres (UnitScaleFactor 100: Unity's Convert Units gives scale 1), Y up /
  -Z forward (Blender's FBX axes: the root node carries the -90 degree X rotation unless Unity's
  *Bake Axis Conversion* is ticked), 4 influences (Unity's default Skin Weights).
- ``fbx-generic``: FBX in metres, Y up, 8 influences (DCC tools, MotionBuilder, Godot's FBX).
- ``gltf-web``: binary glTF (metres, Y up by the spec), 4 influences (one JOINTS_0 /
  WEIGHTS_0 set: what three.js and Babylon.js read), morph targets for the shape keys
  (positions only: morph normals would double their size; the base normals shade them).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from . import armature as arm
from .action import scale_locations, shift_frames
from .io import ExportFileError, export_objects
from .result import remove_objects
from .shape_keys import scale_shape_keys

_FBX_COMMON = dict(add_leaf_bones=False, primary_bone_axis="Y", secondary_bone_axis="X", use_armature_deform_only=True,
                   path_mode="COPY", embed_textures=True, object_types={"MESH", "ARMATURE"}, apply_unit_scale=True,
                   apply_scale_options="FBX_SCALE_ALL", bake_space_transform=False, use_mesh_modifiers=True,
                   mesh_smooth_type="FACE", bake_anim=True, bake_anim_use_nla_strips=False,
                   bake_anim_use_all_actions=False)  # one take: the armature's current Action (scaled with it)


@dataclass(frozen=True)
class ExportPreset:
    """name, label (UI), suffix of the file, file units per metre, up axis of the file,
    max bone influences per vertex, exporter keyword arguments."""

    name: str
    label: str
    suffix: str
    units_per_metre: float
    up: str
    max_influences: int
    options: dict = field(default_factory=dict)


PRESETS = {p.name: p for p in (
    ExportPreset("unreal", "Unreal Engine (FBX, cm, Z up, 8 weights)", ".fbx", 100.0, "Z", 8,
                 dict(_FBX_COMMON, axis_forward="Y", axis_up="Z")),
    ExportPreset("unity", "Unity (FBX, m, Y up, 4 weights)", ".fbx", 1.0, "Y", 4,
                 dict(_FBX_COMMON, axis_forward="-Z", axis_up="Y")),
    ExportPreset("fbx-generic", "Generic FBX (m, Y up, 8 weights)", ".fbx", 1.0, "Y", 8,
                 dict(_FBX_COMMON, axis_forward="-Z", axis_up="Y")),
    ExportPreset("gltf-web", "glTF for the web (GLB, m, Y up, 4 weights)", ".glb", 1.0, "Y", 4,
                 dict(export_format="GLB", export_influence_nb=4, export_all_influences=False, export_morph=True,
                      export_morph_normal=False, export_def_bones=True,
                      export_animation_mode="ACTIVE_ACTIONS")),
)}


def preset(name: str) -> ExportPreset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ExportFileError(f"unknown export preset {name!r}: use one of {', '.join(PRESETS)}") from None


def _copy_rig(rig, factor: float):
    """A copy of the armature at the identity transform, its rest skeleton, pose and Action
    locations scaled by ``factor``. Returns (copy, copied action or None)."""
    copy = rig.copy()
    copy.data = rig.data.copy()
    bpy.context.scene.collection.objects.link(copy)
    copy.matrix_world = Matrix.Identity(4)
    action = None
    if rig.animation_data is not None and rig.animation_data.action is not None:
        action = rig.animation_data.action.copy()
        copy.animation_data.action = action
        if hasattr(rig.animation_data, "action_slot") and rig.animation_data.action_slot is not None:
            copy.animation_data.action_slot = action.slots[rig.animation_data.action_slot.identifier]
    if factor != 1.0:
        names = [b.name for b in copy.data.bones]
        frames = arm.rest_matrices(copy, names)
        frames[:, :3, 3] *= factor
        lengths = np.empty(len(names), dtype=np.float32)
        copy.data.bones.foreach_get("length", lengths)
        arm.set_rest_frames(copy, names, frames, lengths.astype(np.float64) * factor)
        loc = np.empty(len(copy.pose.bones) * 3, dtype=np.float32)
        copy.pose.bones.foreach_get("location", loc)
        copy.pose.bones.foreach_set("location", loc * np.float32(factor))
        if action is not None:
            scale_locations(action, factor)
    return copy, action


def _copy_mesh(mesh_obj, rig_copy, factor: float, max_influences: int):
    """A copy of the mesh bound to ``rig_copy`` (its local coordinates are the armature's
    space), scaled by ``factor``, with at most ``max_influences`` renormalised bone weights."""
    copy = mesh_obj.copy()
    copy.data = mesh_obj.data.copy()
    bpy.context.scene.collection.objects.link(copy)
    if factor != 1.0:
        co = np.empty(len(copy.data.vertices) * 3, dtype=np.float32)
        copy.data.vertices.foreach_get("co", co)
        copy.data.vertices.foreach_set("co", co * np.float32(factor))
        scale_shape_keys(copy.data, factor)
        copy.data.update()
    for mod in copy.modifiers:
        if mod.type == "ARMATURE":
            mod.object = rig_copy
    copy.parent = rig_copy
    copy.matrix_parent_inverse = Matrix.Identity(4)
    copy.matrix_basis = Matrix.Identity(4)
    with arm._ActiveObject(copy):
        copy.select_set(True)
        bpy.ops.object.vertex_group_limit_total(group_select_mode="BONE_DEFORM", limit=max_influences)
        bpy.ops.object.vertex_group_normalize_all(group_select_mode="BONE_DEFORM", lock_active=False)
    return copy


def export_with_preset(rig, mesh_obj, path, name: str) -> Path:
    """Write ``mesh_obj`` (bound to the armature ``rig``) and the armature to ``path`` for
    the preset ``name`` (``PRESETS``); the file appears only when complete. The user's
    objects, names and scene units are as before afterwards. Returns the path."""
    p = preset(name)
    path = Path(path)
    if path.suffix.lower() != p.suffix:
        raise ExportFileError(f"preset {p.name} writes {p.suffix} files: name the output {path.stem}{p.suffix}")
    factor = p.units_per_metre if p.suffix == ".fbx" else 1.0
    sc = bpy.context.scene
    units = sc.unit_settings
    saved_units = (units.system, units.scale_length)
    saved_frames = (sc.frame_start, sc.frame_end, sc.frame_current)
    names = (rig.name, mesh_obj.name)
    made, action = [], None
    try:
        rig_copy, action = _copy_rig(rig, factor)
        made.append(rig_copy)
        made.append(_copy_mesh(mesh_obj, rig_copy, factor, p.max_influences))
        if action is not None:  # the take starts at time 0, as Blender writes one Action (Apply Motion: frame 1)
            shift_frames(action, -sc.frame_start)
            sc.frame_start, sc.frame_end = 0, sc.frame_end - sc.frame_start
            sc.frame_set(max(0, saved_frames[2] - saved_frames[0]))
        rig.name, mesh_obj.name = names[0] + ".shert_export", names[1] + ".shert_export"
        made[0].name, made[1].name = names
        # the FBX exporter writes UnitScaleFactor = 100 * scale_length (cm per unit)
        units.system, units.scale_length = "METRIC", 1.0 / factor
        bpy.context.view_layer.update()
        export_objects([made[0]], path, options=p.options)
    finally:
        units.system, units.scale_length = saved_units
        if action is not None:
            sc.frame_start, sc.frame_end = saved_frames[:2]
            sc.frame_set(saved_frames[2])
        remove_objects(made)
        if action is not None and action.users == 0:
            bpy.data.actions.remove(action)
        rig.name, mesh_obj.name = names
    return path
