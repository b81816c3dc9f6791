"""The faster fit (issue 26): stages that stop when the energy stops falling, nearest-first
correspondences (the same pairs as before), skinned normals, the left/right assignment
scored at once (the same choice), and a clustered copy of a large scan fitted as the scan."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from shert_addon.core.fitting import clustering, diff_body, fit_body
from shert_addon.core.fitting import keypoints as kp
from shert_addon.core.fitting.optimise import FitState, Objective, StageSettings, skinned_normals
from shert_addon.core.fitting.priors import joint_indices
from shert_addon.core.mesh_ops import vertex_normals
from shert_addon.devkit.subjects import make_subject


@pytest.fixture(scope="module")
def subject(anny_body):
    return make_subject(anny_body, seed=5, scan_triangles=30_000)


def _objective(body, subject):
    from shert_addon.core.metrics.measures import sample_surface
    from shert_addon.core import mesh_ops

    v, f = subject.scan.vertices, subject.scan.faces
    pts, face = sample_surface(v, f, 6000, 0)
    return Objective(diff_body(body), pts, mesh_ops.face_normals(v, f)[face])


def _true_state(body, subject):
    p = subject.params
    return FitState(np.eye(3), np.zeros(3), np.asarray(p.pose.translation, float), p.pose.rotations.copy(),
                    np.asarray(p.shape, float).copy())


def test_a_stage_stops_when_its_energy_stops_falling(anny_body, subject):
    """From the true body the energy has nothing left to lose: with ``stop`` the stage ends at
    its third refresh instead of running all its steps, and ends no worse than the full run;
    without ``stop`` every step is taken."""
    obj = _objective(anny_body, subject)
    cfg = dict(iters=60, n_points=3000, sigma_cm=2.0, bones=1, shape=True, n_body=2000, lr=0.3)
    obj.steps = 0
    full = obj.run(_true_state(anny_body, subject), StageSettings(**cfg))
    assert obj.steps == 60
    obj.steps, obj.history = 0, []
    short = obj.run(_true_state(anny_body, subject), StageSettings(**cfg, stop=0.02))
    assert obj.steps < 30, obj.steps
    assert len(obj.history) == obj.steps // 5 + 1
    assert short.energy <= 1.1 * full.energy + 0.05


def test_a_falling_energy_keeps_its_stage_running(anny_body, subject):
    """A start 6 cm off keeps falling, so a stage with ``stop`` takes (nearly) all its steps."""
    obj = _objective(anny_body, subject)
    start = _true_state(anny_body, subject)
    start.t = start.t + [0.06, 0.0, 0.03]
    obj.steps = 0
    out = obj.run(start, StageSettings(iters=30, n_points=3000, sigma_cm=6.0, n_body=2000, lr=1.0, stop=0.005))
    assert obj.steps >= 25
    assert np.linalg.norm(out.t - _true_state(anny_body, subject).t) < 0.04


def test_nearest_first_correspondences_are_the_eight_nearest_rule(anny_body, subject):
    """Scan -> body: the first of the 8 nearest body vertices whose normal agrees; asked for
    only where the nearest one's does not: the same pairs as asking all 8 everywhere."""
    obj = _objective(anny_body, subject)
    posed = anny_body.pose(subject.params.shape, subject.params.pose).vertices
    sub = np.arange(0, anny_body.n_vertices, 3)
    x, nb = posed[sub], vertex_normals(posed, anny_body.faces)[sub]
    pts, pn = obj.points[:3000], -obj.normals[:3000]  # some normals flipped: many retries
    pn[::2] *= -1
    (has, bi), (vi, sp, sn) = obj.correspond(x, nb, pts, pn, gate_cm=4.0)
    _, idx = cKDTree(x).query(pts, k=8)
    ok = np.einsum("pd,pkd->pk", pn, nb[idx]) > 0.2
    want = np.flatnonzero(ok.any(1))
    np.testing.assert_array_equal(has, want)
    np.testing.assert_array_equal(bi, idx[want, np.argmax(ok[want], 1)])
    d, j = obj.tree.query(x, k=1)
    good = np.flatnonzero((d < 0.04) & (np.einsum("nd,nd->n", nb, obj.normals[j]) > 0.5))
    np.testing.assert_array_equal(vi, good)
    np.testing.assert_array_equal(sp, obj.points[j[good]])


def test_skinned_normals_follow_the_posed_mesh(anny_body, subject):
    """Rest normals turned by the blended bone transforms: within a few degrees of the posed
    mesh's own normals almost everywhere."""
    db = diff_body(anny_body)
    shape, rot = subject.params.shape, subject.params.pose.rotations
    sub = np.arange(0, anny_body.n_vertices, 2)
    tape = db.pose(shape, rot, sub=sub)
    n = skinned_normals(tape, vertex_normals(db.rest(shape)[0], db.faces)[sub])
    exact = vertex_normals(db.pose(shape, rot).vertices, db.faces)[sub]
    cos = np.einsum("nd,nd->n", n, exact)
    assert np.median(cos) > np.cos(np.radians(3)) and np.mean(cos > np.cos(np.radians(20))) > 0.97


def test_side_assignment_scored_at_once_picks_what_the_loop_picked():
    """The vectorised left/right assignment equals a brute-force loop over the assignments."""
    rng = np.random.default_rng(1)
    views = kp.ring_views(rng.normal(size=(50, 3)) + [0, 0, 1], 6, 256)
    pts = rng.normal(size=(33, 3)) * 0.3 + [0, 0, 1]
    for _ in range(5):
        dets, truth = [], []
        for v in views:
            px = v.project(pts) + rng.normal(size=(33, 2))
            swap = bool(rng.random() < 0.5)
            if swap:
                for l, r in kp.MP_JOINTS.values():
                    px[[l, r]] = px[[r, l]]
            dets.append(np.c_[px, rng.uniform(0.6, 1.0, 33)])
            truth.append(swap)
        got = kp.resolve_sides(views, dets)
        assert [g ^ got[0] for g in got] == [t ^ truth[0] for t in truth]


def test_cluster_mesh_stays_on_the_surface():
    """A clustered sphere has far fewer triangles, every vertex within the cell's diagonal of
    the sphere, and its orientation kept; a small mesh is passed through untouched."""
    from shert_addon.core import mesh_ops
    from shert_addon.devkit.sns_bench import uv_sphere

    v, f = uv_sphere(120, 240)
    h = clustering.cell_size(v, f, len(f) // 10)
    cv, cf = clustering.cluster_mesh(v, f, h)
    assert len(cf) < len(f) // 5
    assert np.abs(np.linalg.norm(cv, axis=1) - 1.0).max() < np.sqrt(3) * h
    outward = np.einsum("fd,fd->f", mesh_ops.face_normals(cv, cf), cv[cf].mean(1))
    assert np.mean(outward > 0) > 0.99
    same_v, same_f, note = clustering.fit_copy(v, f, max_faces=len(f))
    assert same_v is v and note is None


def test_clustered_copy_fits_like_the_scan(anny_body, subject, monkeypatch):
    """A scan prepared whole and as a clustered copy of a third of its triangles: the same
    frame, samples on the same surface (within the cell's diagonal) and the same energy of
    the true body (within 5 %); the copy's fit is within the fit's target of the truth."""
    from shert_addon.core.fitting import initialise

    v, f = subject.scan.vertices, subject.scan.faces
    whole = initialise.prepare(v, f)
    monkeypatch.setattr(initialise, "fit_copy", lambda a, b: clustering.fit_copy(a, b, len(f) // 3))
    copy = initialise.prepare(v, f)
    assert len(copy.faces) < 0.5 * len(f) and any("clustered copy" in n for n in copy.notes)
    assert copy.frame.units == whole.frame.units and copy.frame.up == whole.frame.up
    h = clustering.cell_size(v, f, len(f) // 3)
    assert whole.point_tree.query(copy.points)[0].max() < np.sqrt(3) * h + 0.01
    energies = [Objective(diff_body(anny_body), s.points, s.normals).evaluate(_true_state(anny_body, subject))
                for s in (whole, copy)]
    assert abs(energies[1] - energies[0]) < 0.05 * energies[0] + 0.05, energies
    res = fit_body(v, f, anny_body, keypoints="none")
    assert any("clustered copy" in w for w in res.warnings)
    ji = joint_indices(anny_body)
    truth = anny_body.pose(subject.params.shape, subject.params.pose).joints[ji]
    fitted = res.frame.invert(anny_body.pose(res.params.shape, res.params.pose).joints[ji])
    assert np.linalg.norm(fitted - truth, axis=1).mean() < 0.03


def test_scouting_drops_far_starts_and_the_others_run_as_if_never_paused(anny_body, subject):
    """``Objective.stage`` paused at a refresh and resumed gives ``run``'s state bit for bit, even
    with another start's stage run in between; the scouting's pruning keeps a start near the
    best and drops one far above it."""
    from shert_addon.core import fitting

    cfg = StageSettings(iters=30, n_points=1000, sigma_cm=6.0, n_body=1500, lr=2.0)
    near = _true_state(anny_body, subject)
    far = _true_state(anny_body, subject)
    far.t = far.t + [0.0, 0.0, 0.4]  # 40 cm up: a start the scan does not support
    whole = _objective(anny_body, subject).run(near, cfg)
    obj = _objective(anny_body, subject)
    a, b = obj.stage(near, cfg), obj.stage(far, cfg)
    e_near, e_far = fitting._advance(a, fitting.SCOUT_PRUNE_AT), fitting._advance(b, fitting.SCOUT_PRUNE_AT)
    assert e_far > fitting.SCOUT_PRUNE_RATIO * e_near  # the far start would be dropped there
    fitting._finish(b)
    resumed = fitting._finish(a)
    for x, y in ((resumed.delta, whole.delta), (resumed.t, whole.t), (resumed.rotations, whole.rotations)):
        np.testing.assert_array_equal(x, y)
    assert resumed.energy == whole.energy
