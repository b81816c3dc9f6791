"""Show Landmarks: the fit's detected landmarks as empties named after bones (move one and
fit again to pin that joint)."""
from __future__ import annotations

import bpy

from .common import active_body, poll_body_active, refuse
from .guard import GuardedOperator


class SHERT_OT_show_landmarks(GuardedOperator, bpy.types.Operator):
    """Show the landmarks the fit detected on the scan as empties named after bones; move one and Fit Body to Scan again to pin that joint"""

    bl_idname = "shert.show_landmarks"
    bl_label = "Show Landmarks"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT landmarks"

    @classmethod
    def poll(cls, context):
        if not poll_body_active(cls, context):
            return False
        return bool(active_body(context).get("shert_landmarks")) or refuse(
            cls, "Fit a body first (with the keypoint detector installed): no landmarks were detected on this one")

    def run(self, context):
        from ..services import scene

        made, kept = scene.landmark_empties(active_body(context), context.collection)
        return f"{len(made)} landmark empties" + (f" ({kept} existing kept as they are)" if kept else "")


CLASSES = (SHERT_OT_show_landmarks,)
