"""Fit <-> SNS alternation: the refit to SNS pairs, the rounds in register_scan, the rig update."""

import numpy as np
import pytest

from shert_addon.core.fitting import diff_body
from shert_addon.core.fitting.priors import joint_bones as joint_bones_of, joint_indices
from shert_addon.core.fitting.refit import refit_to_pairs
from shert_addon.core.inputs.params import BodyParams, Pose
from shert_addon.core.registration.pipeline import RegistrationSettings
from shert_addon.core.registration.rounds import MIN_MOVE_CM
from shert_addon.core.inputs.scan import ScanData
from shert_addon.devkit.subjects import make_subject, random_params
from shert_addon.services.registration import build_report, register_scan


def _perturbed(body, params: BodyParams) -> BodyParams:
    """The left arm swung off, the body shifted 3 cm sideways: a fit off by a few cm."""
    rot = params.pose.rotations.copy()
    rot[body.bone_index("upperarm01.L")] += [0.0, 0.0, 0.25]
    rot[body.bone_index("lowerarm01.L")] += [0.2, 0.0, 0.0]
    return BodyParams(params.body_model, params.shape.copy(), Pose(rot, params.pose.translation + [0.03, 0.0, 0.0]))


def _joint_error_cm(body, a: BodyParams, b: BodyParams) -> float:
    ji = joint_indices(body)
    ja, jb = body.pose(a.shape, a.pose).joints[ji], body.pose(b.shape, b.pose).joints[ji]
    return float(np.linalg.norm(ja - jb, axis=1).mean() * 100.0)


def test_refit_pulls_a_misfitted_body_to_clothed_pairs(anny_body):
    """Pairs 1.5 cm outside the true body (clothing): the refit corrects pose and position
    without inflating the body onto the clothes (the per-bone offsets take the clothing)."""
    body = anny_body
    truth = random_params(body, 11)
    posed = body.pose(truth.shape, truth.pose)
    from shert_addon.core.mesh_ops import vertex_normals

    normals = vertex_normals(posed.vertices, body.faces)
    labels = np.array([body.part_labels[k] for k in body.vertex_part])
    idx = np.flatnonzero(~np.char.startswith(labels.astype(str), "hand"))[::2]
    points = posed.vertices[idx] + 0.015 * normals[idx]
    start = _perturbed(body, truth)
    refined, info = refit_to_pairs(diff_body(body), start, idx, points, normals[idx])
    before, after = _joint_error_cm(body, start, truth), _joint_error_cm(body, refined, truth)
    assert after < 0.4 * before, (before, after)
    assert abs(body.height(refined.shape) - body.height(truth.shape)) < 0.01
    assert info["start_cm"] > 1.5


@pytest.fixture(scope="module")
def misfit(anny_body):
    subject = make_subject(anny_body, seed=5, scan_triangles=60_000)
    return subject, _perturbed(anny_body, subject.params)


def test_rounds_grow_the_covered_surface_and_are_reported(anny_body, anny_subtemplate, misfit):
    subject, start = misfit
    scan = ScanData(subject.scan.vertices, subject.scan.faces)
    plain = register_scan(scan, anny_subtemplate, start, RegistrationSettings(), texture_resolution=None).result
    assert plain.refit == [] and plain.params is start
    alt = register_scan(scan, anny_subtemplate, start, RegistrationSettings(refit_rounds=2),
                        texture_resolution=None).result
    kept = [r for r in alt.refit if r["kept"]]
    assert kept and 1 <= len(alt.refit) <= 2
    assert alt.hole_fraction < plain.hole_fraction - 0.01
    assert _joint_error_cm(anny_body, alt.params, subject.params) < 0.6 * _joint_error_cm(anny_body, start,
                                                                                          subject.params)
    assert "round1_refit_s" in alt.timings and "sns_s" in alt.timings
    report = build_report(alt, len(scan.faces), (scan.vertices, scan.faces), "scan", n_points=5000)
    assert report["refit"] == alt.refit


def test_blender_rig_takes_the_refined_pose(addon, anny_body, misfit):
    """Register in Blender with refit rounds: the armature is re-posed to the refined
    parameters, so the result (bound to it) sits on the scan."""
    from shert_addon.blender import mesh as bmesh
    from shert_addon.services import scene

    subject, start = misfit
    rig = scene.posed_body_rig("anny", "", start)
    scan_obj = bmesh.new_mesh_object("scan", subject.scan.vertices, subject.scan.faces)
    obj, result = scene.register_objects(scan_obj, rig, RegistrationSettings(refit_rounds=1),
                                         texture=scene.TextureOptions(enabled=False))
    assert any(r["kept"] for r in result.refit)
    now = scene.rig_params(rig)
    np.testing.assert_allclose(now.pose.rotations, result.params.pose.rotations, atol=1e-5)
    np.testing.assert_allclose(now.shape, result.params.shape, atol=1e-6)
    deformed = bmesh.mesh_arrays(obj, evaluated=True)["vertices"]  # posed by the armature (rig at the origin)
    assert np.abs(deformed - result.posed_vertices).max() < 1e-3


def test_a_pass_completes_as_register_and_its_refit_pairs_are_sns_hits(anny_subtemplate, misfit):
    """``Registrar.sample`` then ``completed()`` is ``register``, bit for bit; a round that
    does not complete the pass refits to its own pairs at their SNS hits: the completed
    result's, and the vertices its shard repair moves past ``REPAIRED_M``."""
    from shert_addon.core.registration.pipeline import REPAIRED_M, Registrar
    from shert_addon.core.registration.targets import MeshTarget

    subject, start = misfit
    target = MeshTarget(subject.scan.vertices, subject.scan.faces)
    reg = Registrar(anny_subtemplate)
    whole = reg.register(target, start)
    sampled = reg.sample(target, start)
    pairs, points, normals = sampled.refit_pairs()
    done = sampled.completed()
    assert sampled.completed() is done  # completed once
    np.testing.assert_array_equal(done.posed_vertices, whole.posed_vertices)
    np.testing.assert_array_equal(done.completed_mask, whole.completed_mask)
    old_pairs, old_points, old_normals = done.refit_pairs()
    # the completed result leaves out what its shard repair moved past REPAIRED_M (such a vertex
    # is filled, not sampled); the rest are the pass's pairs, the repair's small moves included
    # (a vertex the fill frees but leaves within 1e-6 m of its SNS value is a pair there too)
    assert np.isin(old_pairs, pairs).all() and len(old_pairs) >= 0.7 * len(pairs), sampled.parts
    at = np.searchsorted(pairs, old_pairs)
    np.testing.assert_allclose(old_normals, normals[at], atol=1e-12)
    assert np.linalg.norm(old_points - points[at], axis=1).max() <= REPAIRED_M + 1e-6
    far = np.linalg.norm(done.posed_vertices[pairs] - points, axis=1) > REPAIRED_M + 1e-6
    assert far.any() and not np.isin(pairs[far], old_pairs).any()


def test_the_refit_on_every_kth_pair_lands_where_all_pairs_do(anny_body):
    """``max_pairs``: the refit on every k-th pair (the rounds' ``MAX_PAIRS``) corrects the
    misfit as the refit on all of them does, and says how far it moved the body."""
    body = anny_body
    truth = random_params(body, 11)
    posed = body.pose(truth.shape, truth.pose)
    from shert_addon.core.mesh_ops import vertex_normals

    normals = vertex_normals(posed.vertices, body.faces)
    idx = np.arange(0, body.n_vertices, 3)
    start = _perturbed(body, truth)
    whole, info_all = refit_to_pairs(diff_body(body), start, idx, posed.vertices[idx], normals[idx])
    some, info = refit_to_pairs(diff_body(body), start, idx, posed.vertices[idx], normals[idx], max_pairs=1500)
    assert info["pairs_used"] <= 1500 < info_all["pairs_used"] == len(idx)
    assert _joint_error_cm(body, some, truth) < 0.4 * _joint_error_cm(body, start, truth)
    assert _joint_error_cm(body, some, whole) < 0.3
    assert abs(info["moved_cm"] - info_all["moved_cm"]) < 0.3 * info_all["moved_cm"] and info["moved_cm"] > 1.0
    same, still = refit_to_pairs(diff_body(body), truth, idx, posed.vertices[idx], normals[idx], max_pairs=1500)
    # at the truth the prior's pull alone moves it, by less than the rounds' MIN_MOVE_CM
    assert still["moved_cm"] < MIN_MOVE_CM and _joint_error_cm(body, same, truth) < 0.2


class _Pass:
    """A stand-in for a ``SampledPass``: the body posed by ``params``, its pairs at ``truth``."""

    def __init__(self, subtemplate, params, truth, hole_fraction):
        from types import SimpleNamespace

        body = subtemplate.body
        self.subtemplate, self.params, self.hole_fraction = subtemplate, params, hole_fraction
        self.timings = {"total_s": 0.0}
        posed = body.pose(truth.shape, truth.pose)
        from shert_addon.core.mesh_ops import vertex_normals

        self._pairs = np.arange(0, body.n_vertices, 3)
        self._points = posed.vertices[self._pairs]
        self._normals = vertex_normals(posed.vertices, body.faces)[self._pairs]
        self._done = SimpleNamespace(timings={}, refit=[], params=params)

    def refit_pairs(self):
        return self._pairs, self._points, self._normals

    def completed(self, progress=None):
        return self._done


def test_a_covered_scan_keeps_its_rounds_when_the_refit_moves_the_body(anny_body, anny_subtemplate):
    """The rounds on a scan the first SNS covers (>= ``skip_coverage``) stop only when the
    refit barely moves the body: coverage says nothing of the joints (realistic 3002 and 3005
    cover 91-95 % and their rounds take 0.09-0.43 cm off the joint error). A misfit body is
    refit and sampled again; the body at its pairs is left as it is, the first pass kept."""
    from shert_addon.core.registration.rounds import alternate

    truth = random_params(anny_body, 11)
    calls = []

    def sample(p):
        calls.append(p)
        return _Pass(anny_subtemplate, p, truth, 0.04)

    misfit = _Pass(anny_subtemplate, _perturbed(anny_body, truth), truth, 0.05)
    ran = alternate(misfit, sample, 1, None, skip_coverage=0.9)
    assert len(calls) == 1 and ran.refit[0]["round"] == 1 and ran.refit[0]["kept"]
    assert ran.refit[0]["moved_cm"] > 1.0 and "round1_refit_s" in ran.timings
    assert _joint_error_cm(anny_body, calls[0], truth) < 0.4 * _joint_error_cm(anny_body, misfit.params, truth)
    fitted = _Pass(anny_subtemplate, truth, truth, 0.05)
    skipped = alternate(fitted, sample, 2, None, skip_coverage=0.9)
    assert len(calls) == 1 and skipped is fitted._done and skipped.params is truth  # not sampled, params untouched
    assert len(skipped.refit) == 1 and "covers" in skipped.refit[0]["skipped"] and skipped.refit[0]["moved_cm"] < 0.2
    # refit_always (no coverage policy): the same fitted pass goes through its round
    again = alternate(fitted, sample, 1, None, skip_coverage=None)
    assert len(calls) == 2 and again.refit[0]["round"] == 1


def test_the_rounds_refit_leaves_a_hood_on_the_scalp_out(anny_body, anny_subtemplate):
    """Pairs on the scalp lie on hair, hoods and hats, off the head by uneven depths: the
    rounds' refit leaves them out (``rounds.LEFT_OUT_PARTS``), so a hood standing off the back
    of the head does not tip it; the same refit on every pair does."""
    from shert_addon.core.registration.rounds import alternate, refit_pairs

    body = anny_body
    truth = random_params(body, 11)
    hood = _Pass(anny_subtemplate, truth, truth, 0.2)
    scalp = np.asarray(body.vertex_part)[hood._pairs] == body.part_labels.index("head")
    # the hood: the scalp's surface hangs 3 cm to one side (-y) of the head
    hood._points = hood._points + scalp[:, None] * np.array([0.0, -0.03, 0.0])
    pairs, _, _ = refit_pairs(hood)
    assert scalp.any() and np.array_equal(pairs, hood._pairs[~scalp])
    head = [list(joint_bones_of(body)).index(n) for n in ("head", "neck")]
    ran = alternate(hood, lambda p: _Pass(anny_subtemplate, p, truth, 0.19), 1, None)
    tipped, _ = refit_to_pairs(diff_body(body), truth, *hood.refit_pairs())
    ji = joint_indices(body)
    true_j = body.pose(truth.shape, truth.pose).joints[ji][head]

    def err(p):  # cm, the worse of the head and the neck
        return float(np.linalg.norm(body.pose(p.shape, p.pose).joints[ji][head] - true_j, axis=1).max() * 100)

    assert err(ran.params) < 0.5 * err(tipped) and err(tipped) > 0.5, (err(ran.params), err(tipped))
