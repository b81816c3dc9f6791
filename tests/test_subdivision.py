import numpy as np

from shert_addon.core.mesh_ops import unique_edges
from shert_addon.core.registration.subdivision import subdivide, subdivide_skin_weights
from shert_addon.core.registration.subtemplate import build_subtemplate
from smplx_fixture import find_template_obj, read_obj


def smplx_topology():
    v, vt, f, ft = read_obj(find_template_obj())
    keep = (f < 9383).all(axis=1)
    return v[:9383], f[keep], vt[ft[keep]]


def test_smplx_template_gives_paper_counts():
    v, f, uv = smplx_topology()
    assert (len(v), len(f)) == (9383, 18732)
    assert len(unique_edges(f)[0]) == 28114
    sub = subdivide(f, len(v), uv, levels=2)
    assert (sub.n_vertices, len(sub.faces)) == (149_921, 299_712)


def test_base_vertices_are_preserved_and_midpoints_exact():
    v, f, uv = smplx_topology()
    sub = subdivide(f, len(v), uv, levels=2)
    sv = sub.apply(v)
    np.testing.assert_array_equal(sv[: len(v)], v)  # the first N vertices ARE the base mesh
    one = subdivide(f, len(v), uv, levels=1)
    edges = unique_edges(f)[0]
    np.testing.assert_allclose(one.apply(v)[len(v):], 0.5 * (v[edges[:, 0]] + v[edges[:, 1]]))
    # face k of the base mesh becomes faces 16k..16k+15 two levels down, and they tile it
    corners = sv[sub.faces[:16]].reshape(-1, 3)
    base = v[f[0]]
    bary = np.linalg.lstsq(np.c_[base.T, ], corners.T, rcond=None)[0]
    assert np.all(bary > -1e-9) and np.allclose(bary.sum(axis=0), 1.0)


def test_subdivision_is_deterministic_and_uvs_follow_corners():
    v, f, uv = smplx_topology()
    a, b = subdivide(f, len(v), uv), subdivide(f, len(v), uv)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.corner_uvs, b.corner_uvs)
    # every corner UV of a sub-face is the average of base-face corner UVs: seams are respected
    fine = a.corner_uvs[:16].reshape(-1, 2)
    base = uv[0]
    bary = np.linalg.lstsq(np.c_[base.T, ], fine.T, rcond=None)[0]
    np.testing.assert_allclose(base.T @ bary, fine.T, atol=1e-6)


def test_skin_weights_are_edge_means(anny_body):
    f, n = anny_body.faces, anny_body.n_vertices
    sub = subdivide(f, n, None, levels=1)
    si, sw = subdivide_skin_weights(sub, anny_body.skin_indices, anny_body.skin_weights, anny_body.n_bones, 18)
    dense = np.zeros((sub.n_vertices, anny_body.n_bones))
    np.put_along_axis(dense, si.astype(np.int64), sw, axis=1)
    base = np.zeros((n, anny_body.n_bones))
    np.put_along_axis(base, anny_body.skin_indices.astype(np.int64), anny_body.skin_weights, axis=1)
    edges = unique_edges(f)[0]
    np.testing.assert_allclose(dense[:n], base, atol=1e-6)
    np.testing.assert_allclose(dense[n:], 0.5 * (base[edges[:, 0]] + base[edges[:, 1]]), atol=1e-6)
    np.testing.assert_allclose(sw.sum(axis=1), 1.0, atol=1e-5)


def test_subtemplate_cache_round_trip(anny_body, tmp_path, monkeypatch):
    monkeypatch.setenv("SHERT_CACHE_DIR", str(tmp_path))
    fresh = build_subtemplate(anny_body)
    assert list(tmp_path.glob("subtemplate_*.npz")), "sub-template was not cached"
    cached = build_subtemplate(anny_body)
    np.testing.assert_array_equal(fresh.faces, cached.faces)
    np.testing.assert_array_equal(fresh.skin_indices, cached.skin_indices)
    np.testing.assert_array_equal(fresh.face_edges, cached.face_edges)
    assert 150_000 <= fresh.n_vertices <= 220_000
    # a corrupt cache entry is rebuilt, not fatal
    next(tmp_path.glob("subtemplate_*.npz")).write_bytes(b"broken")
    assert build_subtemplate(anny_body).n_vertices == fresh.n_vertices


def test_level_of_detail_prefix(anny_subtemplate, anny_body):
    rest = anny_subtemplate.rest_vertices(anny_body.default_shape())
    base_v, base_f = anny_subtemplate.level_of_detail(rest, 2)
    np.testing.assert_allclose(base_v, anny_body.rest_vertices(anny_body.default_shape()), atol=1e-6)
    np.testing.assert_array_equal(base_f, anny_body.faces)
    mid_v, mid_f = anny_subtemplate.level_of_detail(rest, 1)
    assert len(mid_f) == 4 * len(base_f) and mid_f.max() < len(mid_v)
