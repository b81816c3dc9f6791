"""Finding SHERT's objects in the open file, appending them from another, and undoing what a
step created: the scene queries the services need, so that only this package reads
``bpy.data``. A result is a mesh tagged ``RESULT_KEY`` bound to a body armature tagged
``KIND_KEY`` (the body model it was made from)."""
from __future__ import annotations

from pathlib import Path

import bpy

from .result import remove_objects

RESULT_KEY = "shert_result"
KIND_KEY, PATH_KEY, GENDER_KEY = "shert_body_model", "shert_smplx_path", "shert_gender"


def is_lod(obj) -> bool:
    """A level of detail of a result (``<result>_LOD1`` / ``_LOD2``)."""
    return obj.name.rsplit("_", 1)[-1].startswith("LOD")


def result_objects(with_lods: bool = True, objects=None, on_body_rig: bool = False) -> list:
    """The results in the file (or among ``objects``): meshes with vertices tagged as results
    and parented (to their armature; ``on_body_rig``: to a SHERT body armature); levels of
    detail included unless ``with_lods`` is False."""
    pool = bpy.data.objects if objects is None else objects
    return [o for o in pool if o.type == "MESH" and o.get(RESULT_KEY) and o.parent is not None
            and (not on_body_rig or KIND_KEY in o.parent) and len(o.data.vertices) > 0
            and (with_lods or not is_lod(o))]


def result_rigs() -> list:
    """The body armatures in the file that carry a result."""
    return [o for o in bpy.data.objects if o.type == "ARMATURE" and KIND_KEY in o
            and any(c.get(RESULT_KEY) for c in o.children)]


def all_objects() -> list:
    """Every object of the open file."""
    return list(bpy.data.objects)


def append_objects(path: Path) -> list:
    """Every object of the .blend ``path``, appended to the open file; returns the new ones."""
    before = set(bpy.data.objects)
    with bpy.data.libraries.load(str(path)) as (src, dst):
        dst.objects = list(src.objects)
    return [o for o in bpy.data.objects if o not in before]


def open_result_file(path: Path) -> None:
    """Open a .blend, or import a .glb into the current file."""
    if Path(path).suffix.lower() == ".blend":
        bpy.ops.wm.open_mainfile(filepath=str(path))
    else:
        bpy.ops.import_scene.gltf(filepath=str(path))


def meshes_with(n_vertices: int) -> list:
    """The file's meshes of exactly ``n_vertices`` vertices (a registration's topology)."""
    return [o for o in bpy.data.objects if o.type == "MESH" and len(o.data.vertices) == n_vertices]


def landmark_empties(rig, points: dict, confidence: dict, collection=None) -> tuple[list, int]:
    """Empties named after the bones at ``points`` ({bone: (3,)}, world space) in a collection
    "<rig> landmarks", each with its ``confidence``; an empty of that name that already exists
    (perhaps moved by the user) is kept. Returns (new empties, how many were kept); a failure
    removes the new ones."""
    coll = bpy.data.collections.get(f"{rig.name} landmarks")
    if coll is None:
        coll = bpy.data.collections.new(f"{rig.name} landmarks")
        (collection or bpy.context.scene.collection).children.link(coll)
    made, kept = [], 0
    try:
        for bone, position in points.items():
            if bone in bpy.data.objects:
                kept += 1
                continue
            empty = bpy.data.objects.new(bone, None)
            empty.empty_display_type = "SPHERE"
            empty.empty_display_size = 0.02
            empty.location = position
            empty["shert_confidence"] = float(confidence.get(bone, 0.0))
            coll.objects.link(empty)
            made.append(empty)
    except Exception:
        remove_objects(made)
        raise
    return made, kept


__all__ = ["GENDER_KEY", "all_objects", "KIND_KEY", "PATH_KEY", "RESULT_KEY", "append_objects", "is_lod", "landmark_empties",
           "meshes_with", "open_result_file", "result_objects",
           "result_rigs"]
