"""Swap Parts: the active result receives the face and/or hands of the other selected result
(the blend in the worker thread: progress, Esc cancels; the new object on the main thread)."""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, IntProperty

from .common import active_result, poll_result_active, refuse, select_only
from .worker import WorkerOperator

DONOR_AND_TARGET = ("Select the donor result, then Ctrl+click the result that receives the parts (active): two "
                    "registered SHERT results")


def _donors(context, target) -> list:
    return [o for o in context.selected_objects if o is not target and o.type == "MESH"]


class SHERT_OT_swap_parts(WorkerOperator, bpy.types.Operator):
    """Give the active result the face and/or hands of the other selected result (same body model), blending the seam"""

    bl_idname = "shert.swap_parts"
    bl_label = "Swap Parts"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT swap parts"

    parts: EnumProperty(name="Parts", options={"ENUM_FLAG"}, default={"face"},
                        items=[("face", "Face", "the face"), ("hands", "Hands", "both hands")])
    rings: IntProperty(name="Seam rings", default=6, min=0, max=40,
                       description="vertex rings over which the seam is blended")

    @classmethod
    def poll(cls, context):
        if not poll_result_active(cls, context):
            return False
        donors = _donors(context, context.active_object)
        if len(donors) == 1 and donors[0].get("shert_result") and donors[0].parent is not None:
            return True
        return refuse(cls, DONOR_AND_TARGET)

    def prepare(self, context):
        from ..services import part_swap

        self._target = active_result(context)
        (self._donor,) = _donors(context, self._target)
        self._inputs = inputs = part_swap.read_swap(self._target, self._donor, tuple(sorted(self.parts)), self.rings)

        def blend(progress):  # worker thread: no bpy
            progress(0.1, "blending the parts and the seam")
            return part_swap.swap_arrays(inputs)

        return blend

    def finish(self, context, swapped) -> str:
        from ..services import part_swap

        obj = part_swap.write_swap(self._target, self._inputs, *swapped)
        select_only(context, obj)
        return f"{obj.name}: {', '.join(self._inputs.parts)} of {self._donor.name} on {self._target.name}"


CLASSES = (SHERT_OT_swap_parts,)
