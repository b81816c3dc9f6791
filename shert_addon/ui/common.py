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


def diffusion_folder() -> str:
    prefs = preferences()
    folder = getattr(prefs, "diffusion_folder", "") if prefs else ""
    return bpy.path.abspath(folder) if folder else ""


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


def selected_scans(context, rig=None) -> list:
    """Selected mesh and volume objects that are not part of ``rig`` (its body mesh)."""
    return [o for o in context.selected_objects
            if o.type in ("MESH", "VOLUME") and (rig is None or o.parent is not rig)]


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


def snapshot_objects() -> set:
    from ..services.scene import objects_snapshot

    return objects_snapshot()


def remove_new_objects(before: set) -> None:
    from ..services.scene import remove_objects_since

    remove_objects_since(before)


def report_error(operator, exc: BaseException, title: str = "SHERT") -> set:
    """Report ``exc`` in one line and return {'CANCELLED'}: our error types (ValueError /
    OSError) as their message, anything else as '<title> failed: <type>: <message>' with the
    traceback on the console."""
    if isinstance(exc, (ValueError, OSError)):
        operator.report({"ERROR"}, str(exc))
    else:
        import traceback

        traceback.print_exception(exc)
        operator.report({"ERROR"}, f"{title} failed: {exc.__class__.__name__}: {exc}")
    return {"CANCELLED"}


def run_reported(operator, work) -> set:
    """Run ``work()`` (returns the success message): an INFO report and {'FINISHED'}, or the
    error reported in one line (``report_error``) and {'CANCELLED'}; whatever a failed
    ``work`` created is removed."""
    before = snapshot_objects()
    try:
        message = work()
    except Exception as exc:  # noqa: BLE001 - reported, never raised into Blender
        remove_new_objects(before)
        return report_error(operator, exc)
    operator.report({"INFO"}, message)
    return {"FINISHED"}
