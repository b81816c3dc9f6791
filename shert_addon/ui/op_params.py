"""Load / Save Body Parameters (SHERT .json, SMPL-X .npz / .pkl / .json)."""
from __future__ import annotations

import bpy
from bpy.props import StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from .common import active_body, poll_body_active
from .guard import GuardedOperator


class SHERT_OT_load_body_params(GuardedOperator, bpy.types.Operator, ImportHelper):
    """Load shape and pose onto the active body (SHERT .json or SMPL-X .npz/.pkl/.json with betas, global_orient, body_pose, transl, ...)"""

    bl_idname = "shert.load_body_params"
    bl_label = "Load Body Parameters"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT load parameters"
    filter_glob: StringProperty(default="*.json;*.npz;*.pkl", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return poll_body_active(cls, context)

    def run(self, context):
        from ..services import scene

        rig = active_body(context)
        notes = scene.load_params_file(rig, self.filepath)
        said = f" ({'; '.join(notes)})" if notes else ""
        return f"Loaded {bpy.path.basename(self.filepath)} onto {rig.name}{said}"


class SHERT_OT_save_body_params(GuardedOperator, bpy.types.Operator, ExportHelper):
    """Save the active body's shape and pose (.json; SMPL-X bodies also .npz / .pkl with SMPL-X keys)"""

    bl_idname = "shert.save_body_params"
    bl_label = "Save Body Parameters"
    work_title = "SHERT save parameters"
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json;*.npz;*.pkl", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return poll_body_active(cls, context)

    def run(self, context):
        from pathlib import Path

        from ..services import scene
        from ..services.files import guarding_open_files

        path = bpy.path.abspath(self.filepath)
        with guarding_open_files("parameters file", Path(path)):
            scene.save_params_file(active_body(context), path)
        return f"Saved {bpy.path.basename(self.filepath)}"


CLASSES = (SHERT_OT_load_body_params, SHERT_OT_save_body_params)
