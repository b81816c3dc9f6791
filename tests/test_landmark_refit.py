"""The landmark correction loop: a fit that followed a wrong wrist landmark, the landmark
empty moved to the right place, Refit from the current state (the edited landmark weighs most)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from shert_addon.core.body import Pose
from shert_addon.core.inputs.params import BodyParams


def test_params_and_fit_state_round_trip(anny_body):
    from shert_addon.core.fitting import params_to_state, state_to_params

    rng = np.random.default_rng(3)
    rot = rng.normal(0, 0.2, (anny_body.n_bones, 3))
    params = BodyParams("anny", np.full(len(anny_body.default_shape()), 0.4), Pose(rot, np.array([0.3, -0.2, 0.1])))
    state = params_to_state(anny_body, params)
    root = int(np.flatnonzero(np.asarray(anny_body.parents) < 0)[0])
    assert np.allclose(state.rotations[root], 0.0) and np.allclose(state.delta, 0.0)  # R carries the root
    back = state_to_params(anny_body, state)
    np.testing.assert_allclose(back.pose.rotations, rot, atol=1e-9)
    np.testing.assert_allclose(back.pose.translation, params.pose.translation, atol=1e-12)
    a = anny_body.pose(params.shape, params.pose).vertices
    np.testing.assert_allclose(anny_body.pose(back.shape, back.pose).vertices, a, atol=1e-9)


def test_edited_landmarks_weigh_most():
    from shert_addon.services.fitting import landmark_weights

    recorded = {"wrist.L": [0.5, 0.0, 1.0], "knee.R": [0.1, 0.0, 0.5]}
    points = {"wrist.L": np.array([0.5, 0.0, 1.0005]), "knee.R": np.array([0.1, 0.05, 0.5]),
              "head": np.array([0.0, 0.0, 1.7])}  # untouched, moved 5 cm, placed by hand
    weights, edited = landmark_weights(points, recorded, {"wrist.L": 0.7, "knee.R": 0.9}, 10.0)
    assert edited == ["head", "knee.R"]
    assert weights == {"wrist.L": 0.7, "knee.R": 10.0, "head": 10.0}


@pytest.mark.slow  # one refit: ~15 s
def test_refit_with_a_corrected_wrist_lowers_the_wrist_error(addon, anny_body):
    import bpy

    from shert_addon.blender.mesh import new_mesh_object
    from shert_addon.devkit.subjects import make_subject
    from shert_addon.services import scene

    for name in anny_body.bone_names:  # empties left by other tests would pin joints
        if name in bpy.data.objects:
            bpy.data.objects.remove(bpy.data.objects[name])
    subject = make_subject(anny_body, seed=5, scan_triangles=60_000)
    offset = np.array([1.5, -0.5, 0.0])
    scan = new_mesh_object("refit_scan", subject.scan.vertices + offset, subject.scan.faces)
    true = subject.params
    w = anny_body.bone_index("wrist.L")
    true_wrist = anny_body.pose(true.shape, true.pose).joints[w] + offset
    # the automatic fit followed a wrong wrist landmark: the left arm swung forward and up
    rot = true.pose.rotations.copy()
    rot[anny_body.bone_index("upperarm01.L")] += [0.0, 0.0, 0.6]
    rot[anny_body.bone_index("lowerarm01.L")] += [0.5, 0.0, 0.0]
    wrong = BodyParams("anny", true.shape, Pose(rot, true.pose.translation))
    wrong_wrist = anny_body.pose(wrong.shape, wrong.pose).joints[w] + offset
    assert np.linalg.norm(wrong_wrist - true_wrist) > 0.10

    assert bpy.ops.shert.add_body() == {"FINISHED"}
    rig = bpy.context.view_layer.objects.active
    rig.location = tuple(offset)
    scene.apply_params(rig, wrong)
    rig["shert_landmarks"] = json.dumps({"method": "mediapipe", "landmarks": {"wrist.L": wrong_wrist.tolist()},
                                         "confidence": {"wrist.L": 0.9}})
    assert bpy.ops.shert.show_landmarks() == {"FINISHED"}
    empty = bpy.data.objects["wrist.L"]
    assert np.allclose(empty.location, wrong_wrist)

    def wrist_error():
        bpy.context.view_layer.update()
        head = np.array(rig.matrix_world @ rig.pose.bones["wrist.L"].head)
        return float(np.linalg.norm(head - true_wrist))

    before = wrist_error()
    empty.location = tuple(true_wrist)  # the user drags the wrist to where it is on the scan
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    scan.select_set(True)
    rig.select_set(True)
    bpy.context.view_layer.objects.active = rig
    assert bpy.ops.shert.refit_body() == {"FINISHED"}
    after = wrist_error()
    print(f"\nwrist error before refit {100 * before:.1f} cm, after {100 * after:.2f} cm")
    assert before > 0.10 and after < 0.02, (before, after)
    assert np.allclose(np.array(rig.matrix_world)[:3, 3], offset)  # refitted in place
    assert rig["shert_fit_score"] < 1.5
    bpy.data.objects.remove(empty)
