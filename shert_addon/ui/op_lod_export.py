"""Levels of detail and export of a registered result."""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from .common import active_result, poll_result_active, refuse
from .guard import GuardedOperator


class SHERT_OT_make_lods(GuardedOperator, bpy.types.Operator):
    """Make the base-resolution and once-subdivided versions of the active result (same rig and UVs)"""

    bl_idname = "shert.make_lods"
    bl_label = "Make Levels of Detail"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT levels of detail"

    @classmethod
    def poll(cls, context):
        return poll_result_active(cls, context)

    def run(self, context):
        from ..services import scene

        made = scene.make_lods(active_result(context))
        return "Made " + ", ".join(f"{o.name} ({len(o.data.vertices)} vertices)" for o in made)


# the presets of blender.export_presets (tests/test_export_presets.py checks they match)
PRESET_ITEMS = [("NONE", "None", "The chosen format with Blender's exporter defaults, the whole rig"),
                ("unreal", "Unreal Engine", "FBX, centimetres, Z up, every node at scale 1, 8 weights per vertex"),
                ("unity", "Unity", "FBX, metres, Y up, 4 weights per vertex"),
                ("fbx-generic", "Generic FBX", "FBX, metres, Y up, 8 weights per vertex"),
                ("gltf-web", "glTF for the web", "GLB, metres, Y up, 4 weights per vertex, morph targets")]


class SHERT_OT_export_result(GuardedOperator, bpy.types.Operator, ExportHelper):
    """Export the active result with its rig and texture (FBX or glTF binary), optionally with a game-engine preset"""

    bl_idname = "shert.export_result"
    bl_label = "Export Result"
    work_title = "SHERT export"
    filename_ext = ".glb"
    filter_glob: StringProperty(default="*.glb;*.fbx", options={"HIDDEN"})
    file_format: EnumProperty(name="Format", items=[("GLB", "glTF binary (.glb)", ""), ("FBX", "FBX (.fbx)", "")],
                              default="GLB")
    preset: EnumProperty(name="Preset", items=PRESET_ITEMS, default="NONE",
                         description="Units, axes and weights per vertex for an engine (sets the format)")

    @classmethod
    def poll(cls, context):
        return poll_result_active(cls, context)

    def run(self, context):
        from pathlib import Path

        from ..services import scene
        from ..services.files import guarding_open_files

        preset = None if self.preset == "NONE" else self.preset
        fbx = self.file_format == "FBX" if preset is None else preset != "gltf-web"
        path = Path(bpy.path.abspath(self.filepath)).with_suffix(".fbx" if fbx else ".glb")
        with guarding_open_files("export file", path):  # never over the open .blend or a file it links
            scene.export_result(active_result(context), path, preset)
        return f"Exported {path.name}" + (f" for {preset}" if preset else "")


class SHERT_OT_bake_pose_correctives(GuardedOperator, bpy.types.Operator):
    """Add SMPL-X's pose correctives of the armature's current pose to the active SMPL-X result as a shape key (value 1); the armature alone poses it as before"""

    bl_idname = "shert.bake_pose_correctives"
    bl_label = "Bake Pose Correctives"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT pose correctives"

    @classmethod
    def poll(cls, context):
        if not poll_result_active(cls, context):
            return False
        kind = active_result(context).parent.get("shert_body_model")
        return kind == "smplx" or refuse(cls, f"Only SMPL-X results have pose correctives (this result's body is "
                                              f"{kind}): make an SMPL-X result active")

    def run(self, context):
        from ..services import shape_keys

        return shape_keys.bake_pose_correctives(active_result(context)).capitalize()


CLASSES = (SHERT_OT_make_lods, SHERT_OT_export_result, SHERT_OT_bake_pose_correctives)
