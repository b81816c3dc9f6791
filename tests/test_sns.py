"""Tests of semantic- and normal-based sampling (shert_addon/core/registration/sns.py)."""
import numpy as np
import pytest

from shert_addon.core.registration import sns, targets
from shert_addon.devkit.sns_bench import uv_sphere


@pytest.fixture(scope="module")
def template():
    """Unit UV sphere (30 rings x 60 segments) with exact radial normals."""
    P, F = uv_sphere(30, 60)
    return P, P.copy(), F


def sphere_target(radius, flip=False, keep=None, oriented=True):
    V, F = uv_sphere(200, 400, radius)
    if keep is not None:
        F = F[keep(V[F].mean(axis=1))]
    if flip:
        F = F[:, ::-1]
    return targets.MeshTarget(V, F, oriented=oriented)


def settings(**kw):
    base = dict(query_range=0.1, t_connect=10)
    base.update(kw)
    return sns.SNSSettings(**base)


def run(target, P, N, F, **kw):
    return sns.run_sns(target, P, N, P, N, F, settings(**kw))


# ------------------------------------------------------------------ mesh targets

def test_cast_single_triangle():
    tgt = targets.MeshTarget(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    o = np.array([[0.2, 0.2, 1.0], [0.2, 0.2, -2.0], [2.0, 2.0, 1.0]])
    d = np.array([[0, 0, -1.0], [0, 0, 1.0], [0, 0, -1.0]])
    t, face, n = tgt.cast(o, d)
    assert np.allclose(t[:2], [1.0, 2.0]) and np.isinf(t[2])
    assert face.tolist() == [0, 0, -1]
    assert np.allclose(n[:2], [0, 0, 1])  # CCW from +z -> +z normal
    t, face, _ = tgt.cast(o, d, max_dist=1.5)
    assert face.tolist() == [0, -1, -1]


def test_sphere_inside_target(template):
    P, N, F = template
    res = run(sphere_target(1.05), P, N, F)
    assert res.vertex_valid.all() and not res.hole_mask.any() and res.face_keep.all()
    assert np.abs(res.displacement - 0.05).max() < 1e-4
    assert np.allclose(np.linalg.norm(res.positions, axis=1), 1.05, atol=1e-4)
    assert {"sample", "cull_posed", "cull_star", "components", "total"} <= set(res.timings)


def test_sphere_outside_target_negative_d(template):
    P, N, F = template
    res = run(sphere_target(0.95), P, N, F)
    assert res.vertex_valid.all()
    assert np.abs(res.displacement + 0.05).max() < 1e-4


def test_cap_cut_gives_holes(template):
    P, N, F = template
    res = run(sphere_target(1.05, keep=lambda c: c[:, 2] < 0.7), P, N, F)
    z = P[:, 2]
    assert res.hole_mask[z > 0.75].all()
    assert res.vertex_valid[z < 0.6].all()
    assert np.all(res.displacement[res.hole_mask] == 0)
    assert np.allclose(res.positions[res.hole_mask], P[res.hole_mask])


def test_target_beyond_range(template):
    P, N, F = template
    res = run(sphere_target(1.5), P, N, F)
    assert res.hole_mask.all() and not res.face_keep.any()
    res = run(sphere_target(1.5), P, N, F, query_range=0.6)
    assert res.vertex_valid.all()


def test_query_range_from_height(template):
    P, _, _ = template
    assert sns.SNSSettings().range_for(P) == pytest.approx(0.1 / 1.7 * 2.0)
    assert sns.SNSSettings().range_for(P, height=1.7) == pytest.approx(0.1)
    assert sns.SNSSettings(query_range=0.3).range_for(P) == 0.3


def test_cast_mask(template):
    P, N, F = template
    mask = P[:, 0] > 0.2
    _, d, valid = sns.sample_along_normals(sphere_target(1.05), P, N, 0.1, cast_mask=mask)
    assert np.array_equal(valid, mask)
    assert np.all(d[~mask] == 0) and np.abs(d[mask] - 0.05).max() < 1e-4


def test_normal_agreement_rejects_inward_surface(template):
    P, N, F = template
    inward = sphere_target(1.05, flip=True)
    _, _, valid = sns.sample_along_normals(inward, P, N, 0.1, normal_agreement=0.0)
    assert not valid.any()
    _, d, valid = sns.sample_along_normals(inward, P, N, 0.1, normal_agreement=None)
    assert valid.all() and np.abs(d - 0.05).max() < 1e-4
    unoriented = sphere_target(1.05, flip=True, oriented=False)
    _, _, valid = sns.sample_along_normals(unoriented, P, N, 0.1, normal_agreement=0.0)
    assert valid.all()


def test_normal_agreement_picks_correct_side():
    """Plane at z=0 (normal +z): a -z-facing surface 2 cm above (e.g. the far side
    of a neighbouring limb) is nearer than the +z-facing one 3 cm below."""
    quad = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    up = np.array([[0, 1, 2], [0, 2, 3]])
    V = np.concatenate([quad + [0, 0, -0.03], quad + [0, 0, 0.02]])
    tgt = targets.MeshTarget(V, np.concatenate([up, up[:, ::-1] + 4]))
    P = np.array([[0.1, 0.2, 0.0], [-0.3, 0.1, 0.0]])
    N = np.tile([0.0, 0.0, 1.0], (2, 1))
    _, d, valid = sns.sample_along_normals(tgt, P, N, 0.1, normal_agreement=0.0)
    assert valid.all() and np.allclose(d, -0.03, atol=1e-6)
    _, d, _ = sns.sample_along_normals(tgt, P, N, 0.1, normal_agreement=None)
    assert np.allclose(d, 0.02, atol=1e-6)


# ------------------------------------------------------------------ implicit targets

def sphere_sdf(radius):
    return lambda x: np.linalg.norm(x, axis=1) - radius


@pytest.mark.parametrize("radius", [1.05, 0.95])
def test_implicit_callable(template, radius):
    P, N, _ = template
    _, d, valid = sns.sample_along_normals(targets.ImplicitTarget(sphere_sdf(radius), step=0.01),
                                           P, N, 0.1)
    assert valid.all()
    assert np.abs(d - (radius - 1.0)).max() < 1e-4  # linear along radial rays


def test_sdf_grid_trilinear_exact_for_linear():
    h = 0.1
    g = np.stack(np.meshgrid(*[np.arange(12) * h - 0.5] * 3, indexing="ij"), -1)
    f = lambda x: x[..., 0] + 2 * x[..., 1] - 3 * x[..., 2] + 0.5
    grid = targets.SDFGrid(f(g), origin=[-0.5, -0.5, -0.5], spacing=h)
    q = np.random.default_rng(1).uniform(-0.5, 0.5, (200, 3))
    assert np.allclose(grid(q), f(q), atol=1e-5)


def test_implicit_grid(template):
    P, N, F = template
    h = 0.02
    ax = np.arange(-1.3, 1.3 + h / 2, h)
    g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1)
    grid = targets.SDFGrid(np.linalg.norm(g, axis=-1) - 1.05, origin=[ax[0]] * 3, spacing=h)
    tgt = targets.ImplicitTarget(grid)
    assert tgt._step(0.1) == h
    res = sns.run_sns(tgt, P, N, P, N, F, settings())
    assert res.vertex_valid.all()
    assert np.abs(res.displacement - 0.05).max() < 0.25 * h


def test_implicit_without_sign_change(template):
    """Unsigned distance: no crossing, fall back to the sample of smallest |f|."""
    P, N, _ = template
    step = 0.01
    tgt = targets.ImplicitTarget(lambda x: np.abs(np.linalg.norm(x, axis=1) - 1.05), step=step)
    _, d, valid = sns.sample_along_normals(tgt, P, N, 0.1, normal_agreement=None)
    assert valid.all() and np.abs(d - 0.05).max() <= step / 2 + 1e-6
    _, _, valid = sns.sample_along_normals(targets.ImplicitTarget(sphere_sdf(1.5), step=step),
                                           P, N, 0.1)
    assert not valid.any()


def test_implicit_normal_agreement(template):
    P, N, _ = template
    inside_out = targets.ImplicitTarget(lambda x: 1.05 - np.linalg.norm(x, axis=1), step=0.01)
    _, _, valid = sns.sample_along_normals(inside_out, P, N, 0.1, normal_agreement=0.0)
    assert not valid.any()


# ------------------------------------------------------------------ culling

def soup(tris):
    tris = np.asarray(tris, float)
    return tris.reshape(-1, 3), np.arange(len(tris) * 3).reshape(-1, 3)


TRI = np.array([[0, 0, 0], [1, 0, 0], [0.5, 0.8, 0]])


def test_cull_faces_hand_built():
    T, F = soup([TRI + [2 * i, 0, 0] for i in range(8)])
    S = T.copy() + [0, 0, 0.01]
    S[[3, 4]] = S[[4, 3]]                                          # 1: flipped
    c = S[6:9].mean(axis=0)
    S[6:9] = c + np.sqrt(5.0) * (S[6:9] - c)                       # 2: area x5
    S[11] = S[9] + 0.05 * (S[11] - S[9])                           # 3: sliver
    S[13:15] = S[12]                                               # 4: degenerate
    S[15:18] = c + np.sqrt(2.5) * (S[15:18] - c) + [8, 0, 0]       # 5: area x2.5, kept
    S[20] += [0, 0, 0.3]                                           # 6: tilted, kept
    valid = np.ones(len(S), bool)
    valid[22] = False                                              # 7: invalid vertex
    keep = sns.cull_faces(T, S, F, valid)
    assert keep.tolist() == [True, False, False, False, False, True, True, False]
    assert sns.cull_faces(T, S, F, valid, t_area=6.0)[2]
    assert not sns.cull_faces(T, S, F, valid, t_angle=0.2)[6]


def test_cull_edge_ratio_relative():
    sliver = np.array([[0, 0, 0], [1, 0, 0], [0.5, 0.2, 0]])       # ratio ~ 1.86
    long_sliver = np.array([[0, 0, 0], [1, 0, 0], [0.05, 0.05, 0]])  # ratio ~ 14
    T, F = soup([sliver, long_sliver, long_sliver])
    S = T.copy()
    S[8] = [0.01, 0.01, 0]                                         # ratio ~ 70: stretched 5x
    valid = np.ones(len(S), bool)
    assert sns.cull_faces(T, S, F, valid).tolist() == [True, True, False]
    absolute = sns.cull_faces(T, S, F, valid, edge_ratio_relative=False)
    assert absolute.tolist() == [True, False, False]


def test_relative_edge_rule_keeps_uv_sphere_pole_slivers(template):
    P, N, F = template
    target = sphere_target(1.05)
    assert run(target, P, N, F).vertex_valid.all()
    res = run(target, P, N, F, edge_ratio_relative=False)
    assert res.hole_mask[np.argmax(P[:, 2])]                       # pole fan culled
    assert res.vertex_valid[np.abs(P[:, 2]) < 0.5].all()


def test_canonical_culling(template):
    """Star normals scrambled on the cap z > 0.5: only the star-space culling
    sees the distortion there."""
    P, N, F = template
    NS = N.copy()
    cap = P[:, 2] > 0.5
    rnd = np.random.default_rng(0).normal(size=(cap.sum(), 3))
    NS[cap] = rnd / np.linalg.norm(rnd, axis=1, keepdims=True)
    target = sphere_target(1.09)
    s = settings()
    assert sns.run_sns(target, P, N, P, NS, F, settings(cull_canonical=False)).vertex_valid.all()
    res = sns.run_sns(target, P, N, P, NS, F, s)
    assert res.hole_mask[cap].mean() > 0.3
    assert res.vertex_valid[P[:, 2] < 0.3].all()


# ------------------------------------------------------------------ components

def grid_mesh(nx, ny, offset=0):
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    a = (i * (ny + 1) + j).ravel()
    b, c, d = a + ny + 1, a + 1, a + ny + 2
    return np.concatenate([np.stack([a, b, c], 1), np.stack([c, b, d], 1)]) + offset


def test_remove_small_components():
    big = grid_mesh(20, 15)                       # 600 faces
    small = grid_mesh(10, 5, offset=big.max() + 1)  # 100 faces
    F = np.concatenate([big, small])
    keep = np.ones(len(F), bool)
    adj = sns.FaceAdjacency(F)
    for a in (None, adj):
        out = sns.remove_small_components(F, keep, 500, adjacency=a)
        assert out[:600].all() and not out[600:].any()
    # components are counted among kept faces only
    cut = keep.copy()
    col = np.tile(np.repeat(np.arange(20), 15), 2)  # grid column of each big face
    cut[:600][col == 10] = False                     # halves of 300 and 270 faces
    for a in (None, adj):
        assert sns.remove_small_components(F, cut, 250, adjacency=a).sum() == 570
        out = sns.remove_small_components(F, cut, 280, adjacency=a)
        assert out.sum() == 300 and out[:600][col < 10].all()
        assert not sns.remove_small_components(F, cut, 301, adjacency=a).any()


def test_components_need_shared_edge():
    F = np.array([[0, 1, 2], [0, 3, 4], [5, 6, 7], [6, 5, 8]])  # 0-1 share a vertex only
    keep = np.ones(4, bool)
    for a in (None, sns.FaceAdjacency(F)):
        out = sns.remove_small_components(F, keep, 2, adjacency=a)
        assert out.tolist() == [False, False, True, True]


# ------------------------------------------------------------------ pipeline

def test_template_reuse_matches_fresh_build(template):
    P, N, F = template
    target = sphere_target(1.05, keep=lambda c: c[:, 0] < 0.6)
    fresh = run(target, P, N, F)
    tpl = sns.SNSTemplate(F, P, N)
    P2 = P.copy()
    reused = sns.run_sns(target, P2, N, settings=settings(), template=tpl)
    assert np.array_equal(fresh.face_keep, reused.face_keep)
    assert np.allclose(fresh.displacement, reused.displacement)
    assert np.array_equal(fresh.hole_mask, ~fresh.vertex_valid)
    assert reused.timings["template"] >= 0
    with pytest.raises(ValueError):
        sns.run_sns(target, P, N)


def _grid(n=20, h=0.01):
    """A flat (n x n)-vertex grid in z = 0 (spacing h m), CCW faces seen from +z."""
    x, y = np.meshgrid(np.arange(n) * h, np.arange(n) * h, indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None]).ravel()
    F = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    return V, F


def test_distortion_detects_a_constructed_fold_and_a_stretch():
    from shert_addon.core.mesh_ops import distorted_face_mask, face_pairs, vertex_normals

    V, F = _grid()
    pairs = face_pairs(F)
    assert not distorted_face_mask(V, V + [0, 0, 0.003], F, pairs).any()  # a rigid offset is no shard
    # a fold: one column of vertices pushed far along the normal makes a sharp ridge, folding
    # the faces beside it over their neighbours; a sheared row stretches its edges
    folded = V.copy()
    col = np.isclose(V[:, 0], 0.10)
    folded[col, 2] += 0.05
    mask = distorted_face_mask(V, folded, F, pairs)
    touched = col[F].any(axis=1)
    assert mask[touched].mean() > 0.5 and not mask[~touched & ~(np.abs(V[F][:, :, 0] - 0.10) < 0.015).any(1)].any()
    gentle = V.copy()
    gentle[:, 2] = 0.02 * np.sin(V[:, 0] * 10)  # a smooth wave: neither stretched 3x nor folded
    assert not distorted_face_mask(V, gentle, F, pairs).any()
    flipped = V.copy()
    flipped[F[50]] = flipped[F[50]][[0, 2, 1]]  # swap two vertices of one face: it turns over
    assert distorted_face_mask(V, flipped, F, pairs)[50]
    assert vertex_normals(V, F).shape == V.shape


def test_sns_sends_folded_shards_to_completion():
    """A target folded like an accordion over a strip (columns alternately 12.5 mm above and
    below a flat 1 cm grid): each face alone passes the paper's culling (tilt 68 deg < 2 rad,
    area ratio 2.7 < 3, edge ratio < 3), but neighbours fold over each other. The fold test
    makes their vertices holes; the flat rest is kept."""
    V, F = _grid(30)
    N = np.tile([0.0, 0.0, 1.0], (len(V), 1))
    col = np.round(V[:, 0] / 0.01).astype(int)
    strip = (col >= 10) & (col <= 20)
    target_v = V + (0.002 + np.where(strip, np.where(col % 2 == 0, 0.0125, -0.0125), 0.0))[:, None] * N
    target_v[:, 1] += 1e-4  # keep rays off the target's vertices and edges (the y = 0 row misses)
    tpl = sns.SNSTemplate(F, V, N, V, N)
    target = targets.MeshTarget(target_v, F)
    settings = dict(query_range=0.05, t_connect=0, cull_canonical=False)
    on = sns.run_sns(target, settings=sns.SNSSettings(**settings), template=tpl)
    off = sns.run_sns(target, settings=sns.SNSSettings(**settings, t_stretch=None), template=tpl)
    inside = strip[F].all(axis=1)
    interior = ((V[F][:, :, :2] > 0.005) & (V[F][:, :, :2] < 0.285)).all(axis=(1, 2))  # rays at the rims miss
    near = (col >= 9) & (col <= 21)  # the strip and the ring of vertices its shard faces reach
    flat = ~near[F].any(axis=1) & interior
    assert off.face_keep[inside].mean() > 0.9  # the classic culling keeps the accordion
    assert on.face_keep[inside].mean() < 0.1 and off.face_keep[flat].all() and on.face_keep[flat].all()


def test_large_ray_batches_split_over_threads_give_the_same_hits(monkeypatch):
    V, F = uv_sphere(200, 400)
    target = targets.MeshTarget(V, F)
    rng = np.random.default_rng(0)
    o = rng.normal(size=(120_000, 3))
    o *= rng.uniform(0.85, 1.15, (len(o), 1)) / np.linalg.norm(o, axis=1, keepdims=True)  # near the unit sphere
    d = rng.normal(size=(120_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    monkeypatch.setattr(targets, "_CAST_THREADS", 2)
    split = target.cast(o, d, max_dist=0.2)
    monkeypatch.setattr(targets, "_CAST_THREADS", 1)
    whole = target.cast(o, d, max_dist=0.2)
    assert (split[1] >= 0).mean() > 0.2
    for a, b in zip(split, whole):
        np.testing.assert_array_equal(a, b)


def test_outlier_shard_holes_are_narrower_and_fill_without_folds():
    """A ridge on a flat target (one column of the target 3 cm up, the rest 2 mm): the faces
    beside it are shards. "rings" makes every vertex of those faces a hole (three columns);
    "outliers" only the ridge column, whose displacement stands out. Both holes filled
    biharmonically (completion's fill) leave no shard, and the narrower one keeps the flat
    sampled columns beside the ridge as sampled."""
    from shert_addon.core.mesh_ops import distorted_face_mask, face_pairs, uniform_laplacian
    from shert_addon.core.registration.completion import smooth_fill

    V, F = _grid(30)
    N = np.tile([0.0, 0.0, 1.0], (len(V), 1))
    col = np.round(V[:, 0] / 0.01).astype(int)
    target_v = V + np.where(col == 15, 0.03, 0.002)[:, None] * N
    target_v[:, 1] += 1e-4  # keep rays off the target's vertices and edges
    tpl = sns.SNSTemplate(F, V, N, V, N)
    target = targets.MeshTarget(target_v, F)
    base = dict(query_range=0.05, t_connect=0, cull_canonical=False)
    rings = sns.run_sns(target, settings=sns.SNSSettings(**base), template=tpl)
    narrow = sns.run_sns(target, settings=sns.SNSSettings(**base, shard_holes="outliers"), template=tpl)
    row = np.round(V[:, 1] / 0.01).astype(int)
    interior = (np.minimum(col, row) > 1) & (np.maximum(col, row) < 28)  # rays at the rims miss
    assert rings.hole_mask[interior & (col == 14)].all()  # the sampled column beside the ridge lost
    assert narrow.hole_mask[interior & (col == 15)].all()  # the ridge itself is still a hole
    assert not narrow.hole_mask[interior & (col != 15)].any()
    assert narrow.hole_mask[interior].sum() < rings.hole_mask[interior].sum() / 2
    pairs, lap = face_pairs(F), uniform_laplacian(F, len(V))
    for res in (rings, narrow):
        rim = np.where(interior, res.displacement, 0.002)  # the plane where the rims' rays miss
        d = smooth_fill(lap, rim, res.vertex_valid & interior | ~interior)
        filled = V + d[:, None] * N
        assert not distorted_face_mask(V, filled, F, pairs).any()
        assert np.abs(d[interior] - 0.002).max() < 1e-6  # the ridge is gone, the plane redone
