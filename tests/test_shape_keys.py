"""Shape keys of results: SMPL-X expressions and baked pose correctives (on a self-made
SMPL-X-format file with expression columns and non-zero posedirs), anny's surface
phenotypes, and their survival through the FBX and glTF presets (values outside 0-1)."""
import bpy
import numpy as np
import pytest
from scipy.spatial import cKDTree

from shert_addon.blender.io import reset_scene
from shert_addon.blender.mesh import mesh_arrays
from shert_addon.blender import armature as arm
from shert_addon.core.body import Pose, load_body_model
from shert_addon.core.body.shape_targets import (ANNY_SURFACE_PHENOTYPES, POSE_CORRECTIVES_KEY, model_targets, on_topology, pose_corrective_target)
from shert_addon.services import bodies, scene, shape_keys
from smplx_fixture import make_smplx_file
from test_export_presets import make_result, reimport


@pytest.fixture(scope="module")
def smplx_dir(smplx_expr_dir):
    return smplx_expr_dir


def test_smplx_targets_expressions_and_correctives(smplx_dir):
    body = load_body_model("smplx", smplx_dir)
    shape = body.default_shape()
    targets = model_targets(body, shape)
    assert [t.name for t in targets] == [f"expression {k:02d}" for k in range(10)]
    assert all(t.offsets.shape == (body.n_vertices, 3) and t.slider_min < 0 < 1 < t.slider_max for t in targets)
    assert np.abs(targets[0].offsets).max() > 1e-3
    zero = Pose.zero(body.n_bones)
    assert np.abs(pose_corrective_target(body, shape, zero).offsets).max() == 0.0
    bent = Pose.zero(body.n_bones)
    bent.rotations[body.bone_index("left_elbow")] = (0.0, 0.0, 1.2)
    corr = pose_corrective_target(body, shape, bent).offsets
    assert np.abs(corr).max() > 5e-3
    assert np.abs(pose_corrective_target(body, shape, bent, registered_pose=bent).offsets).max() == 0.0
    # a model file without expression columns has no expression keys
    assert model_targets(load_body_model("smplx", make_smplx_file(smplx_dir / "plain" / "SMPLX_NEUTRAL.npz").parent),
                         shape) == []


def test_anny_keeps_only_phenotypes_that_leave_the_skeleton_in_place(anny_body):
    shape = anny_body.default_shape()
    names = [t.name for t in model_targets(anny_body, shape)]
    assert names == [f"{p} {end}" for p in ANNY_SURFACE_PHENOTYPES for end in ("min", "max")]
    heads = anny_body.rest_frames(shape)[:, :3, 3]
    for i, phenotype in enumerate(anny_body.shape_names):
        moved = shape.copy()
        moved[i] = 1.0
        joints = np.linalg.norm(anny_body.rest_frames(moved)[:, :3, 3] - heads, axis=1).max()
        skin = np.linalg.norm(anny_body.rest_vertices(moved) - anny_body.rest_vertices(shape), axis=1).max()
        if phenotype in ANNY_SURFACE_PHENOTYPES:
            assert joints < 0.01 and skin > 2 * joints  # the surface changes, the bones barely move
        else:
            assert joints > 0.015  # the skeleton would have to move with the key: left out


@pytest.fixture(scope="module")
def smplx_result(smplx_dir):
    reset_scene()
    rig, obj = make_result("smplx", str(smplx_dir), texture=False)
    return rig, obj


def test_bake_pose_correctives_matches_smplx_and_changes_nothing_by_default(smplx_result, smplx_dir):
    rig, obj = smplx_result
    body = bodies.body_of_rig(rig)
    st = bodies.get_subtemplate(body)
    assert [k.name for k in obj.data.shape_keys.key_blocks][1:3] == ["expression 00", "expression 01"]
    shape = scene.rig_shape(rig, body)
    registered = arm.get_pose(rig, body.bone_names)
    rest = np.array(mesh_arrays(obj, world=False)["vertices"])
    assert "largest offset 0.0 mm" in shape_keys.bake_pose_correctives(obj)  # still in the registration pose
    pose = Pose(registered.rotations.copy(), registered.translation)
    for bone, rot in (("left_elbow", (0.0, 0.3, 1.3)), ("right_knee", (0.9, 0.0, 0.0)), ("jaw", (0.3, 0.0, 0.0))):
        pose.rotations[body.bone_index(bone)] = rot
    arm.set_pose(rig, pose, body.bone_names)
    obj.data.shape_keys.key_blocks[POSE_CORRECTIVES_KEY].value = 0.0
    bpy.context.view_layer.update()
    plain = mesh_arrays(obj, world=True, evaluated=True)["vertices"]
    np.testing.assert_allclose(plain, st.pose(shape, pose, rest).vertices, atol=2e-5)  # armature posing as before
    shape_keys.bake_pose_correctives(obj)
    bpy.context.view_layer.update()
    baked = mesh_arrays(obj, world=True, evaluated=True)["vertices"]
    corr = pose_corrective_target(body, shape, pose, registered).offsets
    expected = st.pose(shape, pose, rest + on_topology(st, corr, st.n_vertices)).vertices
    np.testing.assert_allclose(baked, expected, atol=2e-5)
    assert np.linalg.norm(baked - plain, axis=1).max() > 3e-3
    assert len([k for k in obj.data.shape_keys.key_blocks if k.name == POSE_CORRECTIVES_KEY]) == 1


@pytest.fixture(scope="module")
def smplx_lod(smplx_result):
    return scene.make_lods(smplx_result[1])[0]


@pytest.mark.parametrize("preset", ["fbx-generic", "unreal", "gltf-web"])
def test_shape_keys_survive_the_presets_outside_0_1(smplx_lod, preset, tmp_path):
    lod = smplx_lod
    keys = lod.data.shape_keys.key_blocks
    keys["expression 00"].value, keys["expression 03"].value = 1.5, -0.8
    bpy.context.view_layer.update()
    posed = mesh_arrays(lod, world=True, evaluated=True)["vertices"]
    path = tmp_path / ("face.glb" if preset == "gltf-web" else "face.fbx")
    scene.export_result(lod, path, preset)
    new, mesh_obj, _ = reimport(path)
    got_keys = {k.name: k.value for k in mesh_obj.data.shape_keys.key_blocks}
    assert {f"expression {k:02d}" for k in range(10)} <= set(got_keys)
    assert got_keys["expression 00"] == pytest.approx(1.5) and got_keys["expression 03"] == pytest.approx(-0.8)
    got = mesh_arrays(mesh_obj, world=True, evaluated=True)["vertices"]
    assert cKDTree(posed).query(got)[0].max() < 1e-4  # the keyed face comes back where it was
    bpy.data.batch_remove(new)


def test_export_command_bakes_pose_correctives_on_request(smplx_result, smplx_lod, tmp_path, capsys):
    """Last in the module: the command opens the saved file in place of the scene."""
    import json

    from shert_addon import cli

    name = smplx_lod.name
    assert POSE_CORRECTIVES_KEY not in smplx_lod.data.shape_keys.key_blocks
    blend, out = tmp_path / "result.blend", tmp_path / "lod.fbx"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)
    assert cli.run(["export", str(blend), "--out", str(out), "--preset", "fbx-generic", "--object", name,
                    "--bake-pose-correctives"]) == 0
    text = capsys.readouterr().out
    report = json.loads(text[text.index('{\n "out"'):])
    assert report["notes"][0].startswith("baked SMPL-X pose correctives") and POSE_CORRECTIVES_KEY in report["shape_keys"]
    new, mesh_obj, _ = reimport(out)
    assert mesh_obj.data.shape_keys.key_blocks[POSE_CORRECTIVES_KEY].value == pytest.approx(1.0)
