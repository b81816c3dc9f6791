"""The one error and rollback wrapper of every operator: ``guarded(work)`` snapshots what
exists in bpy.data (objects, meshes, armatures, materials, images, actions, collections,
...), runs the operator's work, and on failure removes what the work created, then reports
the error in one line: our errors (ValueError / OSError, one-line messages) as they are,
anything else as "<title> failed: <type>: <message>" with its traceback on the console.
Under the test flag (``RAISE_ERRORS``, or ``SHERT_RAISE_ERRORS=1``) the error is raised again
after the rollback instead of only being reported.

Operators mix in ``GuardedOperator`` and define ``run(context)`` (returns the INFO message,
or ("WARNING", message); raises to refuse); the worker operators (``worker.py``) run each of
their main-thread steps through ``guarded`` too."""
from __future__ import annotations

import os
import traceback
from dataclasses import dataclass

#: re-raise errors after the rollback (tests set it; so does SHERT_RAISE_ERRORS=1)
RAISE_ERRORS = False


class Cancelled(Exception):
    """The user pressed Esc (raised in a worker thread by its progress callback)."""


@dataclass
class Outcome:
    """How an operator's step ended: its return status, the report (level, message) and, for a
    step that succeeded without a message, what it returned (``value``)."""

    status: str  # "FINISHED" or "CANCELLED"
    level: str = "INFO"
    message: str = ""
    value: object = None

    @property
    def ok(self) -> bool:
        return self.status == "FINISHED"

    def report(self, operator) -> set:
        """Report on ``operator`` (one line) and return its status set."""
        if self.message:
            operator.report({self.level}, self.message)
        return {self.status}


def raise_errors() -> bool:
    return RAISE_ERRORS or os.environ.get("SHERT_RAISE_ERRORS") == "1"


def succeeded(value) -> Outcome:
    """A step's return value as an outcome: a message, (level, message), or any other value."""
    if isinstance(value, str):
        return Outcome("FINISHED", "INFO", value)
    if isinstance(value, tuple) and len(value) == 2 and isinstance(value[1], str):
        return Outcome("FINISHED", value[0], value[1])
    return Outcome("FINISHED", value=value)


def cancelled(title: str) -> Outcome:
    return Outcome("CANCELLED", "INFO", f"{title} cancelled")


def failed(exc: BaseException, title: str) -> Outcome:
    """The outcome of an error (``Cancelled``: the user's Esc). Raises ``exc`` again under the
    test flag."""
    if isinstance(exc, Cancelled):
        return cancelled(title)
    if isinstance(exc, (ValueError, OSError)):
        message = str(exc)
    else:
        traceback.print_exception(exc)
        message = f"{title} failed: {exc.__class__.__name__}: {exc}"
    if raise_errors():
        raise exc
    return Outcome("CANCELLED", "ERROR", message)


def guarded(work, title: str = "SHERT") -> Outcome:
    """Run ``work()``; on failure remove every data-block it created and return the error's
    outcome (``failed``), else its return value's (``succeeded``)."""
    from ..services.scene import data_snapshot, remove_data_since

    before = data_snapshot()
    try:
        return succeeded(work())
    except Exception as exc:  # noqa: BLE001 - reported in one line (or re-raised under the test flag)
        remove_data_since(before)
        return failed(exc, title)


class GuardedOperator:
    """Mixin for operators: ``execute`` runs ``run(context)`` through ``guarded``."""

    work_title = "SHERT"

    def run(self, context):  # pragma: no cover - interface
        raise NotImplementedError

    def execute(self, context):
        return guarded(lambda: self.run(context), self.work_title).report(self)
