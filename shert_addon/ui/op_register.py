"""Register: SNS, culling, completion and texture of the selected scan onto the active body.
Clicked in the interface it runs in two phases, the progress bar and Esc live throughout:
the registration in a worker thread, then the result object is built on the main thread
while the texture is still being made (in the texture thread), then the texture is put on it.
Esc while the texture is being made leaves the scene as before the click. Run synchronously
(background mode, scripts) the same phases run in sequence."""
from __future__ import annotations

import time
from dataclasses import dataclass

import bpy

from .common import active_body, poll_body_active, poll_one_scan, poll_texture_destination, select_only, \
    selected_scans
from .worker import FollowUp, WorkerOperator


@dataclass
class RegisterClick:
    """One click's phases as plain functions (``read_click``, then ``job`` in the worker, then
    ``build`` and the FollowUp it returns): the operator's modal glue calls them, a test can
    call them in sequence headless."""

    rig: object
    scan_name: str
    settings: object
    texture: object  # services.scene.TextureOptions
    excluded: int
    start: float

    def build(self, context, registered) -> FollowUp:
        """Phase 1 (main thread): the result object, bound to the rig, not yet textured; the
        FollowUp textures it once the texture is made, or undoes it (Esc, failure)."""
        from ..services import scene

        build = scene.build_result_object(registered, self.rig, self.scan_name, context.collection, self.settings)
        select_only(context, build.obj)

        def abandon():
            registered.discard()
            scene.undo_result_object(build)

        return FollowUp(registered.pending, lambda: self.put_texture(build, registered), abandon,
                        status="making the texture (the result is built)")

    def put_texture(self, build, registered) -> str:
        """Phase 2 (main thread): the texture on the result; returns the success message."""
        from ..services import scene
        from ..services.files import guarding_open_files

        with guarding_open_files():  # a texture PNG saved beside the .blend never replaces a file it uses
            obj = scene.texture_result_object(build, registered, self.texture)
        return self.message(registered.result, obj)

    def message(self, result, obj) -> str:
        note = "; body pose refined by the refit" if any(r.get("kept") for r in result.refit) else ""
        note += "; fit-SNS rounds skipped: the scan already covers 90% of the body and the refit barely moves it" \
            if any("coverage" in r for r in result.refit) else ""
        note += f"; {self.excluded} scan faces left out (SHERT exclude)" if self.excluded else ""
        return (f"Registered {self.scan_name} -> {obj.name} in {time.perf_counter() - self.start:.1f} s "
                f"(holes {100 * result.hole_fraction:.1f}% completed{note})")


def read_click(context):
    """Main thread: what a click registers (the scan selected, the body active, the panel's
    settings). Returns (RegisterClick, job): ``job(progress)`` registers in the worker and
    returns as soon as the registration is done, the texture still being made."""
    from ..services import bodies, registration, scene

    start = time.perf_counter()
    rig = active_body(context)
    (scan_obj,) = selected_scans(context, rig)
    if context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    props = context.scene.shert
    texture = scene.TextureOptions(int(props.texture), props.pack_texture, bpy.path.abspath("//") or None)
    scan = scene.scan_in_rig_space(scan_obj, rig)
    click = RegisterClick(rig, scan_obj.name, props.registration_settings(), texture, scan.excluded_faces, start)
    st, params, settings = bodies.get_subtemplate(bodies.body_of_rig(rig)), scene.rig_params(rig), click.settings
    return click, lambda progress: registration.register_scan(scan, st, params, settings, texture.resolution,
                                                              progress, texture_async=True)


class SHERT_OT_register_scan(WorkerOperator, bpy.types.Operator):
    """Register the selected scan mesh to the active body: a new rigged, UV-mapped mesh in the body's topology"""

    bl_idname = "shert.register_scan"
    bl_label = "Register to Body"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT register"

    @classmethod
    def description(cls, context, properties):
        return cls.__doc__

    @classmethod
    def poll(cls, context):
        return poll_body_active(cls, context) and poll_one_scan(cls, context) and \
            poll_texture_destination(cls, context)

    def prepare(self, context):
        self._click, job = read_click(context)
        return job

    def finish(self, context, registered) -> FollowUp:
        return self._click.build(context, registered)


CLASSES = (SHERT_OT_register_scan,)
