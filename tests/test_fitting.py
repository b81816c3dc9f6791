"""Automatic body fitting (shert_addon.core.fitting): differentiable body, fits of
synthetic scans (rotated, rescaled, with a floor, partial) and refusals of non-people."""
from __future__ import annotations

import numpy as np
import pytest

from shert_addon.core.body.base import Pose
from shert_addon.core.fitting import FitError, fit_body
from shert_addon.core.fitting.diff_body import DiffBody, rotvec_to_matrix_grad
from shert_addon.core.fitting.priors import PosePrior, joint_indices
from shert_addon.core.body.lbs import rotvec_to_matrix
from shert_addon.devkit.subjects import make_subject

JOINT_TARGET_CM = 3.0


@pytest.fixture(scope="module")
def subject(anny_body):
    return make_subject(anny_body, seed=2, scan_triangles=60_000)


def _joint_error_cm(body, subject, result, raw_from_metric=lambda p: p, scale=1.0, joints=None) -> np.ndarray:
    """(K,) cm between true posed joints (mapped like the scan) and the fitted ones (mapped back)."""
    ji = joint_indices(body) if joints is None else joints
    truth = raw_from_metric(body.pose(subject.params.shape, subject.params.pose).joints[ji])
    fitted = result.frame.invert(body.pose(result.params.shape, result.params.pose).joints[ji])
    return np.linalg.norm(truth - fitted, axis=1) * scale * 100.0


def _random_pose(body, seed):
    rng = np.random.default_rng(seed)
    shape = body.default_shape() + (rng.uniform(-0.3, 0.3, len(body.shape_names)) if body.name == "anny"
                                    else rng.normal(size=len(body.shape_names)))
    return shape, Pose(rng.normal(scale=0.3, size=(body.n_bones, 3)), rng.normal(scale=0.5, size=3))


@pytest.mark.parametrize("model", ["anny", "smplx"])
def test_diff_body_poses_as_the_model_and_its_gradients_are_exact(model, anny_body, smplx_body, monkeypatch):
    """DiffBody's vertices and heads equal BodyModel.pose; its hand-written gradients of a
    random linear functional equal central differences in shape, rotations and translation
    (shape: with the rest frames' orientations held, which by design carry no gradient). The
    float64 basis: 1e-6 differences of float32 products are noise (float32: ``test_fit_sixth``)."""
    import sys
    monkeypatch.setattr(sys.modules[DiffBody.__module__], "BASIS_FLOAT32", False)
    body = anny_body if model == "anny" else smplx_body
    shape, pose = _random_pose(body, 3)
    db = DiffBody(body)
    ref = body.pose(shape, pose)
    sub = np.arange(0, body.n_vertices, 7)
    tape = db.pose(shape, pose.rotations, pose.translation, sub=sub)
    assert np.abs(tape.vertices - ref.vertices[sub]).max() < 1e-6
    assert np.abs(tape.world_heads - ref.joints).max() < 1e-9
    assert np.abs(db.pose(shape, pose.rotations, pose.translation).vertices - ref.vertices).max() < 1e-6
    rng = np.random.default_rng(0)
    g_x, g_h = rng.normal(size=tape.vertices.shape), rng.normal(size=tape.world_heads.shape)

    def scalar(s, r, t):
        out = db.pose(s, r, t, sub=sub)
        return float((out.vertices * g_x).sum() + (out.world_heads * g_h).sum())

    g_shape, g_rot, g_t = db.backward(tape, g_x, g_h)
    rest, held = db.rest, tape.rest_rot
    db.rest = lambda s, sub=None: (*rest(s, sub)[:2], held, rest(s, sub)[3])  # orientations held
    eps = 1e-6
    bones = [0, 1, body.bone_index(body.hip_bones[0]), body.n_bones - 1]
    for k in range(len(shape)):
        d = np.eye(len(shape))[k] * eps
        num = (scalar(shape + d, pose.rotations, pose.translation) - scalar(shape - d, pose.rotations, pose.translation)) / (2 * eps)
        assert abs(num - g_shape[k]) < 1e-4 * (1 + abs(num)), (k, num, g_shape[k])
    for j in bones:
        for a in range(3):
            d = np.zeros_like(pose.rotations)
            d[j, a] = eps
            num = (scalar(shape, pose.rotations + d, pose.translation)
                   - scalar(shape, pose.rotations - d, pose.translation)) / (2 * eps)
            assert abs(num - g_rot[j, a]) < 1e-4 * (1 + abs(num)), (j, a, num, g_rot[j, a])
    for a in range(3):
        d = np.eye(3)[a] * eps
        num = (scalar(shape, pose.rotations, pose.translation + d) - scalar(shape, pose.rotations, pose.translation - d)) / (2 * eps)
        assert abs(num - g_t[a]) < 1e-4 * (1 + abs(num))


def test_shape_gradient_moves_every_phenotype_from_its_default(anny_body):
    """anny's default phenotypes (0.5) sit on hat anchors: each must still get a gradient (the
    neighbouring hats' slopes), or a fit that starts there can never move it (a bug once: muscle
    and weight stayed 0.5 in every fit)."""
    db = DiffBody(anny_body)
    shape = anny_body.default_shape()
    tape = db.pose(shape, np.zeros((anny_body.n_bones, 3)))
    g_x = np.random.default_rng(4).normal(size=tape.vertices.shape)
    g_shape = db.backward(tape, g_x)[0]
    assert np.all(g_shape != 0), dict(zip(anny_body.shape_names, g_shape))


def test_rotvec_jacobian_and_prior_gradient():
    rng = np.random.default_rng(1)
    for scale in (1e-5, 0.4, 2.5):  # the series branch near zero, and the closed form
        rv = rng.normal(size=(4, 3)) * scale
        r, dr = rotvec_to_matrix_grad(rv)
        assert np.abs(r - rotvec_to_matrix(rv)).max() < 1e-12
        num = np.stack([(rotvec_to_matrix(rv + 1e-6 * e) - rotvec_to_matrix(rv - 1e-6 * e)) / 2e-6 for e in np.eye(3)], 1)
        assert np.abs(dr - num).max() < 1e-8


def test_pose_prior_gradient(anny_body):
    prior = PosePrior(anny_body)
    rot = np.random.default_rng(2).normal(scale=1.2, size=(anny_body.n_bones, 3))  # some beyond their limits
    e, g = prior.energy(rot)
    j = int(np.flatnonzero(prior.limit > 0)[0])
    for a in range(3):
        d = np.zeros_like(rot)
        d[j, a] = 1e-6
        num = (prior.energy(rot + d)[0] - prior.energy(rot - d)[0]) / 2e-6
        assert abs(num - g[j, a]) < 1e-5 * (1 + abs(num))
    assert np.all(g[prior.limit == 0] == 0)


def test_fit_known_pose(anny_body, subject):
    res = fit_body(subject.scan.vertices, subject.scan.faces, anny_body)
    err = _joint_error_cm(anny_body, subject, res)
    assert err.mean() < JOINT_TARGET_CM, err
    assert err.max() < 8.0, err
    assert res.frame.units == "m" and res.frame.up == "Z"
    assert res.score < 1.5 and not any("poor" in w for w in res.warnings), res.warnings
    assert set(res.timings) >= {"prepare", "hypotheses", "coarse", "fine", "total"}
    # params reproduce the body the fit found (root rotation + translation folded in)
    assert res.params.body_model == "anny" and res.params.pose.rotations.shape == (anny_body.n_bones, 3)


def test_fit_rotated_mm_scan(anny_body, subject):
    rz = np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])  # now facing +Y
    to_raw = lambda p: (p @ rz.T + np.array([0.3, -0.2, 0.1])) * 1000.0  # noqa: E731
    res = fit_body(to_raw(subject.scan.vertices), subject.scan.faces, anny_body)
    assert res.frame.units == "mm" and any("mm" in n for n in res.frame.notes)
    err = _joint_error_cm(anny_body, subject, res, to_raw, scale=0.001)
    assert err.mean() < JOINT_TARGET_CM, err
    frames = anny_body.rest_frames(res.params.shape)
    from shert_addon.core.body.lbs import rotvec_to_matrix

    world = frames[0, :3, :3] @ rotvec_to_matrix(res.params.pose.rotations[0]) @ frames[0, :3, :3].T
    assert (world @ np.array([0.0, -1.0, 0.0]))[1] > 0.9  # the fitted body faces +Y


def _grid(n: int, size: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A flat square (size m) of 2 n^2 triangles at height z, normal +Z."""
    u = np.linspace(-size / 2, size / 2, n + 1)
    x, y = np.meshgrid(u, u, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None]
    a, b, c, d = i, i + n + 1, i + n + 2, i + 1
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return v, f


def _cube(size: float) -> tuple[np.ndarray, np.ndarray]:
    v = (np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) - 0.5) * size
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


@pytest.mark.parametrize("kind", ["cube", "plane", "points", "tiny"])
def test_refuses_non_people(anny_body, kind):
    if kind == "cube":
        v, f = _cube(1.0)
        match = "not look like one person"
    elif kind == "plane":
        v, f = _grid(20, 2.0, 0.0)
        match = "flat plane"
    elif kind == "points":
        v, f = np.random.default_rng(0).normal(size=(500, 3)), np.zeros((0, 3), int)
        match = "point cloud"
    else:
        v, f = _cube(0.05)
        match = "units"
    with pytest.raises(FitError, match=match) as info:
        fit_body(v, f, anny_body)
    assert "\n" not in str(info.value)


def test_refuses_two_people(anny_body, subject):
    v, f = subject.scan.vertices, subject.scan.faces
    two_v = np.concatenate([v, v + np.array([1.0, 0.0, 0.0])])
    two_f = np.concatenate([f, f + len(v)])
    with pytest.raises(FitError, match="several people"):
        fit_body(two_v, two_f, anny_body)


def test_floor_plane_removed(anny_body, subject):
    gv, gf = _grid(40, 3.0, subject.scan.vertices[:, 2].min() - 0.004)
    v = np.concatenate([subject.scan.vertices, gv])
    f = np.concatenate([subject.scan.faces, gf + len(subject.scan.vertices)])
    res = fit_body(v, f, anny_body)
    assert any("floor" in n for n in res.frame.notes), res.frame.notes
    assert _joint_error_cm(anny_body, subject, res).mean() < JOINT_TARGET_CM


def test_partial_upper_body(anny_body, subject):
    v, f = subject.scan.vertices, subject.scan.faces
    z = v[:, 2]
    keep = (z[f] > z.min() + 0.5 * np.ptp(z)).all(axis=1)
    used = np.unique(f[keep])
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    res = fit_body(v[used], remap[f[keep]], anny_body)
    assert any("partial scan" in w for w in res.warnings), res.warnings
    upper = np.array([anny_body.bone_index(b) for b in ("neck01", "head", "upperarm01.L", "upperarm01.R",
                                                       "lowerarm01.L", "lowerarm01.R", "spine01")])
    err = _joint_error_cm(anny_body, subject, res, joints=upper)
    assert err.mean() < 5.0, err


def test_landmarks_checked(anny_body, subject):
    with pytest.raises(FitError, match="unknown landmark"):
        fit_body(subject.scan.vertices, subject.scan.faces, anny_body, landmarks={"nose_tip": np.zeros(3)})


def test_landmarks_pull_joints(anny_body, subject):
    truth = anny_body.pose(subject.params.shape, subject.params.pose).joints
    names = ("wrist.L", "wrist.R")
    lm = {n: truth[anny_body.bone_index(n)] for n in names}
    res = fit_body(subject.scan.vertices, subject.scan.faces, anny_body, landmarks=lm)
    fitted = anny_body.pose(res.params.shape, res.params.pose).joints
    for n in names:
        assert np.linalg.norm(fitted[anny_body.bone_index(n)] - lm[n]) < 0.03


def test_own_adam_matches_torch_optim_step_for_step():
    """The fit's numpy Adam gives torch.optim.Adam + LambdaLR's iterates (torch is only the
    reference here: the fit never imports it)."""
    torch = pytest.importorskip("torch")
    from shert_addon.core.fitting.optimise import Adam

    rng = np.random.default_rng(0)
    a0, b0 = rng.normal(size=(5, 3)), rng.normal(size=4)
    lam = lambda i: 1.0 - 0.7 * i / 30  # noqa: E731
    a, b = a0.copy(), b0.copy()
    ours = Adam([(a, 0.03), (b, 0.01)], lam)
    for _ in range(30):  # e = sum a^4 + 3 sum cos b + sum a * sum b
        ours.step([4 * a ** 3 + b.sum(), -3 * np.sin(b) + a.sum()])
    ta, tb = torch.tensor(a0, requires_grad=True), torch.tensor(b0, requires_grad=True)
    opt = torch.optim.Adam([{"params": [ta], "lr": 0.03}, {"params": [tb], "lr": 0.01}])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lam)
    for _ in range(30):
        e = (ta ** 4).sum() + 3 * torch.cos(tb).sum() + ta.sum() * tb.sum()
        opt.zero_grad()
        e.backward()
        opt.step()
        sched.step()
    np.testing.assert_allclose(a, ta.detach().numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(b, tb.detach().numpy(), rtol=1e-10, atol=1e-12)


def test_self_contact_is_flagged_by_name(anny_body):
    """A hand laid on the belly is named; a body at rest touches nothing."""
    from shert_addon.core.body import Pose
    from shert_addon.core.fitting.quality import self_contacts
    from shert_addon.core.body.limbs import vertex_limbs

    b = anny_body
    limb, names = vertex_limbs(b.bone_names, b.skin_indices, b.skin_weights)
    posed = b.pose(b.default_shape(), Pose.zero(b.n_bones)).vertices
    assert self_contacts(posed, limb, names) == {}
    hand = np.flatnonzero(limb == names.index("left hand"))
    torso = np.flatnonzero(limb < 0)
    belly = torso[np.argsort(posed[torso, 1])[:300]]  # the front-most torso vertices
    moved = posed.copy()
    moved[hand] = posed[belly[np.arange(len(hand)) % len(belly)]] + [0.0, -0.005, 0.0]  # 5 mm in front of the belly
    assert self_contacts(moved, limb, names) == {"left hand": "torso"}


def test_hand_closure_follows_fists_and_open_hands(anny_body):
    """A scan with closed fists gets curled fingers; an open-handed scan keeps them open."""
    from shert_addon.core.fitting.hands import fit_hand_closure
    from shert_addon.devkit.realistic import fist_pose
    from shert_addon.devkit.subjects import random_params

    b = anny_body
    open_params = random_params(b, 3)
    fists = fist_pose(b, open_params)
    for scan_params, expect_closed in ((fists, True), (open_params, False)):
        scan = b.pose(scan_params.shape, scan_params.pose).vertices
        fitted, closure = fit_hand_closure(b, open_params, scan, b.faces)
        assert set(closure) == {"hand.L", "hand.R"}
        if expect_closed:
            assert min(closure.values()) >= 0.75, closure
            finger = b.bone_index("finger3-2.L")
            assert fitted.pose.rotations[finger, 0] > 0.8
        else:
            assert max(closure.values()) == 0.0, closure
            np.testing.assert_array_equal(fitted.pose.rotations, open_params.pose.rotations)


def test_hand_search_turns_the_wrist_and_the_forearm_to_a_turned_fist(anny_body):
    """A scan whose fists are turned at the wrist and carried a few cm off by the forearm gets
    the turn and the closure; the fitted hand lay beside it (the far points of dressed 100001)."""
    from shert_addon.core.fitting.hands import fit_hand_closure
    from shert_addon.devkit.realistic import fist_pose
    from shert_addon.devkit.subjects import random_params

    b = anny_body
    start = random_params(b, 3)
    rot = np.asarray(fist_pose(b, start).pose.rotations, dtype=np.float64).copy()
    rot[b.bone_index("wrist.L")] += [0.5, 0.0, 0.3]
    rot[b.bone_index("lowerarm01.L")] += [0.0, 0.0, 0.25]
    truth = type(start)(start.body_model, start.shape, type(start.pose)(rot, start.pose.translation))
    scan = b.pose(truth.shape, truth.pose).vertices
    record = {}
    fitted, closure = fit_hand_closure(b, start, scan, b.faces, record=record)
    hand = np.flatnonzero(np.array(b.part_labels)[np.asarray(b.vertex_part)] == "hand.L")
    err = lambda p: np.linalg.norm(b.pose(p.shape, p.pose).vertices[hand] - scan[hand], axis=1).mean()  # noqa: E731
    assert err(start) > 0.03 and err(fitted) < 0.4 * err(start), (err(start), err(fitted))
    assert closure["hand.L"] >= 0.75 and record["hand.L"]["wrist_deg"] > 10 and record["hand.L"]["gain_mm"] > 2
