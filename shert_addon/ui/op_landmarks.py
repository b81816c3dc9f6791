"""Show Landmarks: the fit's detected landmarks as empties named after bones (move one and
fit again to pin that joint)."""
from __future__ import annotations

import bpy

from .common import require_body, run_reported


class SHERT_OT_show_landmarks(bpy.types.Operator):
    """Show the landmarks the fit detected on the scan as empties named after bones; move one and Fit Body to Scan again to pin that joint"""

    bl_idname = "shert.show_landmarks"
    bl_label = "Show Landmarks"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        from .common import active_body

        rig = active_body(context)
        if rig is None or not rig.get("shert_landmarks"):
            cls.poll_message_set("Fit a body first (with the keypoint detector installed)")
            return False
        return True

    def execute(self, context):
        from ..services import scene

        rig = require_body(self, context)
        if rig is None:
            return {"CANCELLED"}

        def show():
            made, kept = scene.landmark_empties(rig, context.collection)
            return f"{len(made)} landmark empties" + (f" ({kept} existing kept as they are)" if kept else "")

        return run_reported(self, show)


CLASSES = (SHERT_OT_show_landmarks,)
