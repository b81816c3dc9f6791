"""Levels of detail and export of a registered result."""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from .common import run_reported


def _result(operator, context):
    """The active registered result (bound to its armature), or None after reporting."""
    obj = context.active_object
    if obj is None or not obj.get("shert_result") or obj.parent is None:
        operator.report({"ERROR"}, "Make a registered SHERT result active first")
        return None
    return obj


class SHERT_OT_make_lods(bpy.types.Operator):
    """Make the base-resolution and once-subdivided versions of the active result (same rig and UVs)"""

    bl_idname = "shert.make_lods"
    bl_label = "Make Levels of Detail"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from ..services import scene

        obj = _result(self, context)
        if obj is None:
            return {"CANCELLED"}

        def make():
            made = scene.make_lods(obj)
            return "Made " + ", ".join(f"{o.name} ({len(o.data.vertices)} vertices)" for o in made)

        return run_reported(self, make)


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

        from ..services import scene

        obj = _result(self, context)
        if obj is None:
            return {"CANCELLED"}
        path = Path(bpy.path.abspath(self.filepath)).with_suffix(".fbx" if self.file_format == "FBX" else ".glb")

        def export():
            scene.export_result(obj, path)
            return f"Exported {path.name}"

        return run_reported(self, export)


CLASSES = (SHERT_OT_make_lods, SHERT_OT_export_result)
