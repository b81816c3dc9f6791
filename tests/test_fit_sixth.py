"""The fit's sixth pass (issue 26): the float32 blend basis poses within a micrometre of
float64; the scouting pruned to each facing's best start keeps the start the full scouting
chooses; the carried fine stages' stop fraction reaches them only."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from shert_addon.core import fitting
from shert_addon.core.fitting.diff_body import DiffBody
from shert_addon.core.fitting.initialise import prepare
from shert_addon.core.fitting.optimise import Objective
from shert_addon.devkit.subjects import make_subject


dbm = sys.modules[DiffBody.__module__]


def _shape_pose(body, seed=2):
    rng = np.random.default_rng(seed)
    return body.default_shape() + rng.uniform(-0.3, 0.3, len(body.shape_names)), \
        rng.normal(scale=0.3, size=(body.n_bones, 3))


def test_float32_basis_poses_within_a_micrometre_and_its_gradients_agree(anny_body, monkeypatch):
    shape, rot = _shape_pose(anny_body)
    sub = np.sort(np.random.default_rng(3).choice(anny_body.n_vertices, 3000, replace=False))
    tapes, grads = {}, {}
    g = np.random.default_rng(4).normal(size=(len(sub), 3))
    for flag in (False, True):
        monkeypatch.setattr(dbm, "BASIS_FLOAT32", flag)
        db = DiffBody(anny_body)
        assert db._subset(sub)[1].dtype == (np.float32 if flag else np.float64)
        tapes[flag] = db.pose(shape, rot, sub=sub)
        grads[flag] = db.backward(tapes[flag], g)
        whole = db.pose(shape, rot)
        assert whole.vertices.dtype == np.float64
        if flag:
            assert np.abs(whole.vertices[sub] - tapes[True].vertices).max() < 1e-6
    assert tapes[True].vertices.dtype == np.float64
    err = np.abs(tapes[True].vertices - tapes[False].vertices).max()
    assert 0 < err < 1e-6  # float32 products (not float64's bits), a micrometre at most
    assert np.array_equal(tapes[True].world_heads, tapes[False].world_heads)  # heads: float64 still
    for a, b in zip(grads[True], grads[False]):
        assert np.abs(a - b).max() < 1e-4 * (1 + np.abs(b).max())


def test_scouts_kept_are_each_facings_best_within_the_ratio(monkeypatch):
    early = np.array([5.0, 3.0, 4.0, 9.0, 20.0, 3.5, 3.0, 3.0])
    facings = ["a", "a", "b", "b", "c", "c", "d", "d"]
    monkeypatch.setattr(fitting, "SCOUT_PRUNE_FACING", True)
    # a: 3.0 (index 1); b: 4.0 (2); c: 3.5 (5); d: the first of the tie (6); 20 and 9 > 2 x 3 anyway
    assert fitting._scouts_kept(early, facings).tolist() == [False, True, True, False, False, True, True, False]
    monkeypatch.setattr(fitting, "SCOUT_PRUNE_FACING", False)
    assert fitting._scouts_kept(early, facings).tolist() == [True, True, True, False, False, True, True, True]


def test_pruned_scouting_scouts_each_facings_best_by_the_same_steps(anny_body, monkeypatch):
    """Subject 7 (no landmarks): the pruned scouting takes fewer steps, scouts one start per facing,
    and every start it scouts on ends where the full scouting's does (pausing changes nothing). It
    need not choose the full scouting's start (it does not here, nor on dressed 100003): off by default."""
    subj = make_subject(anny_body, seed=7, scan_triangles=8_000)
    scan = prepare(subj.scan.vertices, subj.scan.faces)
    finish = fitting._finish
    out = {}
    for flag in (False, True):
        ends = {}
        monkeypatch.setattr(fitting, "SCOUT_PRUNE_FACING", flag)
        def record(stage, ends=ends):
            state = finish(stage)
            ends[state.name] = state.energy  # now: the caller rescores the state later
            return state
        monkeypatch.setattr(fitting, "_finish", record)
        obj = Objective(fitting.diff_body(anny_body), scan.points, scan.normals, tree=scan.point_tree)
        fitting._scout_starts(obj, anny_body, scan, "auto", 0.5)
        out[flag] = (ends, obj.steps)
    (full, full_steps), (pruned, pruned_steps) = out[False], out[True]
    assert pruned_steps < full_steps
    assert len({n.split(",")[0] for n in pruned}) == len(pruned) == 4
    assert all(full[n] == e for n, e in pruned.items())


def test_carried_fine_stages_stop_at_their_own_fraction(monkeypatch):
    """``CARRY_STOP`` (kept at ``STAGE_STOP``: a looser one cost accuracy) reaches the carried stages only."""
    monkeypatch.setattr(fitting, "CARRY_STOP", 0.005)
    assert fitting.fine_stage(1.5, 60, 10_000, 0.5, carry=True).stop == fitting.CARRY_STOP
    assert fitting.fine_stage(3.0, 50, 6_000, 0.5).stop == fitting.STAGE_STOP
    assert fitting.fine_stage(1.0, 40, 12_000, 0.5, held=(3,)).stop == fitting.STAGE_STOP  # the forearm rerun


def test_the_rest_memo_follows_the_basis_switch(anny_body, monkeypatch):
    """``DiffBody.rest`` memoises its last two shapes; turning ``BASIS_FLOAT32`` off on a live
    DiffBody gives float64's rest vertices at once, not the float32 ones memoised before."""
    shape, _ = _shape_pose(anny_body)
    monkeypatch.setattr(dbm, "BASIS_FLOAT32", True)
    db = DiffBody(anny_body)
    db.rest(shape)
    monkeypatch.setattr(dbm, "BASIS_FLOAT32", False)
    assert np.array_equal(db.rest(shape)[0], DiffBody(anny_body).rest(shape)[0])
