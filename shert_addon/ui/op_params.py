"""Load / Save Body Parameters (SHERT .json, SMPL-X .npz / .pkl / .json)."""
from __future__ import annotations

import bpy
from bpy.props import StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from .common import require_body, run_reported


class SHERT_OT_load_body_params(bpy.types.Operator, ImportHelper):
    """Load shape and pose onto the active body (SHERT .json or SMPL-X .npz/.pkl/.json with betas, global_orient, body_pose, transl, ...)"""

    bl_idname = "shert.load_body_params"
    bl_label = "Load Body Parameters"
    bl_options = {"REGISTER", "UNDO"}
    filter_glob: StringProperty(default="*.json;*.npz;*.pkl", options={"HIDDEN"})

    def execute(self, context):
        from ..services import scene

        rig = require_body(self, context)
        if rig is None:
            return {"CANCELLED"}

        def load():
            notes = scene.load_params_file(rig, self.filepath)
            said = f" ({'; '.join(notes)})" if notes else ""
            return f"Loaded {bpy.path.basename(self.filepath)} onto {rig.name}{said}"

        return run_reported(self, load)


class SHERT_OT_save_body_params(bpy.types.Operator, ExportHelper):
    """Save the active body's shape and pose (.json; SMPL-X bodies also .npz / .pkl with SMPL-X keys)"""

    bl_idname = "shert.save_body_params"
    bl_label = "Save Body Parameters"
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json;*.npz;*.pkl", options={"HIDDEN"})

    def execute(self, context):
        from ..services import scene

        rig = require_body(self, context)
        if rig is None:
            return {"CANCELLED"}

        def save():
            from pathlib import Path

            from ..services.files import guarding_open_files

            with guarding_open_files("parameters file", Path(bpy.path.abspath(self.filepath))):
                scene.save_params_file(rig, bpy.path.abspath(self.filepath))
            return f"Saved {bpy.path.basename(self.filepath)}"

        return run_reported(self, save)


CLASSES = (SHERT_OT_load_body_params, SHERT_OT_save_body_params)
