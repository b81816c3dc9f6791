"""Add Body: the body model as an armature with its skinned mesh."""
from __future__ import annotations

import bpy

from .common import Progress, select_only, smplx_folder


class SHERT_OT_add_body(bpy.types.Operator):
    """Add the body model (embedded default or your SMPL-X) as an armature with a skinned mesh"""

    bl_idname = "shert.add_body"
    bl_label = "Add Body"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from ..services import scene

        settings = context.scene.shert
        kind = settings.body_model.lower()
        folder = smplx_folder() if kind == "smplx" else ""
        if kind == "smplx" and not folder:
            self.report({"ERROR"}, "Set the SMPL-X folder in Edit > Preferences > Add-ons > SHERT first "
                        "(your own SMPLX_NEUTRAL.npz; it is never bundled)")
            return {"CANCELLED"}
        progress = Progress(context, "SHERT add body")
        try:
            if context.mode != "OBJECT":
                bpy.ops.object.mode_set(mode="OBJECT")
            rig = scene.add_body(kind, folder, settings.gender, context.collection)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        finally:
            elapsed = progress.end()
        select_only(context, rig)
        self.report({"INFO"}, f"Added {rig.name} in {elapsed:.1f} s")
        return {"FINISHED"}


CLASSES = (SHERT_OT_add_body,)
