"""One way to run a long step from an operator: the array work in a worker thread (never
bpy) with a progress bar and Esc to cancel, then the scene work back on the main thread.
In background mode (no events, no timers) it runs synchronously.

An operator mixes in ``WorkerOperator`` and defines ``prepare(context)`` (main thread:
read the scene; return a job ``work(progress) -> payload`` or None after reporting) and
``finish(context, payload)`` (main thread: build objects; return the INFO message, or
("WARNING", message)). ``self.synchronous`` tells ``prepare`` whether the job will run on the
main thread right before ``finish`` (execute: background mode, scripts, redo) or in the worker
thread (invoke): only then may the job leave work running for ``finish`` to wait for.
Errors are reported in one line; whatever a failed ``finish`` created is removed.
"""
from __future__ import annotations

import threading
import traceback

import bpy

from .common import Progress, report_error, snapshot_objects, remove_new_objects


class Cancelled(Exception):
    """Raised in the worker thread by the progress callback after Esc."""


class WorkerOperator:
    work_title = "SHERT"
    synchronous = True  # set before each prepare: see the module doc

    # ------------------------------------------------------------------ to override
    def prepare(self, context):  # pragma: no cover - interface
        raise NotImplementedError

    def finish(self, context, payload) -> str:  # pragma: no cover - interface
        raise NotImplementedError

    # ------------------------------------------------------------------ synchronous
    def execute(self, context):
        self.synchronous = True
        job = self._prepare_reported(context)
        if job is None:
            return {"CANCELLED"}
        progress = Progress(context, self.work_title)
        try:
            payload = job(progress)
        except Exception as exc:  # noqa: BLE001 - reported, never raised into Blender
            return report_error(self, exc, self.work_title)
        finally:
            progress.end()
        return self._finish_reported(context, payload)

    # ------------------------------------------------------------------ threaded
    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        self.synchronous = False
        job = self._prepare_reported(context)
        if job is None:
            return {"CANCELLED"}
        self._cancel = threading.Event()
        self._state = {"fraction": 0.0, "message": "starting"}

        def progress(fraction, message):
            if self._cancel.is_set():
                raise Cancelled()
            self._state.update(fraction=fraction, message=message)

        def work():
            try:
                self._state["payload"] = job(progress)
            except BaseException as exc:  # noqa: BLE001 - handed back to the main thread
                self._state["error"] = exc
                self._state["trace"] = traceback.format_exc()

        self._thread = threading.Thread(target=work, daemon=True)
        self._thread.start()
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            self._cancel.set()
        if event.type != "TIMER":
            return {"RUNNING_MODAL"}
        wm = context.window_manager
        wm.progress_update(int(100 * self._state["fraction"]))
        context.workspace.status_text_set(f"{self.work_title}: {self._state['message']} (Esc to cancel)")
        if self._thread.is_alive():
            return {"RUNNING_MODAL"}
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)
        error = self._state.get("error")
        if isinstance(error, Cancelled):
            self.report({"INFO"}, f"{self.work_title} cancelled")
            return {"CANCELLED"}
        if error is not None:
            if not isinstance(error, (ValueError, OSError)):
                print(self._state.get("trace", ""))
            return report_error(self, error, self.work_title)
        return self._finish_reported(context, self._state["payload"])

    # ------------------------------------------------------------------ shared
    def _prepare_reported(self, context):
        try:
            return self.prepare(context)
        except Exception as exc:  # noqa: BLE001
            report_error(self, exc, self.work_title)
            return None

    def _finish_reported(self, context, payload):
        before = snapshot_objects()
        try:
            message = self.finish(context, payload)
        except Exception as exc:  # noqa: BLE001
            remove_new_objects(before)
            return report_error(self, exc, self.work_title)
        level, message = message if isinstance(message, tuple) else ("INFO", message)
        self.report({level}, message)
        return {"FINISHED"}
