"""Helpers shared by the operators: preferences, progress, error handling."""
from __future__ import annotations

import sys
import time

import bpy

ADDON_ID = __package__.rsplit(".", 1)[0]  # "shert_addon" or "bl_ext.<repo>.shert"


def preferences():
    addon = bpy.context.preferences.addons.get(ADDON_ID)
    return addon.preferences if addon else None


def smplx_folder() -> str:
    prefs = preferences()
    return bpy.path.abspath(prefs.smplx_folder) if prefs and prefs.smplx_folder else ""


class Progress:
    """``window_manager.progress_*`` in the UI, a console line in background mode; a callable
    (fraction, message) as the core expects."""

    def __init__(self, context, title: str):
        self.wm = context.window_manager
        self.title = title
        self.start = time.perf_counter()
        self.background = bpy.app.background
        if not self.background:
            self.wm.progress_begin(0, 100)

    def __call__(self, fraction: float, message: str) -> None:
        if self.background:
            print(f"[{self.title} {100 * fraction:5.1f}%] {message}", file=sys.stderr, flush=True)
        else:
            self.wm.progress_update(int(100 * fraction))

    def end(self) -> float:
        if not self.background:
            self.wm.progress_end()
        return time.perf_counter() - self.start


def active_body(context):
    """The active object's SHERT body armature (the object itself or its parent), or None."""
    obj = context.active_object
    for cand in (obj, getattr(obj, "parent", None)):
        if cand is not None and cand.type == "ARMATURE" and "shert_body_model" in cand:
            return cand
    return None


def select_only(context, obj) -> None:
    """Make ``obj`` the only selected object and the active one."""
    for other in context.selected_objects:
        other.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj


def require_body(operator, context):
    """The active SHERT body armature, or None after reporting what to do."""
    rig = active_body(context)
    if rig is None:
        operator.report({"ERROR"}, "Make a SHERT body armature active first (Add Body)")
    return rig


def run_reported(operator, work) -> set:
    """Run ``work()`` (returns the success message): an INFO report and {'FINISHED'}, or the
    error's one-line message as an ERROR report and {'CANCELLED'} for bad input (ValueError /
    OSError: our error types)."""
    try:
        message = work()
    except (ValueError, OSError) as exc:
        operator.report({"ERROR"}, str(exc))
        return {"CANCELLED"}
    operator.report({"INFO"}, message)
    return {"FINISHED"}
