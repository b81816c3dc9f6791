"""FBX and glTF exports of a rigged, textured result re-import with Blender's own importers
with skin weights, armature and texture intact."""
import bpy
import numpy as np
import pytest

from shert_addon.blender.io import export_objects, reset_scene
from shert_addon.blender.mesh import mesh_arrays
from shert_addon.devkit.subjects import make_subject
from shert_addon.devkit.demo import register_scene


@pytest.fixture(scope="module")
def exported(tmp_path_factory, anny_body):
    d = tmp_path_factory.mktemp("export")
    subject = make_subject(anny_body, seed=11, scan_triangles=60_000)
    reset_scene()
    rig, obj, scan, result = register_scene(subject.scan.vertices, subject.scan.faces, subject.scan.colors, "anny",
                                            None, subject.params, None, "scan", progress=lambda f, m: None)
    posed = mesh_arrays(obj, world=True, evaluated=True)["vertices"]
    groups = {g.name for g in obj.vertex_groups}
    paths = {fmt: d / f"result.{fmt}" for fmt in ("glb", "fbx")}
    for path in paths.values():
        export_objects([rig], path)
    return paths, posed, groups, len(obj.data.vertices)


def reimport(path):
    reset_scene()
    if path.suffix == ".glb":
        bpy.ops.import_scene.gltf(filepath=str(path), disable_bone_shape=True)
    else:
        bpy.ops.import_scene.fbx(filepath=str(path))
    meshes = [o for o in bpy.data.objects if o.type == "MESH"]
    rigs = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    return meshes, rigs


@pytest.mark.parametrize("fmt", ["glb", "fbx"])
def test_export_round_trip(exported, fmt, anny_body):
    paths, posed, groups, n_vertices = exported
    meshes, rigs = reimport(paths[fmt])
    assert len(rigs) == 1 and len(meshes) == 1
    mesh_obj, rig = meshes[0], rigs[0]
    assert len(rig.data.bones) >= anny_body.n_bones - 1  # (importers may drop or add a root)
    assert any(m.type == "ARMATURE" and m.object is rig for m in mesh_obj.modifiers)
    imported_groups = {g.name for g in mesh_obj.vertex_groups}
    main_bones = {"upperarm01.L", "lowerleg01.R", "spine01", "head", "pelvis.L"}
    assert main_bones <= imported_groups
    # skin weights survive: the re-imported, re-posed mesh matches the exported posed surface
    got = mesh_arrays(mesh_obj, world=True, evaluated=True)["vertices"]
    assert abs(len(got) - n_vertices) < 0.05 * n_vertices  # exporters may split vertices at UV seams
    from scipy.spatial import cKDTree

    d, _ = cKDTree(posed).query(got)
    assert np.percentile(d, 99) < 2e-3 and np.median(d) < 1e-4
    # the texture comes back
    images = [n.image for m in mesh_obj.data.materials if m and m.node_tree for n in m.node_tree.nodes
              if n.type == "TEX_IMAGE" and n.image is not None]
    assert images and tuple(images[0].size) == (1024, 1024)
