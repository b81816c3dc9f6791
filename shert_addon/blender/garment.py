"""A kept skirt or dress (``core.registration.garment_mesh.GarmentMesh``) as a Blender object
``<name>_shert_garment`` on the result's armature: its unposed vertices, one vertex group per
bone, an Armature modifier, and the scan's colours as a colour attribute shown (and exported
to glTF) through a material. Removed again on failure."""
from __future__ import annotations

import bpy
import numpy as np

from . import armature as arm
from . import mesh
from .result import remove_objects

GARMENT_KEY = "shert_garment"  # custom property on the garment object
WEIGHT_STEP = 1e-3  # vertex group weights rounded to this (one ``add`` per distinct value)


def vertex_color_material(name: str, attribute: str = "Color"):
    """A material whose base colour is the colour attribute ``attribute``."""
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # Blender < 5 creates materials without nodes
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    node = nodes.new("ShaderNodeVertexColor")
    node.layer_name = attribute
    mat.node_tree.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def build_garment_object(garment, rig, bone_names, name: str, collection=None):
    """The garment object ``<name>_shert_garment`` bound to ``rig`` (posed as the scan): its
    rest vertices (rig space) deform onto the scan. Returns the object; nothing is left on
    failure."""
    obj = None
    try:
        obj = mesh.new_mesh_object(f"{name}_shert_garment", garment.rest_vertices, garment.faces,
                                   collection=collection or rig.users_collection[0])
        mesh.set_vertex_groups(obj, list(bone_names), garment.skin_indices, garment.skin_weights,
                               quantize=WEIGHT_STEP)
        if garment.colors is not None:
            mesh.set_vertex_colors(obj, np.asarray(garment.colors, np.float32), "Color")
            obj.data.materials.append(vertex_color_material(f"{name}_shert_garment"))
        arm.bind_mesh(obj, rig)
        obj[GARMENT_KEY] = True
        return obj
    except Exception:
        remove_garment_object(obj)
        raise


def remove_garment_object(obj) -> None:
    """Delete a garment object, its mesh and its material (when no longer used)."""
    if obj is None:
        return
    materials = [m for m in obj.data.materials if m is not None]
    remove_objects([obj])
    for mat in materials:
        if mat.users == 0:
            bpy.data.materials.remove(mat)
