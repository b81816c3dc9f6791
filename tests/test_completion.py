import numpy as np
import pytest

from shert_addon.core.registration.completion import (ClassicalCompleter, CompletionInput, CompletionSettings, part_mask, repair_shards, smooth_fill)
from shert_addon.core.mesh_ops import dilate_vertex_mask, uniform_laplacian, vertex_adjacency, vertex_normals


@pytest.fixture(scope="module")
def star(anny_subtemplate, anny_body):
    shape = anny_body.default_shape()
    v = anny_subtemplate.pose(shape, anny_body.star_pose(shape)).vertices
    return v, vertex_normals(v, anny_subtemplate.faces)


def blob_holes(vertices, n=12, radius=0.04, seed=0):
    rng = np.random.default_rng(seed)
    centres = vertices[rng.choice(len(vertices), n, replace=False)]
    return (np.linalg.norm(vertices[:, None] - centres[None], axis=2) < radius).any(axis=1)


def make_input(st, body, star, d, known):
    return CompletionInput(st.faces, st.corner_uvs, star[0], star[1], np.where(known, d, 0.0), known,
                           st.vertex_part, body.part_labels, st.laplacian, st.adjacency)


@pytest.mark.parametrize("method", ["harmonic", "biharmonic"])
def test_fill_recovers_smooth_displacement(method, anny_subtemplate, anny_body, star):
    v = star[0]
    d_true = 0.01 * np.sin(4 * v[:, 2]) + 0.004 * np.cos(6 * v[:, 0])
    hole = blob_holes(v)
    assert 0.01 < hole.mean() < 0.4
    c = ClassicalCompleter(CompletionSettings(method=method, dilate_rings=0, replace=()))
    d = c.complete(make_input(anny_subtemplate, anny_body, star, d_true, ~hole))
    np.testing.assert_array_equal(d[~hole], d_true[~hole])  # known vertices untouched
    err = np.abs(d - d_true)[hole]
    assert err.mean() < 1.5e-3 and err.max() < 8e-3
    naive = np.abs(d_true[hole]).mean()  # filling with zeros
    assert err.mean() < 0.3 * naive


def test_biharmonic_is_smoother_than_harmonic(anny_subtemplate, anny_body, star):
    v = star[0]
    d_true = 0.01 * np.sin(4 * v[:, 2])
    hole = blob_holes(v, n=8, radius=0.05, seed=1)
    errs = {}
    for m in ("harmonic", "biharmonic"):
        c = ClassicalCompleter(CompletionSettings(method=m, dilate_rings=0, replace=()))
        errs[m] = np.abs(c.complete(make_input(anny_subtemplate, anny_body, star, d_true, ~hole)) - d_true)[hole].mean()
    assert errs["biharmonic"] < errs["harmonic"]


def test_part_replacement_gives_template_on_hands(anny_subtemplate, anny_body, star):
    d_true = np.full(anny_subtemplate.n_vertices, 0.01)
    known = np.ones(anny_subtemplate.n_vertices, dtype=bool)
    c = ClassicalCompleter(CompletionSettings(replace=("hands",), dilate_rings=0, blend_rings=3))
    d = c.complete(make_input(anny_subtemplate, anny_body, star, d_true, known))
    hands = part_mask(anny_subtemplate.vertex_part, anny_body.part_labels, ("hands",))
    assert hands.sum() > 1000
    np.testing.assert_array_equal(d[hands], 0.0)
    far = ~dilate_vertex_mask(hands, anny_subtemplate.adjacency, 3)
    np.testing.assert_allclose(d[far], 0.01)
    band = dilate_vertex_mask(hands, anny_subtemplate.adjacency, 3) & ~hands
    assert np.all((d[band] > 0) & (d[band] < 0.01))  # a smooth transition, not a step
    with pytest.raises(ValueError, match="unknown part"):
        part_mask(anny_subtemplate.vertex_part, anny_body.part_labels, ("tail",))


def test_dilation_grows_by_rings():
    # a path graph 0-1-2-3-4-5 as a strip of triangles
    faces = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4]])
    adj = vertex_adjacency(faces, 6)
    m = np.zeros(6, bool)
    m[0] = True
    assert dilate_vertex_mask(m, adj, 1).sum() == 3  # 0 touches 1 and 2
    assert dilate_vertex_mask(m, adj, 0).sum() == 1


def test_isolated_free_component_is_zero():
    # two separate triangles: the second has no fixed vertex
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    lap = uniform_laplacian(faces, 6)
    fixed = np.array([True, True, False, False, False, False])
    x = smooth_fill(lap, np.array([1.0, 1.0, 0, 0, 0, 0]), fixed, order=1)
    np.testing.assert_allclose(x, [1, 1, 1, 0, 0, 0])


def test_repair_shards_unfolds_a_fold_smoothly_and_keeps_samples_away_from_it():
    """A fill that folds a strip of a flat grid (alternate columns pushed up and down) is
    filled again from around it until no shard is left, smoothly (no column left pushed
    against its neighbour: the crumpled look of a halved fold); known samples away from it
    keep their displacement."""
    from shert_addon.core.mesh_ops import distorted_face_mask, face_pairs, pair_cosines, unit_columns
    from shert_addon.core.mesh_ops import face_geometry_columns

    n = 24
    x, y = np.meshgrid(np.arange(n) * 0.01, np.arange(n) * 0.01, indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None]).ravel()
    F = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    N = np.tile([0.0, 0.0, 1.0], (len(V), 1))
    col = np.round(V[:, 0] / 0.01).astype(int)
    strip = (col >= 8) & (col <= 14)
    d = 0.003 + np.where(strip, np.where(col % 2 == 0, 0.0125, -0.0125), 0.0)
    pairs = face_pairs(F)
    assert distorted_face_mask(V, V + d[:, None] * N, F, pairs).sum() > 50
    ft = np.ascontiguousarray(F.T.astype(np.int32))
    tn, tsq = face_geometry_columns(V, ft)
    longest = np.maximum(np.maximum(tsq[0], tsq[1]), tsq[2])
    lap = uniform_laplacian(F, len(V))
    repaired, left = repair_shards(d, V, N, ft, pairs, longest, pair_cosines(unit_columns(tn), pairs),
                                   lap, vertex_adjacency(F, len(V)))
    assert left == 0 and not distorted_face_mask(V, V + repaired[:, None] * N, F, pairs).any()
    inner = (col >= 1) & (col <= n - 2)
    second_difference = np.abs(lap @ repaired)[inner]
    assert second_difference.max() < 1e-3  # smooth: no alternating columns left
    far = (col <= 5) | (col >= 17)  # known samples two rings beyond the shards never move
    np.testing.assert_allclose(repaired[far], d[far], atol=1e-6)


def test_repair_shards_puts_a_part_that_cannot_be_smoothed_back_toward_the_template():
    """A thin fin (an ear) pushed out along its diverging normals folds whatever the fill;
    the repair scales it back toward the template until no shard is left, and the flat
    grid around it (its samples) keeps its displacement."""
    from shert_addon.core.mesh_ops import distorted_face_mask, face_pairs, pair_cosines, unit_columns
    from shert_addon.core.mesh_ops import face_geometry_columns, vertex_normals

    # a thin tent (ridge) on a grid: normals on its two sides diverge by ~170 degrees
    n = 30
    x, y = np.meshgrid(np.arange(n) * 0.005, np.arange(n) * 0.005, indexing="ij")
    col = np.round(x.ravel() / 0.005).astype(int)
    z = np.where(col == 15, 0.04, 0.0)
    V = np.stack([x.ravel(), y.ravel(), z], 1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None]).ravel()
    F = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    N = vertex_normals(V, F)
    d = np.full(len(V), 0.03)  # everything pushed 3 cm out: the ridge's sides cross
    pairs = face_pairs(F)
    assert distorted_face_mask(V, V + d[:, None] * N, F, pairs).any()
    ft = np.ascontiguousarray(F.T.astype(np.int32))
    tn, tsq = face_geometry_columns(V, ft)
    longest = np.maximum(np.maximum(tsq[0], tsq[1]), tsq[2])
    lap = uniform_laplacian(F, len(V))
    repaired, left = repair_shards(d, V, N, ft, pairs, longest, pair_cosines(unit_columns(tn), pairs),
                                   lap, vertex_adjacency(F, len(V)))
    assert left == 0 and not distorted_face_mask(V, V + repaired[:, None] * N, F, pairs).any()
    assert repaired[col == 15].max() < 0.03  # the fin was scaled back
    np.testing.assert_allclose(repaired[np.abs(col - 15) >= 9], d[np.abs(col - 15) >= 9], atol=1e-6)
