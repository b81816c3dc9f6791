"""Turn a core RegistrationResult into Blender objects: a posed armature and the
registered mesh bound to it (UVs, one vertex group per bone, hole attributes)."""
from __future__ import annotations

import bpy
import numpy as np

from ..core.pipeline import RegistrationResult
from . import armature as arm
from . import mesh

HOLE_ATTRIBUTE = "shert_hole"  # float point attribute (1 = SNS hole)
COMPLETED_ATTRIBUTE = "shert_completed"
HOLE_GROUP = "SHERT holes"  # the same masks as vertex groups, for selection and masking in Blender
COMPLETED_GROUP = "SHERT completed"


def build_body_armature(body, shape: np.ndarray, pose, name: str, collection=None):
    """An armature for ``body`` with ``shape``'s rest skeleton, posed by ``pose``."""
    frames = body.rest_frames(shape)
    rig = arm.new_armature(name, body.bone_names, body.parents, frames, body.bone_lengths(frames), collection)
    arm.set_pose(rig, pose)
    return rig


def build_result_objects(result: RegistrationResult, name: str = "SHERT", collection=None, rig=None):
    """Create (or reuse ``rig``) the armature and the registered mesh ``<name>_shert`` bound to it.

    The mesh stores the unposed surface (``rest_vertices``) so that the armature,
    posed as the scan, deforms it onto the scan. Returns (armature, mesh object).
    """
    st, params = result.subtemplate, result.params
    if rig is None:
        rig = build_body_armature(st.body, params.shape, params.pose, f"{name}_rig", collection)
    obj = mesh.new_mesh_object(f"{name}_shert", result.rest_vertices, st.faces, st.corner_uvs, collection)
    mesh.set_vertex_groups(obj, st.body.bone_names, st.skin_indices, st.skin_weights, quantize=None)
    mesh.set_point_attribute(obj, HOLE_ATTRIBUTE, result.hole_mask, vertex_group=HOLE_GROUP)
    mesh.set_point_attribute(obj, COMPLETED_ATTRIBUTE, result.completed_mask, vertex_group=COMPLETED_GROUP)
    arm.bind_mesh(obj, rig)
    obj["shert_body_model"] = st.body.name
    obj["shert_shape"] = [float(x) for x in params.shape]
    obj["shert_hole_fraction"] = float(result.hole_fraction)
    return rig, obj


def remove_objects(objects) -> None:
    """Delete objects and their now-unused data (used to roll back a failed run)."""
    for obj in objects:
        if obj is None:
            continue
        data = obj.data
        bpy.data.objects.remove(obj, do_unlink=True)
        if data is not None and data.users == 0:
            collection = bpy.data.meshes if isinstance(data, bpy.types.Mesh) else bpy.data.armatures
            collection.remove(data)
