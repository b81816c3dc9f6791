"""The per-forearm check of a fit (core/fitting/limbs.py): a forearm left off the scan is
turned back onto it; a forearm on the scan is left alone."""
import numpy as np

from shert_addon.core.body.base import Pose
from shert_addon.core.fitting import limbs
from shert_addon.core.inputs.params import BodyParams
from shert_addon.core.metrics.measures import sample_surface


def test_directions_and_turns():
    d = limbs.fibonacci_directions(200)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    assert abs(d.mean(axis=0)).max() < 0.02  # spread over the whole sphere
    a = np.array([0.0, 0.0, 1.0])
    b = np.vstack([d[:5], -a])
    turns = limbs.shortest_turns(a, b)
    assert np.allclose(np.einsum("cab,b->ca", turns, a), b, atol=1e-9)
    assert np.allclose(turns @ np.swapaxes(turns, 1, 2), np.eye(3), atol=1e-9)


def _bent(body, shape, side: str, angle: float) -> np.ndarray:
    """Rotations with the ``side`` elbow bent by ``angle`` (rad) about its local X axis, the arms down."""
    rot = np.zeros((body.n_bones, 3))
    for s, sign in ((".L", 1.0), (".R", -1.0)):
        rot[body.bone_index("upperarm01" + s)] = [0.0, 0.0, sign * 1.2]
    rot[body.bone_index("lowerarm01" + side)] = [angle, 0.0, 0.0]
    return rot


def _wrist(body, params, side):
    return body.pose(params.shape, params.pose).joints[body.bone_index("wrist" + side)]


def test_a_forearm_off_the_scan_is_turned_onto_it(anny_body):
    body = anny_body
    shape = body.default_shape().copy()
    true = BodyParams(body.name, shape, Pose(_bent(body, shape, ".L", 1.3), np.zeros(3)))
    posed = body.pose(shape, true.pose)
    points, _ = sample_surface(posed.vertices, body.faces, 6000, seed=1)
    start = BodyParams(body.name, shape, Pose(_bent(body, shape, ".L", 0.0), np.zeros(3)))
    assert np.linalg.norm(_wrist(body, start, ".L") - _wrist(body, true, ".L")) > 0.15  # a wrong limb
    new, info = limbs.check_forearms(body, start, points)
    assert set(info) == {".L"}  # the right forearm is on the scan: untouched
    assert info[".L"]["turn_deg"] > 40 and info[".L"]["off"] > limbs.MIN_OFF
    assert np.linalg.norm(_wrist(body, new, ".L") - _wrist(body, true, ".L")) < 0.04
    assert np.allclose(new.pose.rotations[body.bone_index("lowerarm01.R")], 0.0)
    # the fitted forearm on the scan already: nothing moves
    same, none = limbs.check_forearms(body, true, points)
    assert none == {} and np.allclose(same.pose.rotations, true.pose.rotations)


def test_a_held_bone_keeps_its_rotation_through_a_stage(anny_body):
    from shert_addon.core.fitting import diff_body, params_to_state
    from shert_addon.core.fitting.optimise import Objective, StageSettings

    body = anny_body
    shape = body.default_shape().copy()
    true = BodyParams(body.name, shape, Pose(_bent(body, shape, ".L", 1.0), np.zeros(3)))
    points, faces = sample_surface(body.pose(shape, true.pose).vertices, body.faces, 3000, seed=2)
    normals = np.zeros_like(points)
    normals[:, 2] = 1.0  # any: the test asks only which bones move
    obj = Objective(diff_body(body), points, normals, seed=0)
    start = params_to_state(body, BodyParams(body.name, shape, Pose(_bent(body, shape, ".L", 0.0), np.zeros(3))))
    held = body.bone_index("lowerarm01.L")
    cfg = dict(iters=3, n_points=1000, sigma_cm=3.0, bones=1, shape=False, n_body=2000)
    out = obj.run(start, StageSettings(**cfg, held=(held,)))
    assert np.allclose(out.rotations[held], start.rotations[held])
    assert not np.allclose(out.rotations[body.bone_index("lowerarm01.R")], start.rotations[body.bone_index("lowerarm01.R")])
    free = obj.run(start, StageSettings(**cfg))
    assert not np.allclose(free.rotations[held], start.rotations[held])


def test_the_forearm_check_names_smplx_bones_and_turns_its_forearm(smplx_body, monkeypatch):
    """The check reads SMPL-X's joint names (left_elbow turns the forearm, left_wrist the
    palm) and turns a SMPL-X forearm left off the scan back onto it."""
    body = smplx_body
    arm = limbs.arm_bones(body, ".L")
    assert arm["elbow"] == "left_elbow" and arm["wrist"] == "left_wrist"
    assert arm["held"] == ("left_shoulder", "left_elbow", "left_wrist")
    assert limbs.arm_bones(body, ".R")["elbow"] == "right_elbow"
    idx = limbs.forearm_vertices(body, ".L")
    assert len(idx) > 100 and not np.intersect1d(idx, limbs.forearm_vertices(body, ".R")).size
    # the fixture's made-up weights give the elbow joint the lower half of the upper arm too (the
    # nearest joint), so fewer of its "forearm" vertices leave the scan than a real model's do
    monkeypatch.setattr(limbs, "MIN_OFF", 0.5)
    shape = body.default_shape().copy()

    def bent(v):
        rot = np.zeros((body.n_bones, 3))
        rot[body.bone_index("left_elbow")] = v
        return BodyParams(body.name, shape, Pose(rot, np.zeros(3)))

    def wrist(p):
        return body.pose(p.shape, p.pose).joints[body.bone_index("left_wrist")]

    true, start = bent([0.0, 0.0, 1.5]), bent([0.0, 0.0, -1.0])
    points, _ = sample_surface(body.pose(shape, true.pose).vertices, body.faces, 6000, seed=1)
    assert np.linalg.norm(wrist(start) - wrist(true)) > 0.3
    new, info = limbs.check_forearms(body, start, points)
    assert set(info) == {".L"} and info[".L"]["turn_deg"] > 90
    assert np.linalg.norm(wrist(new) - wrist(true)) < 0.04
    same, none = limbs.check_forearms(body, true, points)  # on the scan already: nothing moves
    assert none == {}


def test_anny_arm_bones_are_the_forearm_checks_own(anny_body):
    arm = limbs.arm_bones(anny_body, ".R")
    assert arm["elbow"] == "lowerarm01.R" and arm["wrist"] == "wrist.R"
    assert arm["held"] == tuple(b + ".R" for b in limbs.HELD_FOREARM_BONES)
    # as before the SMPL-X map: the prefixes are matched on names stripped of their digits, so
    # "lowerarm01" never matches and anny's scored "forearm" is the palm (wrist, metacarpals)
    assert set(arm["forearm"]) == {"wrist.R"} | {f"metacarpal{k}.R" for k in range(1, 5)}
