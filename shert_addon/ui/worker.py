"""One way to run a long step from an operator: the array work in a worker thread (never
bpy) with a progress bar and Esc to cancel, then the scene work back on the main thread.
In background mode (no events, no timers) it runs synchronously.

An operator mixes in ``WorkerOperator`` and defines ``prepare(context)`` (main thread: read
the scene; return a job ``work(progress) -> payload``; raise to refuse) and
``finish(context, payload)`` (main thread: build objects; return the INFO message,
("WARNING", message), or a ``FollowUp`` when part of the work is still going on elsewhere:
the operator then waits for it, progress bar and Esc still live, and completes it). Every
main-thread step runs through ``guard.guarded``: errors are reported in one line and what a
failed step created is removed.

The modal operator only feeds timer ticks and Esc to a ``WorkerRun``, which holds the
run's state without bpy, so the phases can be driven in sequence headless (tests)."""
from __future__ import annotations

import threading
from concurrent.futures import Future, wait
from dataclasses import dataclass
from typing import Callable

import bpy

from .common import Progress
from .guard import Cancelled, GuardedOperator, Outcome, cancelled, failed, guarded


@dataclass
class FollowUp:
    """A finish that waits for work still going on elsewhere (Register's texture, made in the
    texture thread while ``finish`` built the objects): ``complete()`` (main thread) once
    ``pending`` is done; ``abandon()`` undoes what ``finish`` built (after Esc, or when
    ``complete`` fails). ``status``: what the status bar says meanwhile."""

    pending: Future | None
    complete: Callable[[], object]
    abandon: Callable[[], None]
    status: str = "finishing"

    def ready(self) -> bool:
        return self.pending is None or self.pending.done()

    def run(self):
        """``complete()``; if it fails, ``abandon()`` and raise its error."""
        try:
            return self.complete()
        except BaseException:
            self.abandon()
            raise

    def run_when_ready(self):
        """The synchronous way: wait for ``pending``, then ``run()``."""
        if self.pending is not None:
            wait([self.pending])
        return self.run()


class WorkerRun:
    """One threaded run: the job in a thread (its progress callback raises ``Cancelled`` after
    ``cancel()``), then ``finish(payload)`` on the main thread, then, when that returns a
    FollowUp, the wait for it and its ``complete()``, or its ``abandon()`` after ``cancel()``."""

    def __init__(self, job, title: str = "SHERT"):
        self.title = title
        self.fraction, self.message = 0.0, "starting"
        self.follow_up: FollowUp | None = None
        self._cancel = threading.Event()
        self._result: dict = {}
        self._thread = threading.Thread(target=self._work, args=(job,), daemon=True)
        self._thread.start()

    def _progress(self, fraction: float, message: str) -> None:  # worker thread
        if self._cancel.is_set():
            raise Cancelled()
        self.fraction, self.message = fraction, message

    def _work(self, job) -> None:  # worker thread
        try:
            self._result["payload"] = job(self._progress)
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            self._result["error"] = exc

    def cancel(self) -> None:
        self._cancel.set()

    def tick(self, finish) -> Outcome | None:
        """Main thread, on each timer tick: None while the run goes on, else how it ended.
        ``finish(payload)`` runs once, when the job is done."""
        if self.follow_up is not None:
            return self._tick_follow_up()
        if self._thread.is_alive():
            return None
        if "error" in self._result:
            return failed(self._result["error"], self.title)
        outcome = guarded(lambda: finish(self._result["payload"]), self.title)
        if not isinstance(outcome.value, FollowUp):
            return outcome
        self.follow_up, self.message = outcome.value, outcome.value.status
        return self._tick_follow_up()

    def _tick_follow_up(self) -> Outcome | None:
        if self._cancel.is_set():
            undone = guarded(self.follow_up.abandon, self.title)
            return cancelled(self.title) if undone.ok else undone
        if not self.follow_up.ready():
            return None
        return guarded(self.follow_up.run, self.title)


class WorkerOperator(GuardedOperator):
    work_title = "SHERT"
    #: set by an ``invoke`` that opens the file browser first: its ``execute`` then starts the worker
    threaded = False

    # ------------------------------------------------------------------ to override
    def prepare(self, context):  # pragma: no cover - interface
        raise NotImplementedError

    def finish(self, context, payload):  # pragma: no cover - interface
        raise NotImplementedError

    # ------------------------------------------------------------------ synchronous
    def run(self, context):
        """execute (background mode, scripts, redo): every phase in sequence, in one ``guarded``."""
        job = self.prepare(context)
        progress = Progress(context, self.work_title)
        try:
            payload = job(progress)
        finally:
            progress.end()
        out = self.finish(context, payload)
        return out.run_when_ready() if isinstance(out, FollowUp) else out

    def execute(self, context):
        if self.threaded and context.window is not None:
            self.threaded = False  # a redo of this operator runs synchronously
            return self.start_worker(context)
        return GuardedOperator.execute(self, context)

    # ------------------------------------------------------------------ threaded
    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        return self.start_worker(context)

    def start_worker(self, context):
        prepared = guarded(lambda: self.prepare(context), self.work_title)
        if not prepared.ok:
            return prepared.report(self)
        self._run = WorkerRun(prepared.value, self.work_title)
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            self._run.cancel()
        if event.type != "TIMER":
            return {"RUNNING_MODAL"}
        outcome = self._run.tick(lambda payload: self.finish(context, payload))
        if outcome is None:
            context.window_manager.progress_update(int(100 * self._run.fraction))
            context.workspace.status_text_set(f"{self.work_title}: {self._run.message} (Esc to cancel)")
            return {"RUNNING_MODAL"}
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)
        return outcome.report(self)
