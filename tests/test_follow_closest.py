"""Issue 23 item 4, third pass: the follow step's closest-point phase (follow_closest.py)."""
import numpy as np
import pytest

from grid_mesh import grid
from shert_addon.core.mesh_ops import face_normals, uniform_laplacian, vertex_adjacency
from shert_addon.core.registration.follow import FollowSettings, follow_scan
from shert_addon.core.registration.follow_closest import ShardTest, follow_closest
from shert_addon.core.registration.targets import MeshTarget


def scan_grid(z, n=50, flip=False):
    v, f = grid(n, size=0.3, z=z, flip=flip)
    v[:, :2] -= 0.05
    return v, f


@pytest.fixture(scope="module")
def plane():
    v, f = grid(30)
    adj = vertex_adjacency(f, len(v))
    return v, f, adj, uniform_laplacian(f, len(v), adj)


def closest(v, f, adj, lap, scan, start=None, movable=None, on_scan=None, rest=None, s=None):
    sv, sf = scan
    movable = np.ones(len(v), bool) if movable is None else movable
    return follow_closest(v, v if start is None else start, f, (sv, sf), True, movable,
                          np.zeros(len(v), bool) if on_scan is None else on_scan, v if rest is None else rest,
                          lap, adj, s or FollowSettings())


def test_the_closest_point_reaches_a_surface_the_normal_casts_miss(plane):
    """Cast along a template normal tilted 70 degrees, the scan 1.5 cm above lies 4.4 cm away
    (beyond the 3 cm reach): the first phase leaves every vertex a hole; its closest point is
    1.5 cm away and faces the same way: the second phase puts them on it, no face folded."""
    v, f, adj, lap = plane
    tilted = np.tile([np.sin(1.22), 0.0, np.cos(1.22)], (len(v), 1))
    scan = scan_grid(0.015)
    d, on1, _ = follow_scan(v, tilted, np.zeros(len(v)), f, MeshTarget(*scan), np.ones(len(v), bool), lap, adj)
    assert not on1.any() and np.abs(d).max() < 1e-9
    out, on2, fig = closest(v, f, adj, lap, scan)
    assert on2.mean() > 0.95 and fig["closest_moved"] > 0.95 * len(v)
    np.testing.assert_allclose(out[:, 2], 0.015, atol=1e-3)
    assert (face_normals(out, f)[:, 2] > 0.9).all() and not ShardTest(v, f)(out).any()


def test_a_target_across_a_thin_gap_or_claimed_by_another_part_is_rejected(plane):
    """The nearer sheet 1 cm below faces away (the other side of a thin sleeve): not taken,
    nothing moves. A sheet the right way up, already claimed by the vertices of a part 50 cm
    away in the rest pose (the other leg), is not taken either; unclaimed, it is."""
    v, f, adj, lap = plane
    out, on, fig = closest(v, f, adj, lap, scan_grid(-0.01, flip=True))
    assert not on.any() and np.abs(out - v).max() == 0.0
    # two "legs": this grid (free) and a copy already on the scan at z = 0.01, far apart at rest
    n = len(v)
    other, of = grid(30, z=0.01)
    both_v, both_f = np.concatenate([v, other]), np.concatenate([f, of + n])
    adj2 = vertex_adjacency(both_f, 2 * n)
    lap2 = uniform_laplacian(both_f, 2 * n, adj2)
    rest = np.concatenate([v, other + [0.5, 0.0, 0.0]])
    movable = np.arange(2 * n) < n
    out, on, fig = closest(both_v, both_f, adj2, lap2, scan_grid(0.01), movable=movable, on_scan=~movable,
                           rest=rest)
    assert not on[:n].any() and np.abs(out[:n] - v).max() == 0.0 and fig["closest_claimed"] > 0.9 * n
    near_rest = np.concatenate([v, other])
    out, on, _ = closest(both_v, both_f, adj2, lap2, scan_grid(0.01), movable=movable, on_scan=~movable,
                         rest=near_rest)
    assert on[:n].mean() > 0.9


def test_a_deep_fold_is_followed_without_flipped_faces_or_shards(plane):
    """The result sunk 1.2 cm under a scan with a V fold 2 cm deep and 3 cm wide (walls at
    53 degrees): the closest points on the two walls pull the vertices toward each other
    over the fold's bottom. With a 1 rad turn limit the pull-back engages; no face turns past
    it, none flips or is a shard, and the scan is reached almost everywhere."""
    v, f, adj, lap = plane
    sv, sf = scan_grid(0.01, n=200)
    sv[:, 2] = 0.01 - 0.02 * np.clip(1 - np.abs(sv[:, 0] - 0.1) / 0.015, 0, None)
    out, on, fig = closest(v, f, adj, lap, (sv, sf), start=v + [0, 0, -0.012], s=FollowSettings(closest_max_turn=1.0))
    assert fig["closest_pulled_back_faces"] > 0
    assert (face_normals(out, f)[:, 2] >= np.cos(1.0) - 1e-6).all()
    assert not ShardTest(v, f)(out).any()
    assert on.mean() > 0.85
    flat = np.abs(v[:, 0] - 0.1) > 0.03
    gap = np.abs(out[flat, 2] - 0.01)
    assert gap.max() < 3e-3 and np.median(gap) < 5e-4
