"""Turn a core RegistrationResult into Blender objects: a posed armature and the
registered mesh bound to it (UVs, one vertex group per bone, hole attributes)."""
from __future__ import annotations

import hashlib
import os

import bpy
import numpy as np

from ..core.cache import cache_dir
from ..core.registration.pipeline import RegistrationResult
from . import armature as arm
from . import mesh

HOLE_ATTRIBUTE = "shert_hole"  # float point attribute (1 = SNS hole)
COMPLETED_ATTRIBUTE = "shert_completed"
HOLE_GROUP = "SHERT holes"  # the same masks as vertex groups, for selection and masking in Blender
COMPLETED_GROUP = "SHERT completed"
TEMPLATE_ATTRIBUTE = "shert_template"  # 1 = the vertex is the template's (a part taken from the template)
TEMPLATE_GROUP = "SHERT template parts"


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
    me = skinned_template_mesh(st).copy()
    me.name = f"{name}_shert"
    me.vertices.foreach_set("co", np.ascontiguousarray(result.rest_vertices, dtype=np.float32).ravel())
    me.update()
    obj = bpy.data.objects.new(me.name, me)
    (collection or bpy.context.scene.collection).objects.link(obj)
    mesh.set_point_attribute(obj, HOLE_ATTRIBUTE, result.hole_mask, vertex_group=HOLE_GROUP)
    mesh.set_point_attribute(obj, COMPLETED_ATTRIBUTE, result.completed_mask, vertex_group=COMPLETED_GROUP)
    if result.template_mask is not None:
        mesh.set_point_attribute(obj, TEMPLATE_ATTRIBUTE, result.template_mask, vertex_group=TEMPLATE_GROUP)
    if result.parts:
        obj["shert_parts"] = {k: v["source"] for k, v in result.parts.items()}
    arm.bind_mesh(obj, rig)
    obj["shert_body_model"] = st.body.name
    obj["shert_shape"] = [float(x) for x in params.shape]
    obj["shert_hole_fraction"] = float(result.hole_fraction)
    return rig, obj


SKINNED_CACHE_VERSION = 1


def _skinned_key(st) -> str:
    """Content key of a sub-template's skinned mesh (~20 ms for the anny sub-template)."""
    h = hashlib.blake2b(f"v{SKINNED_CACHE_VERSION}:{bpy.app.version_string}:{list(st.body.bone_names)}".encode(),
                        digest_size=12)
    for arr in (st.faces, st.corner_uvs, st.skin_indices, st.skin_weights):
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def skinned_template_mesh(st) -> "bpy.types.Mesh":
    """The sub-template's mesh (vertices at the origin, to be overwritten) with its UVs and
    one vertex group per bone (exact float32 weights), for result meshes to copy.

    Writing ~550k weights through ``VertexGroup.add`` takes 1.9-2.6 s (one call per distinct
    weight); a copy takes microseconds.  Kept in ``bpy.data`` without users (so never saved
    in the user's file) and cached on disk as a .blend under ``cache_dir()`` (0.2 s to load);
    rebuilt when missing, changed or unreadable."""
    key = _skinned_key(st)
    name = f".shert_skinned_{key}"
    me = bpy.data.meshes.get(name)
    if me is not None and len(me.vertices) == st.n_vertices and me.get("shert_key") == key:
        return me
    path = cache_dir() / f"skinned_{key}.blend"
    if path.exists():
        try:
            with bpy.data.libraries.load(str(path), link=False) as (src, dst):
                dst.meshes = [m for m in src.meshes if m == name]
            if dst.meshes and dst.meshes[0] is not None and len(dst.meshes[0].vertices) == st.n_vertices:
                dst.meshes[0].name = name
                return dst.meshes[0]
        except (OSError, RuntimeError):
            pass  # an unreadable cache entry is rebuilt
    obj = mesh.new_mesh_object(name, np.zeros((st.n_vertices, 3), np.float32), st.faces, st.corner_uvs)
    mesh.set_vertex_groups(obj, st.body.bone_names, st.skin_indices, st.skin_weights, quantize=None)
    me = obj.data
    bpy.data.objects.remove(obj, do_unlink=True)
    me["shert_key"] = key
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + f".{os.getpid()}.tmp.blend")
        bpy.data.libraries.write(str(tmp), {me}, compress=False)
        os.replace(tmp, path)
    except (OSError, RuntimeError):
        pass  # a read-only or full disk only costs the cache
    return me


def hole_mask(obj, n: int) -> np.ndarray:
    """(n,) bool SNS holes of a result object (attribute "shert_hole", else vertex group
    "SHERT holes"; neither: all known)."""
    attr = obj.data.attributes.get("shert_hole")
    if attr is not None and attr.domain == "POINT" and len(attr.data) == n:
        values = np.zeros(n, np.float32)
        attr.data.foreach_get("value", values)
        return values > 0.5
    group = obj.vertex_groups.get("SHERT holes")
    if group is None:
        return np.zeros(n, bool)
    out = np.zeros(n, bool)
    for v in obj.data.vertices:  # vertex groups have no bulk reader in bpy
        for g in v.groups:
            if g.group == group.index and g.weight > 0.5:
                out[v.index] = True
    return out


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
