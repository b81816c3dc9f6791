"""Animate: key an AMASS-style SMPL-X motion (.npz) on the active result's armature."""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from .common import active_body, run_reported


class SHERT_OT_animate(bpy.types.Operator, ImportHelper):
    """Play an AMASS-style SMPL-X motion (.npz) on the active result's armature (a new Action; retargeted onto anny)"""

    bl_idname = "shert.animate"
    bl_label = "Apply Motion"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".npz"
    filter_glob: StringProperty(default="*.npz", options={"HIDDEN"})
    up: EnumProperty(name="Motion up axis", default="Z",
                     items=[("Z", "Z (AMASS)", "AMASS's Z-up world"), ("Y", "Y (SMPL-X)", "SMPL-X's own Y-up world")])

    def execute(self, context):
        from ..services import animation

        rig = active_body(context)
        if rig is None:
            self.report({"ERROR"}, "Make a registered result (or its body armature) active first")
            return {"CANCELLED"}

        def animate():
            r = animation.animate_rig(rig, bpy.path.abspath(self.filepath), self.up)
            return (f"{r['action']}: {r['frames']} frames at {r['fps']:g} fps on {rig.name} "
                    f"({r['bones_driven']} bones driven)")

        return run_reported(self, animate)


CLASSES = (SHERT_OT_animate,)
