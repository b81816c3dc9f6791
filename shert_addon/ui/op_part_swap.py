"""Swap Parts: the active result receives the face and/or hands of the other selected result."""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, IntProperty

from .common import run_reported, select_only


class SHERT_OT_swap_parts(bpy.types.Operator):
    """Give the active result the face and/or hands of the other selected result (same body model), blending the seam"""

    bl_idname = "shert.swap_parts"
    bl_label = "Swap Parts"
    bl_options = {"REGISTER", "UNDO"}

    parts: EnumProperty(name="Parts", options={"ENUM_FLAG"}, default={"face"},
                        items=[("face", "Face", "the face"), ("hands", "Hands", "both hands")])
    rings: IntProperty(name="Seam rings", default=6, min=0, max=40,
                       description="vertex rings over which the seam is blended")

    def execute(self, context):
        from ..services import part_swap

        target = context.active_object
        donors = [o for o in context.selected_objects if o is not target and o.type == "MESH"]
        if target is None or len(donors) != 1:
            self.report({"ERROR"}, "Select the donor result, then Ctrl+click the result that receives the parts "
                        "(active)")
            return {"CANCELLED"}

        def swap():
            obj = part_swap.swap_parts(target, donors[0], tuple(sorted(self.parts)), self.rings)
            select_only(context, obj)
            return f"{obj.name}: {', '.join(sorted(self.parts))} of {donors[0].name} on {target.name}"

        return run_reported(self, swap)


CLASSES = (SHERT_OT_swap_parts,)
