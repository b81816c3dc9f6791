"""Register: SNS, culling, completion and texture of the selected scan onto the active body,
in a worker thread (Esc cancels); the result object is built when it is done."""
from __future__ import annotations

import time

import bpy

from .common import active_body, select_only, selected_scans
from .worker import WorkerOperator


def _scan_of(context, rig):
    scans = selected_scans(context, rig)
    return scans[0] if len(scans) == 1 else None


class SHERT_OT_register_scan(WorkerOperator, bpy.types.Operator):
    """Register the selected scan mesh to the active body: a new rigged, UV-mapped mesh in the body's topology"""

    bl_idname = "shert.register_scan"
    bl_label = "Register to Body"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT register"

    @classmethod
    def description(cls, context, properties):
        return cls.__doc__

    def prepare(self, context):
        from ..services import bodies, registration, scene

        rig = active_body(context)
        if rig is None:
            self.report({"ERROR"}, "Make a SHERT body armature active (Add Body), and select the scan too")
            return None
        scan_obj = _scan_of(context, rig)
        if scan_obj is None:
            self.report({"ERROR"}, "Select exactly one scan mesh besides the body (Ctrl+click the body last)")
            return None
        if context.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        props = context.scene.shert
        if not props.pack_texture and not bpy.data.filepath:
            self.report({"ERROR"}, "Save the .blend first (the texture is saved beside it), or enable Pack texture")
            return None
        self._start = time.perf_counter()
        self._rig, self._scan_name = rig, scan_obj.name
        self._settings = props.registration_settings()
        self._texture = scene.TextureOptions(int(props.texture), props.pack_texture,
                                             bpy.path.abspath("//") or None)
        body = bodies.body_of_rig(rig)
        scan = scene.scan_in_rig_space(scan_obj, rig)
        self._excluded = scan.excluded_faces  # painted out ("SHERT exclude"): said when done
        st, params, settings = bodies.get_subtemplate(body), scene.rig_params(rig), self._settings
        resolution = self._texture.resolution
        # run synchronously, the texture is made in a background thread while ``finish`` builds the
        # objects; in the worker thread it is made before ``finish``, which would otherwise wait for it
        # on the main thread without a progress bar or Esc
        overlap = self.synchronous
        return lambda progress: registration.register_scan(scan, st, params, settings, resolution, progress,
                                                           texture_async=overlap)

    def finish(self, context, registered) -> str:
        from ..services import scene
        from ..services.files import guarding_open_files

        result = registered.result
        refined = any(r.get("kept") for r in result.refit)  # the armature takes the refined pose (make_result_object)
        with guarding_open_files():  # a texture PNG saved beside the .blend never replaces a file it uses
            obj = scene.make_result_object(registered, self._rig, self._scan_name, context.collection,
                                           self._texture, self._settings)
        select_only(context, obj)
        note = "; body pose refined by the refit" if refined else ""
        note += "; fit-SNS rounds skipped: the scan already covers 90% of the body" \
            if any("coverage" in r for r in result.refit) else ""
        note += f"; {self._excluded} scan faces left out (SHERT exclude)" if self._excluded else ""
        return (f"Registered {self._scan_name} -> {obj.name} in {time.perf_counter() - self._start:.1f} s "
                f"(holes {100 * result.hole_fraction:.1f}% completed{note})")


CLASSES = (SHERT_OT_register_scan,)
