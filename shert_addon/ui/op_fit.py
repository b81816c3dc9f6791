"""Fit Body to Scan: automatic fitting in a worker thread (pure torch, no bpy) while the
UI stays responsive; Esc cancels. In background mode it runs synchronously."""
from __future__ import annotations

import threading

import bpy

from .common import Progress, active_body, select_only, smplx_folder


class FitCancelled(Exception):
    pass


class SHERT_OT_fit_body(bpy.types.Operator):
    """Fit the body model to the selected scan (shape, pose, orientation, units); the fitted body appears posed on the scan. Empties named after bones pin those joints"""

    bl_idname = "shert.fit_body"
    bl_label = "Fit Body to Scan"
    bl_options = {"REGISTER", "UNDO"}

    def _inputs(self, context):
        rig = active_body(context)
        scans = [o for o in context.selected_objects if o.type == "MESH" and (rig is None or o.parent is not rig)]
        if len(scans) != 1:
            self.report({"ERROR"}, "Select exactly one scan mesh (and optionally the body armature to fit)")
            return None
        try:
            import torch  # noqa: F401
        except ImportError:
            self.report({"ERROR"}, "Fitting needs PyTorch in Blender's Python: see the README (one-step install)")
            return None
        settings = context.scene.shert
        kind = settings.body_model.lower() if rig is None else str(rig["shert_body_model"])
        folder = smplx_folder() if kind == "smplx" else ""
        if kind == "smplx" and not folder and rig is None:
            self.report({"ERROR"}, "Set the SMPL-X folder in the add-on preferences first")
            return None
        return scans[0], rig, kind, folder, settings.gender

    @staticmethod
    def _landmarks(context, kind, folder, gender) -> dict | None:
        """Empties named after the body's bones pin those joints (world positions)."""
        from .. import bodies

        names = set(bodies.get_body(kind, folder, gender).bone_names)
        marks = {o.name: tuple(o.matrix_world.translation) for o in context.scene.objects
                 if o.type == "EMPTY" and o.name in names}
        return marks or None

    def _finish(self, context, scan, fit_call):
        from ..blender.result import remove_objects

        before = set(bpy.data.objects)
        try:
            rig, fit = fit_call()
        except (ValueError, OSError) as exc:
            remove_objects([o for o in bpy.data.objects if o not in before])
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        select_only(context, rig)
        scan.select_set(True)  # scan + active body: ready for Register
        level = {"WARNING"} if fit.warnings else {"INFO"}
        self.report(level, f"Fitted {rig.name} to {scan.name}: score {fit.score:.2f}"
                    + (f" ({'; '.join(fit.warnings)})" if fit.warnings else "") + " - now Register")
        return {"FINISHED"}

    def execute(self, context):
        from .. import scene_ops

        inputs = self._inputs(context)
        if inputs is None:
            return {"CANCELLED"}
        scan, rig, kind, folder, gender = inputs
        progress = Progress(context, "SHERT fit")
        try:
            landmarks = self._landmarks(context, kind, folder, gender)
            return self._finish(context, scan, lambda: scene_ops.fit_objects(
                scan, rig, kind, folder, gender, landmarks=landmarks, progress=progress,
                collection=context.collection))
        finally:
            progress.end()

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        inputs = self._inputs(context)
        if inputs is None:
            return {"CANCELLED"}
        self._inputs_cached = inputs
        scan = inputs[0]
        from ..blender.mesh import mesh_arrays

        self._data = mesh_arrays(scan, world=True)
        self._marks = self._landmarks(context, *inputs[2:])
        self._cancel = threading.Event()
        self._state = {"fraction": 0.0, "message": "starting"}
        self._thread = threading.Thread(target=self._work, daemon=True)
        self._thread.start()
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _work(self):
        """Worker thread: numpy/torch only, never bpy."""
        from .. import bodies
        from ..core.fitting import fit_body

        scan, rig, kind, folder, gender = self._inputs_cached

        def progress(fraction, message):
            if self._cancel.is_set():
                raise FitCancelled()
            self._state.update(fraction=fraction, message=message)

        try:
            body = bodies.get_body(kind, folder, gender)
            self._state["result"] = fit_body(self._data["vertices"], self._data["faces"], body,
                                             landmarks=self._marks, progress=progress)
        except BaseException as exc:  # noqa: BLE001 - handed back to the main thread
            self._state["error"] = exc

    def modal(self, context, event):
        wm = context.window_manager
        if event.type == "ESC":
            self._cancel.set()
        if event.type != "TIMER":
            return {"RUNNING_MODAL"}
        wm.progress_update(int(100 * self._state["fraction"]))
        context.workspace.status_text_set(f"SHERT fit: {self._state['message']} (Esc to cancel)")
        if self._thread.is_alive():
            return {"RUNNING_MODAL"}
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)
        error = self._state.get("error")
        if isinstance(error, FitCancelled):
            self.report({"INFO"}, "Fitting cancelled")
            return {"CANCELLED"}
        if error is not None:
            self.report({"ERROR"}, str(error) if isinstance(error, (ValueError, OSError))
                        else f"Fitting failed: {error.__class__.__name__}: {error}")
            return {"CANCELLED"}
        from .. import scene_ops

        fit = self._state["result"]
        scan, rig, kind, folder, gender = self._inputs_cached
        return self._finish(context, scan, lambda: (
            scene_ops.place_fitted_body(fit, rig, kind, folder, gender, context.collection), fit))


CLASSES = (SHERT_OT_fit_body,)
