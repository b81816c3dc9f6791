"""Issue 26, fourth pass: the follow step made cheap, bit for bit the same registration.

The cheap paths (answers kept per vertex, the shard test on the faces that move, one
symbolic factorisation per free set, the final test on the vertices whose masks it can
change) against the plain ones they replace, and the scan's one exact index shared by the
follow step and the metrics."""
import numpy as np
import pytest
import scipy.sparse as sp

from grid_mesh import grid
from shert_addon.core.metrics import measures as metrics
from shert_addon.core.mesh_ops import uniform_laplacian, vertex_adjacency
from shert_addon.core.registration import follow, follow_closest as fc, follow_solve, sparse_solve
from shert_addon.core.registration.follow import FollowSettings, follow_scan
from shert_addon.core.registration.targets import MeshTarget, index_builds


@pytest.fixture(scope="module")
def plane():
    v, f = grid(30)
    adj = vertex_adjacency(f, len(v))
    return v, f, adj, uniform_laplacian(f, len(v), adj)


def fold_scan():
    """A scan 1 cm above with a V fold 2 cm deep (the pull-back engages) and a step (casts miss)."""
    sv, sf = grid(200, size=0.3, z=0.01)
    sv[:, :2] -= 0.05
    sv[:, 2] = 0.01 - 0.02 * np.clip(1 - np.abs(sv[:, 0] - 0.1) / 0.015, 0, None) + np.where(sv[:, 1] > 0.12, 0.008, 0)
    return sv, sf


def run_closest(plane, scan):
    v, f, adj, lap = plane
    movable = v[:, 1] < 0.16  # a part of the grid: the free sets and their faces are subsets
    on_scan = v[:, 0] < 0.02  # anchors (the edge held)
    return fc.follow_closest(v, v + [0, 0, -0.012], f, scan, True, movable, on_scan, v, lap, adj,
                             FollowSettings(closest_max_turn=1.0), counted=v[:, 0] < 0.2)


def plain_paths(monkeypatch):
    """The follow step as it was: every answer asked afresh, every face tested, each system
    assembled and factored afresh, the first phase's casts redone."""
    nearest = fc.ExactScanPoints.nearest
    monkeypatch.setattr(fc.ExactScanPoints, "nearest", lambda self, p, reach=np.inf, keys=None, bound=None:
                        nearest(self, p, reach))
    monkeypatch.setattr(fc.ShardTest, "around", lambda self, touching: (np.arange(self.faces_t.shape[1]), self))
    monkeypatch.setattr(follow_solve, "_faces_touching", lambda faces, vertices, n: np.arange(len(faces)))

    def fresh(self, target, weight):
        a = (sp.diags(weight + 1e-9) + self._b).tocsc()
        return sparse_solve.solve_spd(a, follow_solve._column(weight, target) * target)

    monkeypatch.setattr(follow_solve.SmoothSolve, "__call__", fresh)
    monkeypatch.setattr(follow._Casts, "__call__", lambda self, rows, d: follow._hits(
        self.target, self.template[rows] + d[rows, None] * self.normals[rows], self.normals[rows], self.s))


def test_the_cheap_closest_phase_is_the_plain_one_bit_for_bit(plane, monkeypatch):
    target = MeshTarget(*fold_scan())
    out, on, fig = run_closest(plane, target)
    assert fig["closest_pulled_back_faces"] > 0 and fig["closest_moved"] > 100 and on.sum() > 100
    plain_paths(monkeypatch)
    out_p, on_p, fig_p = run_closest(plane, (target.vertices, target.faces))  # an index of its own, as before
    np.testing.assert_array_equal(out, out_p)
    np.testing.assert_array_equal(on, on_p)
    assert fig == fig_p


def test_the_cheap_first_phase_is_the_plain_one_bit_for_bit(plane, monkeypatch):
    v, f, adj, lap = plane
    n = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    sv, sf = grid(60, size=0.3)
    sv[:, :2] -= 0.05
    sv[:, 2] = np.where(sv[:, 0] > 0.1, 0.025, 0.0) + np.where(sv[:, 1] > 0.12, 0.01, 0.0)
    args = (v, n, np.zeros(len(v)), f, MeshTarget(sv, sf), v[:, 1] < 0.15, lap, adj, FollowSettings(max_turn=1.0))
    d, on, fig = follow_scan(*args)
    assert fig["pulled_back_faces"] > 0 and fig["moved"] > 100
    plain_paths(monkeypatch)
    d_p, on_p, fig_p = follow_scan(*args)
    np.testing.assert_array_equal(d, d_p)
    np.testing.assert_array_equal(on, on_p)
    assert fig == fig_p


def test_answers_are_kept_per_position_and_provably_far_points_skipped():
    """A point asked again at the same position is not queried again; one moved is. With a
    bound, points whose every nearby site covers nothing that near are not queried, and the
    points within the bound get the exact index's answer."""
    sv, sf = fold_scan()
    target = MeshTarget(sv, sf)
    exact = fc.ExactScanPoints(target, n_keys=500)
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(0.0, 0.2, 500), rng.uniform(0.0, 0.2, 500), rng.uniform(-0.02, 0.04, 500)])
    keys = np.arange(500)
    first = exact.nearest(p, 0.03, keys)
    asked = exact.queried
    again = exact.nearest(p, 0.03, keys)
    assert exact.queried == asked and all(np.array_equal(a, b) for a, b in zip(first, again))
    p2 = p.copy()
    p2[:10, 2] += 1e-3
    near = np.isfinite(fc.ExactScanPoints(target).nearest(p2[:10], 0.03)[0]).sum()
    exact.nearest(p2, 0.03, keys)
    assert near > 0 and exact.queried == asked + near
    d, q, normal = metrics.target_index(target).query(p)
    bounded = fc.ExactScanPoints(target).nearest(p, 0.03, bound=0.002)
    within = d <= 0.002
    assert 10 < within.sum() < 400
    np.testing.assert_array_equal(bounded[0][within], d[within])
    np.testing.assert_array_equal(bounded[1][within], q[within])
    assert np.isinf(bounded[0][d > 0.02]).all()
    keep = metrics.target_index(target).may_lie_within(p, 0.002)
    assert keep[within].all() and (~keep).sum() > 0.5 * len(p)


def test_one_factorisation_per_pattern_gives_the_fresh_solves_bits():
    rng = np.random.default_rng(1)
    m = sp.random(300, 300, density=0.02, random_state=2, format="csr")
    b = (m.T @ m + sp.eye(300)).tocsr()
    solver = sparse_solve.SamePatternSolver()
    for k in range(3):
        a = (sp.diags(rng.uniform(0.0, 2.0, 300)) + b).tocsc()
        rhs = rng.normal(size=(300, 3))
        np.testing.assert_array_equal(solver.solve(a, rhs), sparse_solve.solve_spd(a, rhs))
    other = (sp.eye(300) * 2.0).tocsc()  # another pattern: factored afresh
    np.testing.assert_allclose(solver.solve(other, np.ones(300)), 0.5)


def test_the_scan_index_is_built_once_for_the_follow_step_and_the_metrics(plane):
    """The follow step's exact index is the target's (``metrics.measures.target_index``); the
    metrics against the scan reuse it (only the result's own index is built) and give the
    figures a fresh float64 index gives, to 1e-6 cm."""
    sv, sf = fold_scan()
    target = MeshTarget(sv, sf)
    before = index_builds().get("closest_point_index", 0)
    out, on, _ = run_closest(plane, target)
    assert index_builds().get("closest_point_index", 0) == before + 1
    v, f = plane[0], plane[1]
    shared = metrics.registration_metrics(out, f, sv, sf, ~on, n_points=5000, gt_index=metrics.target_index(target))
    assert index_builds().get("closest_point_index", 0) == before + 2  # + the result's
    fresh = metrics.registration_metrics(out, f, sv, sf, ~on, n_points=5000)
    assert shared.keys() == fresh.keys()
    for key in ("p2s_cm", "p2s_result_to_gt_cm", "chamfer_cm", "chamfer_cm_outside_holes"):
        assert abs(shared[key] - fresh[key]) < 1e-6, key
    assert shared["hole_fraction"] == fresh["hole_fraction"]
