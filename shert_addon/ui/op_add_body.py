"""Add Body: the body model as an armature with its skinned mesh."""
from __future__ import annotations

import time

import bpy

from .common import poll_smplx_folder, select_only, smplx_folder
from .guard import GuardedOperator


class SHERT_OT_add_body(GuardedOperator, bpy.types.Operator):
    """Add the body model (embedded default or your SMPL-X) as an armature with a skinned mesh"""

    bl_idname = "shert.add_body"
    bl_label = "Add Body"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT add body"

    @classmethod
    def poll(cls, context):
        return poll_smplx_folder(cls, context.scene.shert.body_model)

    def run(self, context):
        from ..services import scene

        settings = context.scene.shert
        kind = settings.body_model.lower()
        start = time.perf_counter()
        if context.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        rig = scene.add_body(kind, smplx_folder() if kind == "smplx" else "", settings.gender, context.collection)
        select_only(context, rig)
        return f"Added {rig.name} in {time.perf_counter() - start:.1f} s"


CLASSES = (SHERT_OT_add_body,)
