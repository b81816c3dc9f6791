"""Helpers shared by the operators: preferences, progress, what the context holds, and the
polls that say why a button is grey (``poll_*(cls, context)``: True, or False after
``cls.poll_message_set`` with what to do)."""
from __future__ import annotations

import sys
import time

import bpy

ADDON_ID = __package__.rsplit(".", 1)[0]  # "shert_addon" or "bl_ext.<repo>.shert"

BODY_ACTIVE = "Make a SHERT body armature active (Add Body, or Fit Body to Scan)"
RESULT_ACTIVE = "Make a registered SHERT result active first (Register to Body makes one)"
SMPLX_FOLDER = ("Set the SMPL-X folder in Edit > Preferences > Add-ons > SHERT first (your own SMPLX_NEUTRAL.npz; "
                "it is never bundled)")
SAVE_OR_PACK = "Save the .blend first (the texture is saved beside it), or enable Pack texture"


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


def active_result(context):
    """The active object if it is a registered SHERT result bound to its armature, else None."""
    obj = context.active_object
    if obj is not None and obj.type == "MESH" and obj.get("shert_result") and obj.parent is not None:
        return obj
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


# ---------------------------------------------------------------------------- polls
def refuse(cls, message: str) -> bool:
    """A poll's "no": say why (the button's tooltip and the error of a script's call)."""
    cls.poll_message_set(message)
    return False


def poll_body_active(cls, context) -> bool:
    return active_body(context) is not None or refuse(cls, BODY_ACTIVE)


def poll_one_scan(cls, context) -> bool:
    """Exactly one scan selected besides the active body (if there is one)."""
    rig = active_body(context)
    if len(selected_scans(context, rig)) == 1:
        return True
    if rig is not None:
        return refuse(cls, "Select exactly one scan mesh besides the body (Ctrl+click the body last)")
    return refuse(cls, "Select the scan: exactly one mesh or volume object")


def poll_smplx_folder(cls, kind: str) -> bool:
    """An SMPL-X body needs the user's SMPL-X folder in the preferences."""
    return kind.lower() != "smplx" or bool(smplx_folder()) or refuse(cls, SMPLX_FOLDER)


def poll_result_active(cls, context) -> bool:
    return active_result(context) is not None or refuse(cls, RESULT_ACTIVE)


def poll_texture_destination(cls, context) -> bool:
    """A new texture is packed, or saved beside a saved .blend."""
    return context.scene.shert.pack_texture or bool(bpy.data.filepath) or refuse(cls, SAVE_OR_PACK)


def poll_mesh_with_uvs(cls, context) -> bool:
    obj = context.active_object
    if obj is not None and obj.type == "MESH" and len(obj.data.uv_layers):
        return True
    return refuse(cls, "Make the result active (a mesh with a UV map, e.g. a registered SHERT result)")


def poll_textured_result(cls, context) -> bool:
    from ..services.repaint import texture_node

    obj = context.active_object
    return texture_node(obj) is not None or refuse(cls, "Make a textured SHERT result active (its material shows "
                                                        "an image texture)")
