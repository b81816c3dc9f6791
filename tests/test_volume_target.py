"""A Blender Volume object as the registration target (headless bpy)."""
import bpy
import numpy as np
import pytest

from shert_addon.blender.mesh import mesh_arrays, new_mesh_object
from shert_addon.core.metrics.measures import ClosestPointIndex
from shert_addon.devkit.sns_bench import uv_sphere
from shert_addon.devkit.subjects import make_subject
from shert_addon.services.texturing import scan_arrays_of


def volume_of(mesh_obj, voxel: float):
    """A Volume object holding ``mesh_obj`` through a Mesh to Volume modifier."""
    vol = bpy.data.objects.new(f"{mesh_obj.name}_volume", bpy.data.volumes.new(f"{mesh_obj.name}_volume"))
    bpy.context.scene.collection.objects.link(vol)
    mod = vol.modifiers.new("mesh_to_volume", "MESH_TO_VOLUME")
    mod.object, mod.resolution_mode, mod.voxel_size = mesh_obj, "VOXEL_SIZE", voxel
    return vol


def test_volume_surface_is_read_in_world_space(addon):
    v, f = uv_sphere(32, 64, radius=0.5)
    sphere = new_mesh_object("sphere", v, f)
    vol = volume_of(sphere, 0.02)
    sphere.location = (1.0, 0.0, 0.0)  # the volume holds the mesh where it is in the world
    n_objects, n_meshes = len(bpy.data.objects), len(bpy.data.meshes)
    data = scan_arrays_of(vol)
    assert len(bpy.data.objects) == n_objects and len(bpy.data.meshes) == n_meshes  # nothing left behind
    r = np.linalg.norm(data["vertices"] - [1.0, 0.0, 0.0], axis=1)
    assert len(data["faces"]) > 1000 and np.abs(r - 0.5).max() < 0.02  # within a voxel
    assert data["texture_image"] is None and data["vertex_colors"] is None
    empty = bpy.data.objects.new("empty_volume", bpy.data.volumes.new("empty_volume"))
    bpy.context.scene.collection.objects.link(empty)
    with pytest.raises(ValueError, match="no surface"):
        scan_arrays_of(empty)


def test_register_operator_takes_a_volume(addon, anny_body):
    from shert_addon.services import scene as scene_ops

    subject = make_subject(anny_body, seed=7, scan_triangles=40_000)
    assert bpy.ops.shert.add_body() == {"FINISHED"}
    rig = bpy.context.view_layer.objects.active
    scene_ops.apply_params(rig, subject.params)
    gt = new_mesh_object("subject", subject.gt_vertices, subject.gt_faces)
    gt.hide_set(True)
    vol = volume_of(gt, 0.006)
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    vol.select_set(True)
    rig.select_set(True)
    bpy.context.view_layer.objects.active = rig
    bpy.context.scene.shert.texture_resolution = "512"
    assert bpy.ops.shert.register_scan() == {"FINISHED"}
    res = bpy.context.view_layer.objects.active
    assert res.name == "subject_volume_shert" and res.parent is rig
    v = mesh_arrays(res, world=True, evaluated=True)["vertices"]
    dist, _, _ = ClosestPointIndex(subject.gt_vertices, subject.gt_faces).query(v[::50])  # 4k vertices
    assert np.median(dist) < 0.004


def test_a_volume_of_an_open_scan_is_refused_as_such(addon, anny_body):
    """Mesh to Volume fills only the closed parts of a mesh: the volume of an open scan has a
    few small pieces of surface left, and that is what the refusal says (not the coverage, not
    the body parameters)."""
    from shert_addon.core.inputs.scan_checks import ScanError

    subject = make_subject(anny_body, seed=7, scan_triangles=20_000)
    scan = new_mesh_object("open_scan", subject.scan.vertices, subject.scan.faces)
    vol = volume_of(scan, 0.006)
    with pytest.raises(ScanError, match=r"volume 'open_scan_volume' has almost no surface .* small pieces, \d+% "
                                        r"of the area of the mesh it was made from.*open scan"):
        scan_arrays_of(vol)
