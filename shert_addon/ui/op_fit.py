"""Fit Body to Scan: automatic fitting in a worker thread (numpy, no bpy) while the
UI stays responsive; Esc cancels. In background mode it runs synchronously."""
from __future__ import annotations

import bpy

from .common import active_body, poll_body_active, poll_one_scan, poll_smplx_folder, select_only, selected_scans, \
    smplx_folder
from .worker import WorkerOperator


class SHERT_OT_fit_body(WorkerOperator, bpy.types.Operator):
    """Fit the body model to the selected scan (shape, pose, orientation, units); the fitted body appears posed on the scan. Empties named after bones pin those joints"""

    bl_idname = "shert.fit_body"
    bl_label = "Fit Body to Scan"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT fit"

    @classmethod
    def poll(cls, context):
        if not poll_one_scan(cls, context):
            return False
        return active_body(context) is not None or poll_smplx_folder(cls, context.scene.shert.body_model)

    def prepare(self, context):
        from ..services import bodies, fitting, scene

        rig = active_body(context)
        (scan,) = selected_scans(context, rig)
        props = context.scene.shert
        kind = props.body_model.lower() if rig is None else str(rig["shert_body_model"])
        folder = smplx_folder() if kind == "smplx" else ""
        body = bodies.body_of_rig(rig) if rig is not None else bodies.get_body(kind, folder, props.gender)
        self._scan, self._rig, self._kind, self._folder, self._gender = scan, rig, kind, folder, props.gender
        data = scene.fit_scan_arrays_of(scan)
        self._excluded = int(data.get("excluded_faces", 0))  # painted out ("SHERT exclude"): said when done
        names = set(body.bone_names)  # empties named after the body's bones pin those joints (world positions)
        landmarks = {o.name: tuple(o.matrix_world.translation) for o in context.scene.objects
                     if o.type == "EMPTY" and o.name in names} or None
        name = repr(scan.name)
        return lambda progress: fitting.fit_scan_arrays(data["vertices"], data["faces"], body, landmarks=landmarks,
                                                        progress=progress, name=name)

    def finish(self, context, fit):
        from ..services import scene

        rig = scene.place_fitted_body(fit, self._rig, self._kind, self._folder, self._gender, context.collection)
        select_only(context, rig)
        self._scan.select_set(True)  # scan + active body: ready for Register
        message = (f"Fitted {rig.name} to {self._scan.name}: score {fit.score:.2f}"
                   + (f", {self._excluded} scan faces left out (SHERT exclude)" if self._excluded else "")
                   + (f" ({'; '.join(fit.warnings)})" if fit.warnings else "") + " - now Register")
        return ("WARNING", message) if fit.warnings else message


class SHERT_OT_refit_body(WorkerOperator, bpy.types.Operator):
    """Fit the active body again from its current pose and shape, pinned by the landmark empties: the ones you moved (or added) weigh most"""

    bl_idname = "shert.refit_body"
    bl_label = "Refit"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT refit"

    @classmethod
    def poll(cls, context):
        return poll_body_active(cls, context) and poll_one_scan(cls, context)

    def prepare(self, context):
        from ..services import bodies, fitting, scene

        rig = active_body(context)
        (scan_obj,) = selected_scans(context, rig)
        body = bodies.body_of_rig(rig)
        scan = scene.scan_in_rig_space(scan_obj, rig)
        start = scene.rig_params(rig)
        points, weights, self._edited = scene.refit_landmarks(rig, context.scene.objects)
        self._rig, self._scan, self._n = rig, scan_obj, len(points)
        return lambda progress: fitting.refit_scan_arrays(scan.vertices, scan.faces, body, start, points or None,
                                                          weights, progress)

    def finish(self, context, fit):
        from ..services import scene

        scene.apply_refit(self._rig, fit)
        select_only(context, self._rig)
        self._scan.select_set(True)
        edited = ", ".join(self._edited) or "none"
        message = (f"Refitted {self._rig.name}: score {fit.score:.2f}, {self._n} landmarks (edited: {edited})"
                   + (f" ({'; '.join(fit.warnings)})" if fit.warnings else ""))
        return ("WARNING", message) if fit.warnings else message


CLASSES = (SHERT_OT_fit_body, SHERT_OT_refit_body)
