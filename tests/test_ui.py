"""The artist's workflow through the operators (add-on registered in the bpy module)."""

import bpy
import numpy as np
import pytest

from shert_addon.blender.mesh import mesh_arrays, new_mesh_object, set_vertex_colors
from shert_addon.core.body import lbs
from shert_addon.core.body import Pose
from shert_addon.devkit.subjects import make_subject


@pytest.fixture(scope="module")
def subject(anny_body):
    return make_subject(anny_body, seed=7, scan_triangles=80_000)


def add_body():
    assert bpy.ops.shert.add_body() == {"FINISHED"}
    rig = bpy.context.view_layer.objects.active
    assert rig.type == "ARMATURE" and rig.select_get()
    return rig


def select_scan_and_body(scan, rig):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    scan.select_set(True)
    rig.select_set(True)
    bpy.context.view_layer.objects.active = rig


def test_add_body_and_shape_sliders(addon, anny_body):
    rig = add_body()
    body_mesh = [c for c in rig.children if c.type == "MESH"]
    assert len(body_mesh) == 1 and len(body_mesh[0].data.vertices) == anny_body.n_vertices
    assert len(body_mesh[0].vertex_groups) == anny_body.n_bones
    sliders = rig.shert_body.shape
    assert [s.name for s in sliders] == anny_body.shape_names
    height_before = np.ptp(mesh_arrays(body_mesh[0])["vertices"][:, 2])
    head_before = np.array(rig.data.bones["head"].head_local)
    sliders[anny_body.shape_names.index("height")].value = 1.0  # the update callback reshapes the body
    height_after = np.ptp(mesh_arrays(body_mesh[0])["vertices"][:, 2])
    assert height_after > height_before + 0.05
    assert rig.data.bones["head"].head_local.z > head_before[2] + 0.05  # the joints follow
    expected = anny_body.rest_frames(np.asarray(rig["shert_shape"]))
    got = np.array([np.array(b.matrix_local) for b in rig.data.bones])
    order = [rig.data.bones.find(n) for n in anny_body.bone_names]
    np.testing.assert_allclose(got[order], expected, atol=5e-5)  # Blender keeps bones in float32


def test_register_operator_makes_a_rigged_textured_result(addon, anny_body, anny_subtemplate, subject, tmp_path):
    from shert_addon.services import scene as scene_ops

    rig = add_body()
    scene_ops.apply_params(rig, subject.params)
    scan = new_mesh_object("scan", subject.scan.vertices, subject.scan.faces)
    set_vertex_colors(scan, subject.scan.colors)
    select_scan_and_body(scan, rig)
    n_before = len(bpy.data.objects)
    assert bpy.ops.shert.register_scan() == {"FINISHED"}
    assert len(bpy.data.objects) == n_before + 1
    res = bpy.context.view_layer.objects.active
    assert res.name == "scan_shert" and res.parent is rig
    assert len(res.data.vertices) == anny_subtemplate.n_vertices
    assert any(m.type == "ARMATURE" and m.object is rig for m in res.modifiers)
    assert res.data.uv_layers.active is not None
    assert {g.name for g in res.vertex_groups} >= set(anny_body.bone_names) | {"SHERT holes"}
    assert res["shert_body_model"] == "anny" and "shert_settings" in res
    mats = [m for m in res.data.materials if m is not None]
    assert mats, "the result has no material"
    images = [n.image for n in mats[0].node_tree.nodes if n.type == "TEX_IMAGE" and n.image is not None]
    assert images and images[0].size[0] == 1024

    # posing parity: Blender's armature deformation equals the core's LBS for a new pose
    rng = np.random.default_rng(0)
    pose = Pose(rng.normal(scale=0.3, size=(anny_body.n_bones, 3)), np.array([0.1, 0.2, -0.05]))
    from shert_addon.blender.armature import set_pose

    set_pose(rig, pose, anny_body.bone_names)
    blender = mesh_arrays(res, world=False, evaluated=True)["vertices"]
    rest = mesh_arrays(res, world=False)["vertices"]
    core = anny_subtemplate.pose(np.asarray(rig["shert_shape"]), pose, rest_vertices=rest).vertices
    assert np.abs(blender - core).max() < 1e-5

    # levels of detail share the rig and UVs
    bpy.context.view_layer.objects.active = res
    assert bpy.ops.shert.make_lods() == {"FINISHED"}
    lods = sorted((o for o in rig.children if o.name.startswith("scan_shert_LOD")), key=lambda o: len(o.data.vertices))
    counts = [len(o.data.vertices) for o in lods]
    assert counts[0] == anny_body.n_vertices and anny_body.n_vertices < counts[1] < anny_subtemplate.n_vertices
    for lod in lods:  # a LOD is a prefix of the result's vertices, bound to the same rig
        np.testing.assert_allclose(mesh_arrays(lod, world=False)["vertices"], rest[: len(lod.data.vertices)], atol=1e-6)
        assert lod.parent is rig and lod.data.uv_layers.active is not None

    # Export Result writes the rigged result (its round trip is tests/test_export.py)
    bpy.context.view_layer.objects.active = res
    assert bpy.ops.shert.export_result(filepath=str(tmp_path / "result.glb")) == {"FINISHED"}
    assert (tmp_path / "result.glb").stat().st_size > 1_000_000
    bpy.context.view_layer.objects.active = rig
    with pytest.raises(RuntimeError, match="registered SHERT result"):
        bpy.ops.shert.make_lods()


def test_failed_register_leaves_the_scene_as_it_was(addon, subject):
    rig = add_body()  # default shape, rest pose: moved far from the scan
    rig.location = (5.0, 0.0, 0.0)
    scan = new_mesh_object("far_scan", subject.scan.vertices, subject.scan.faces)
    select_scan_and_body(scan, rig)
    names = {o.name for o in bpy.data.objects}
    meshes = len(bpy.data.meshes)
    with pytest.raises(RuntimeError, match="covers only"):
        bpy.ops.shert.register_scan()
    assert {o.name for o in bpy.data.objects} == names and len(bpy.data.meshes) == meshes


def test_register_errors_say_what_to_fix(addon):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    bpy.context.view_layer.objects.active = None
    with pytest.raises(RuntimeError, match="Add Body"):
        bpy.ops.shert.register_scan()
    add_body()
    with pytest.raises(RuntimeError, match="Select exactly one scan"):
        bpy.ops.shert.register_scan()
    assert "UNDO" in bpy.types.SHERT_OT_register_scan.bl_options


def test_params_round_trip_through_operators(addon, anny_body, tmp_path):
    rig = add_body()
    rng = np.random.default_rng(1)
    from shert_addon.services import scene as scene_ops
    from shert_addon.core.inputs.params import BodyParams

    params = BodyParams("anny", rng.uniform(0.2, 0.8, 6), Pose(rng.normal(scale=0.2, size=(104, 3)), np.zeros(3)))
    scene_ops.apply_params(rig, params)
    path = tmp_path / "p.json"
    assert bpy.ops.shert.save_body_params(filepath=str(path)) == {"FINISHED"}
    other = add_body()
    assert bpy.ops.shert.load_body_params(filepath=str(path)) == {"FINISHED"}
    back = scene_ops.rig_params(other)
    np.testing.assert_allclose(back.shape, params.shape, atol=1e-6)
    np.testing.assert_allclose(lbs.rotvec_to_matrix(back.pose.rotations), params.pose.matrices(), atol=1e-5)
    assert [s.value for s in other.shert_body.shape] == pytest.approx(list(params.shape), abs=1e-6)


def test_operators_never_write_over_the_open_file_or_what_it_links(addon, tmp_path):
    """Save Body Parameters and Export Result refuse a path that is the open .blend (or a link
    to it) or an image file the .blend uses; the files are unchanged."""
    import hashlib

    add_body()
    blend, photo = tmp_path / "scene.blend", tmp_path / "skin.png"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=False)
    img = bpy.data.images.new("skin", 4, 4)
    img.filepath_raw, img.file_format = str(photo), "PNG"
    img.save()
    bpy.data.images.load(str(photo))
    (tmp_path / "link.json").symlink_to(blend)
    before = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in (blend, photo)}
    try:
        for target, what in ((blend, "the open .blend itself"), (tmp_path / "link.json", "the open .blend \\("),
                             (photo, "the image 'skin")):
            with pytest.raises(RuntimeError, match=f"would replace {what}"):
                bpy.ops.shert.save_body_params(filepath=str(target))
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)  # the test's file is not the session's any more
    assert {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in (blend, photo)} == before


def test_fit_then_register_through_the_operators(addon, anny_body, subject):
    """Scan in, rigged result out: Fit Body to Scan, then Register, with no hand-made fit."""
    from shert_addon.core.fitting.priors import joint_indices

    scan = new_mesh_object("fit_scan", subject.scan.vertices, subject.scan.faces)
    scan.location = (2.0, 1.0, 0.0)  # anywhere in the scene
    true = anny_body.pose(subject.params.shape, subject.params.pose).joints + [2.0, 1.0, 0.0]
    for name in ("wrist.L", "wrist.R"):  # landmarks: empties named after bones
        empty = bpy.data.objects.new(name, None)
        empty.location = tuple(true[anny_body.bone_index(name)])
        bpy.context.scene.collection.objects.link(empty)
    bpy.context.view_layer.update()
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    scan.select_set(True)
    bpy.context.view_layer.objects.active = scan
    assert bpy.ops.shert.fit_body() == {"FINISHED"}
    rig = bpy.context.view_layer.objects.active
    assert rig.type == "ARMATURE" and "shert_fit_score" in rig and scan.select_get()
    # the fitted body's joints sit on the true joints, moved with the scan
    world = np.array(rig.matrix_world)
    heads = np.array([np.array(rig.pose.bones[n].head) for n in anny_body.bone_names])
    fitted = heads @ world[:3, :3].T + world[:3, 3]
    ji = joint_indices(anny_body)
    assert np.median(np.linalg.norm(fitted[ji] - true[ji], axis=1)) < 0.03
    for name in ("wrist.L", "wrist.R"):
        j = anny_body.bone_index(name)
        assert np.linalg.norm(fitted[j] - true[j]) < 0.03, name
    assert bpy.ops.shert.register_scan() == {"FINISHED"}
    res = bpy.context.view_layer.objects.active
    assert res.parent is rig and res.name == "fit_scan_shert"


def test_show_landmarks_makes_editable_empties_and_keeps_edited_ones(addon):
    """The fit's detected landmarks become empties named after bones (what Fit reads back);
    an empty the user already placed is left where it is."""
    import json

    for name in ("wrist.L", "knee.R"):  # left by an earlier test
        if name in bpy.data.objects:
            bpy.data.objects.remove(bpy.data.objects[name])
    rig = add_body()
    assert not bpy.ops.shert.show_landmarks.poll()  # nothing detected yet: greyed out
    record = {"method": "mediapipe", "landmarks": {"wrist.L": [0.5, -0.1, 0.9], "knee.R": [-0.1, 0.0, 0.5]},
              "confidence": {"wrist.L": 0.9, "knee.R": 0.8}}
    rig["shert_landmarks"] = json.dumps(record)
    moved = bpy.data.objects.new("knee.R", None)  # the user's own, moved by hand
    moved.location = (-0.12, 0.02, 0.48)
    bpy.context.scene.collection.objects.link(moved)
    bpy.context.view_layer.objects.active = rig
    assert bpy.ops.shert.show_landmarks() == {"FINISHED"}
    wrist = bpy.data.objects["wrist.L"]
    assert wrist.type == "EMPTY" and np.allclose(wrist.location, (0.5, -0.1, 0.9))
    assert wrist["shert_confidence"] == pytest.approx(0.9)
    assert np.allclose(bpy.data.objects["knee.R"].location, (-0.12, 0.02, 0.48))
    for name in ("wrist.L", "knee.R"):
        bpy.data.objects.remove(bpy.data.objects[name])
