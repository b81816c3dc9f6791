"""SHERT for Blender: semantic human mesh reconstruction (CVPR 2024) as a Blender add-on.

Importing this package does not import bpy; Blender calls ``register()``.
"""


def register():
    from . import ui

    ui.register()


def unregister():
    from . import ui

    ui.unregister()
