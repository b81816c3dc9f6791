"""Apply Motion: key an AMASS-style SMPL-X motion (.npz) on the active result's armature; the
file is read and retargeted in the worker thread (progress, Esc cancels), the Action is
written on the main thread."""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from .common import active_body, poll_body_active
from .worker import WorkerOperator


class SHERT_OT_animate(WorkerOperator, bpy.types.Operator, ImportHelper):
    """Play an AMASS-style SMPL-X motion (.npz) on the active result's armature (a new Action; retargeted onto anny)"""

    bl_idname = "shert.animate"
    bl_label = "Apply Motion"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT motion"
    filename_ext = ".npz"
    filter_glob: StringProperty(default="*.npz", options={"HIDDEN"})
    up: EnumProperty(name="Motion up axis", default="Z",
                     items=[("Z", "Z (AMASS)", "AMASS's Z-up world"), ("Y", "Y (SMPL-X)", "SMPL-X's own Y-up world")])

    @classmethod
    def poll(cls, context):
        return poll_body_active(cls, context)

    def invoke(self, context, event):
        self.threaded = not bpy.app.background  # the file browser first, then execute starts the worker
        return ImportHelper.invoke(self, context, event)

    def prepare(self, context):
        from ..services import animation

        self._rig = active_body(context)
        self._read = animation.read_rig(self._rig)
        path, up, read = bpy.path.abspath(self.filepath), self.up, self._read
        name = bpy.path.basename(path)

        def retarget(progress):  # worker thread: no bpy
            progress(0.1, f"reading and retargeting {name}")
            return animation.retarget_motion(read, path, up)

        return retarget

    def finish(self, context, motion) -> str:
        from ..services import animation

        r = animation.key_motion(self._rig, motion, self._read.names)
        return (f"{r['action']}: {r['frames']} frames at {r['fps']:g} fps on {self._rig.name} "
                f"({r['bones_driven']} bones driven)")


CLASSES = (SHERT_OT_animate,)
