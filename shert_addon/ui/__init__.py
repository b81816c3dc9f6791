"""Blender UI: properties, preferences, operators and the N-panel (thin: they gather
settings and call ``services``)."""
from __future__ import annotations

import bpy

from . import (op_add_body, op_animate, op_fit, op_landmarks, op_lod_export, op_params, op_part_swap, op_register,
               op_texture, panel, prefs, props)

_MODULES = (prefs, op_add_body, op_fit, op_landmarks, op_register, op_params, op_lod_export, op_part_swap, op_animate,
            op_texture, panel)


def register():
    props.register()
    for module in _MODULES:
        for cls in module.CLASSES:
            bpy.utils.register_class(cls)


def unregister():
    for module in reversed(_MODULES):
        for cls in reversed(module.CLASSES):
            bpy.utils.unregister_class(cls)
    props.unregister()
