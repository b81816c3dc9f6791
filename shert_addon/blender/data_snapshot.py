"""What exists in ``bpy.data``, and the removal of what was created since: the rollback of a
failed step (an import, an operator)."""
from __future__ import annotations

import bpy

# the data-block collections a step of ours (or an importer it runs) may fill
KINDS = ("objects", "meshes", "materials", "images", "textures", "node_groups", "collections", "armatures",
         "actions", "cameras", "lights", "curves", "pointclouds", "volumes", "worlds")


def data_snapshot() -> dict[str, set]:
    """The data-blocks of every collection in ``KINDS`` now."""
    return {name: set(getattr(bpy.data, name)) for name in KINDS if hasattr(bpy.data, name)}


def created_since(before: dict[str, set]) -> list:
    """The data-blocks created since ``data_snapshot()`` returned ``before`` (objects first)."""
    return [idb for name in before for idb in getattr(bpy.data, name) if idb not in before[name]]


def remove_created_since(before: dict[str, set]) -> int:
    """Remove every data-block created since ``before``; returns how many were removed."""
    new = created_since(before)
    if new:
        bpy.data.batch_remove(new)
    bpy.context.view_layer.update()  # resync the view layer, else it lists removed objects as None
    return len(new)
