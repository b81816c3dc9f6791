"""The operators of this feature, add-on registered: Export Result with a preset, and the
Bake Pose Correctives button (an SMPL-X result; refused with one line on anny)."""
import bpy
import numpy as np
import pytest

from shert_addon.blender.mesh import mesh_arrays
from shert_addon.core.body.shape_targets import POSE_CORRECTIVES_KEY
from test_export_presets import fbx_header, make_result


def activate(obj):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


@pytest.fixture(scope="module")
def anny_result(addon):
    return make_result(texture=False)


def test_export_result_operator_with_a_preset(anny_result, tmp_path):
    rig, obj = anny_result
    activate(obj)
    assert bpy.ops.shert.make_lods() == {"FINISHED"}
    activate(min((c for c in rig.children if c.get("shert_result")), key=lambda c: len(c.data.vertices)))  # fast
    # the preset decides the format: an Unreal FBX even with the GLB format left selected
    assert bpy.ops.shert.export_result(filepath=str(tmp_path / "hero.glb"), preset="unreal") == {"FINISHED"}
    assert not (tmp_path / "hero.glb").exists()
    settings, models, _, _ = fbx_header(tmp_path / "hero.fbx")
    assert settings["UnitScaleFactor"] == pytest.approx(1.0) and settings["UpAxis"] == 2
    activate(rig)
    with pytest.raises(RuntimeError, match="registered SHERT result"):
        bpy.ops.shert.export_result(filepath=str(tmp_path / "x.fbx"), preset="unity")


def test_bake_pose_correctives_button(anny_result, smplx_expr_dir):
    activate(anny_result[1])
    with pytest.raises(RuntimeError, match="poll.*Only SMPL-X results have pose correctives.*anny"):
        bpy.ops.shert.bake_pose_correctives()
    rig, obj = make_result("smplx", str(smplx_expr_dir), texture=False)
    rig.pose.bones["left_elbow"].rotation_quaternion = (0.8, 0.0, 0.0, 0.6)
    bpy.context.view_layer.update()
    before = mesh_arrays(obj, world=True, evaluated=True)["vertices"]
    activate(obj)
    assert bpy.ops.shert.bake_pose_correctives() == {"FINISHED"}
    key = obj.data.shape_keys.key_blocks[POSE_CORRECTIVES_KEY]
    assert key.value == 1.0
    after = mesh_arrays(obj, world=True, evaluated=True)["vertices"]
    assert np.linalg.norm(after - before, axis=1).max() > 1e-3  # the elbow corrective shows
