"""The farther cast where the cloth stands past SNS's range (core/registration/sns_reach.py)."""
import numpy as np

from shert_addon.core.mesh_ops import vertex_adjacency
from shert_addon.core.registration import sns, targets
from shert_addon.core.registration.sns_reach import ReachSettings, reach_further


def grid_mesh(nx, ny):
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    a = (i * (ny + 1) + j).ravel()
    b, c, d = a + ny + 1, a + 1, a + ny + 2
    return np.concatenate([np.stack([a, b, c], 1), np.stack([c, b, d], 1)])


def sheet(z0, slope, hole=None):
    """A 60 x 60 template sheet (1 cm cells, normals +z) and a plane z = z0 + slope x over it
    (``hole``: (x0, x1) cut out of the plane), SNS at a 5.9 cm range, and ``run`` for the reach."""
    n = 60
    x, y = np.meshgrid(np.linspace(0, 0.6, n + 1), np.linspace(0, 0.6, n + 1), indexing="ij")
    P = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    F = grid_mesh(n, n)
    N = np.tile([0.0, 0.0, 1.0], (len(P), 1))
    gx, gy = np.meshgrid(np.linspace(-0.2, 0.8, 101), np.linspace(-0.2, 0.8, 101), indexing="ij")
    tv = np.stack([gx.ravel(), gy.ravel(), z0 + slope * gx.ravel()], 1)
    tf = grid_mesh(100, 100)
    if hole is not None:
        cx = tv[tf][:, :, 0].mean(axis=1)
        tf = tf[~((cx > hole[0]) & (cx < hole[1]))]
    target = targets.MeshTarget(tv, tf)
    tpl = sns.SNSTemplate(F, P, N, P, N)
    first = sns.run_sns(target, settings=sns.SNSSettings(query_range=0.059), template=tpl)

    def run(cast, query_range):
        again = sns.run_sns(target, settings=sns.SNSSettings(query_range=query_range), template=tpl, cast_mask=cast)
        return again.displacement, again.vertex_valid

    return P, first, run, vertex_adjacency(F, len(P))


def test_cloth_past_the_range_is_reached_where_the_samples_lie_near_its_edge():
    """The plane rises from 4 to 10 cm off the sheet: SNS stops at x = 0.18 m (5.9 cm); the
    reach follows it 12 rings farther, on the plane exactly."""
    P, first, run, adj = sheet(0.04, 0.1)
    assert P[first.vertex_valid, 0].max() <= 0.19
    d, valid, count = reach_further(run, first.displacement, first.vertex_valid, adj, np.ones(len(P), bool), 0.059)
    assert count > 600 and P[valid, 0].max() >= 0.29 and valid[first.vertex_valid].all()
    assert np.abs(d - (0.04 + 0.1 * P[:, 0]))[valid].max() < 1e-5
    # only the parts it is given
    off = P[:, 0] < 0.22
    _, valid, _ = reach_further(run, first.displacement, first.vertex_valid, adj, off, 0.059)
    assert P[valid, 0].max() < 0.23


def test_a_hole_near_the_body_is_not_cast_farther():
    """The plane 1 cm off the sheet with a strip cut out: the samples around the strip lie near
    the body, not near the range's edge, so nothing is cast again (the hole stays a hole)."""
    P, first, run, adj = sheet(0.01, 0.0, hole=(0.25, 0.35))
    assert not first.vertex_valid[(P[:, 0] > 0.27) & (P[:, 0] < 0.33)].any()
    d, valid, count = reach_further(run, first.displacement, first.vertex_valid, adj, np.ones(len(P), bool), 0.059,
                                    ReachSettings())
    assert count == 0 and np.array_equal(valid, first.vertex_valid)
