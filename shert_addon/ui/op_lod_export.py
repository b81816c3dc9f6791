"""Levels of detail and export of a registered result."""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper


def _result(context):
    obj = context.active_object
    return obj if obj is not None and obj.get("shert_result") else None


class SHERT_OT_make_lods(bpy.types.Operator):
    """Make the base-resolution and once-subdivided versions of the active result (same rig and UVs)"""

    bl_idname = "shert.make_lods"
    bl_label = "Make Levels of Detail"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from .. import scene_ops

        obj = _result(context)
        if obj is None:
            self.report({"ERROR"}, "Make a registered SHERT result active first")
            return {"CANCELLED"}
        try:
            made = scene_ops.make_lods(obj)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, "Made " + ", ".join(f"{o.name} ({len(o.data.vertices)} vertices)" for o in made))
        return {"FINISHED"}


class SHERT_OT_export_result(bpy.types.Operator, ExportHelper):
    """Export the active result with its rig and texture (FBX or glTF binary)"""

    bl_idname = "shert.export_result"
    bl_label = "Export Result"
    filename_ext = ".glb"
    filter_glob: StringProperty(default="*.glb;*.fbx", options={"HIDDEN"})
    file_format: EnumProperty(name="Format", items=[("GLB", "glTF binary (.glb)", ""), ("FBX", "FBX (.fbx)", "")],
                              default="GLB")

    def execute(self, context):
        from pathlib import Path

        from ..blender.io import export_objects

        obj = _result(context)
        if obj is None or obj.parent is None:
            self.report({"ERROR"}, "Make a registered SHERT result active first")
            return {"CANCELLED"}
        path = Path(bpy.path.abspath(self.filepath)).with_suffix(".fbx" if self.file_format == "FBX" else ".glb")
        try:
            export_objects([obj.parent, obj], path)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Exported {path.name}")
        return {"FINISHED"}


CLASSES = (SHERT_OT_make_lods, SHERT_OT_export_result)
