"""Fine stages that carry Adam's moments from the stage before (issue 26, fourth pass): the
stage goes on from where the last one was heading instead of restarting at full rate."""
from __future__ import annotations

import numpy as np
import pytest

from shert_addon.core.fitting import diff_body
from shert_addon.core.fitting.optimise import FitState, Objective, StageSettings
from shert_addon.devkit.subjects import make_subject


@pytest.fixture(scope="module")
def setup(anny_body):
    from shert_addon.core import mesh_ops
    from shert_addon.core.metrics.measures import sample_surface

    subject = make_subject(anny_body, seed=5, scan_triangles=30_000)
    v, f = subject.scan.vertices, subject.scan.faces
    pts, face = sample_surface(v, f, 6000, 0)
    p = subject.params
    start = FitState(np.eye(3), np.zeros(3), np.asarray(p.pose.translation, float) + [0.02, 0.0, 0.01],
                     p.pose.rotations.copy(), np.asarray(p.shape, float).copy())
    return lambda: Objective(diff_body(anny_body), pts, mesh_ops.face_normals(v, f)[face]), start


def _two_stages(setup, carry: bool):
    make, start = setup
    obj = make()
    cfg = dict(n_points=3000, bones=1, shape=True, n_body=2000)
    first = obj.run(start, StageSettings(iters=20, sigma_cm=3.0, **cfg))
    obj.history = []
    second = obj.run(first, StageSettings(iters=10, sigma_cm=1.5, lr=0.6, carry=carry, **cfg))
    return obj, first, second


def test_a_carried_stage_takes_no_full_rate_first_steps(setup):
    """Restarted, Adam moves every free variable by its full rate at once and the energy
    jumps at the next refresh; carried, the stage starts from the first stage's moments and
    ends lower."""
    _, _, fresh = _two_stages(setup, carry=False)
    obj, first, carried = _two_stages(setup, carry=True)
    e = [h[2] for h in obj.history]
    assert e[1] < e[0] * 1.02, e  # no jump at the refresh after the first steps
    assert carried.energy < fresh.energy
    moved = lambda s: np.abs(s.rotations - first.rotations).max()  # noqa: E731
    assert moved(carried) < moved(fresh)


def test_nothing_to_carry_is_a_fresh_start(setup):
    """After a rigid evaluation (other variables) a carried stage starts as a restarted one: the
    same state, bit for bit; without ``carry`` nothing changes."""
    make, start = setup
    out = []
    for carry in (False, True):
        obj = make()
        obj.evaluate(start)
        out.append(obj.run(start, StageSettings(iters=10, n_points=3000, bones=1, shape=True, n_body=2000,
                                                carry=carry)))
    np.testing.assert_array_equal(out[0].rotations, out[1].rotations)
    np.testing.assert_array_equal(out[0].shape, out[1].shape)
    assert out[0].energy == out[1].energy
