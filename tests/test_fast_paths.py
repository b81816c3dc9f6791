"""Speed work of issue 15 (third pass): every faster path gives what the path it replaced gave.

Cheaper convex fills, disc dilations, cached UV islands and atlas padding, -n rays cut at
the +n hit, bilaplacian rows of the free vertices only, column-wise barycentrics, the refit's thread count, and
the policy that skips the fit <-> SNS rounds on a scan the first SNS already covers."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import ConvexHull, Delaunay


def test_convex_polygon_fill_matches_delaunay_find_simplex():
    from shert_addon.core.registration.garments import _in_convex_polygon

    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(60):
        cells = np.unique(rng.integers(0, rng.integers(3, 40), size=(rng.integers(4, 80), 2)), axis=0)
        if len(cells) < 4 or np.linalg.matrix_rank(cells - cells.mean(0)) < 2:
            continue
        lo, hi = cells.min(0), cells.max(0) + 1
        box = np.stack(np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij"), -1).reshape(-1, 2)
        hull = cells[ConvexHull(cells).vertices]
        expected = Delaunay(hull).find_simplex(box) >= 0  # what the slices used before
        np.testing.assert_array_equal(_in_convex_polygon(box, hull), expected)
        np.testing.assert_array_equal(_in_convex_polygon(box, hull[::-1]), expected)
        checked += 1
    assert checked > 40


@pytest.mark.parametrize("radius", [0.0, 0.5, 1.0, 1.2, 1.5, np.sqrt(2.0), 2.0, 2.5, 3.0, 3.99, 5.0])
def test_disc_dilation_is_the_distance_threshold(radius):
    from shert_addon.core.texture.uvmap import dilate_pixel_mask

    rng = np.random.default_rng(int(radius * 100))
    mask = rng.random((97, 131)) < 0.01
    mask[0, 5] = mask[96, 130] = True  # borders
    expected = ndimage.distance_transform_edt(~mask) <= radius
    np.testing.assert_array_equal(dilate_pixel_mask(mask, radius), expected)
    assert not dilate_pixel_mask(mask, -1.0).any()


def test_islands_and_atlas_padding_are_cached_and_match(anny_subtemplate, tmp_path, monkeypatch):
    from shert_addon.core.texture import uvmap

    st = anny_subtemplate
    monkeypatch.setenv("SHERT_CACHE_DIR", str(tmp_path))
    uvmap.clear_raster_cache()
    direct = uvmap.uv_islands(st.faces, st.corner_uvs)
    raster = uvmap.UVRaster.from_uvs(st.corner_uvs, 128)
    np.testing.assert_array_equal(raster.islands(st.faces, st.corner_uvs), direct)
    assert len(list(tmp_path.glob("uvislands_*.npz"))) == 1
    image = np.random.default_rng(1).random((128, 128, 3)).astype(np.float32)
    expected, _ = uvmap.pad_islands(image, raster.mask, None)
    outside, src = raster.outside_source()
    padded = image.reshape(-1, 3).copy()
    padded[outside] = padded[src]
    np.testing.assert_array_equal(padded.reshape(image.shape), expected)
    uvmap.clear_raster_cache()  # from disk now
    again = uvmap.UVRaster.from_uvs(st.corner_uvs, 128)
    np.testing.assert_array_equal(again.islands(st.faces, st.corner_uvs), direct)
    np.testing.assert_array_equal(again.outside_source()[1], src)
    for f in tmp_path.glob("uvislands_*.npz"):
        f.write_bytes(b"broken")  # a corrupt entry is rebuilt
    uvmap.clear_raster_cache()
    np.testing.assert_array_equal(uvmap.cached_uv_islands(st.faces, st.corner_uvs), direct)
    uvmap.clear_raster_cache()


def _two_spheres():
    u, v = np.meshgrid(np.linspace(0, np.pi, 40)[1:-1], np.linspace(0, 2 * np.pi, 80, endpoint=False), indexing="ij")
    ring = np.stack([np.sin(u) * np.cos(v), np.sin(u) * np.sin(v), np.cos(u)], -1).reshape(-1, 3)
    verts = np.concatenate([ring, [[0, 0, 1], [0, 0, -1]]])
    rows, cols = u.shape
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b = idx[:-1], np.roll(idx, -1, axis=1)[:-1]
    c, d = idx[1:], np.roll(idx, -1, axis=1)[1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    top, bottom = len(ring), len(ring) + 1
    faces = np.concatenate([faces, np.stack([np.full(cols, top), idx[0], np.roll(idx[0], -1)], 1),
                            np.stack([np.full(cols, bottom), np.roll(idx[-1], -1), idx[-1]], 1)])
    n = len(verts)
    return np.concatenate([verts, 1.02 * verts]), np.concatenate([faces, faces + n])


@pytest.mark.parametrize("agreement,oriented", [(None, True), (0.0, True), (0.3, True), (0.3, False)])
def test_two_phase_normal_rays_give_the_full_pair_answer(agreement, oriented):
    from shert_addon.core.registration.targets import MeshTarget, nearest_along_normals

    v, f = _two_spheres()
    target = MeshTarget(v, f, oriented=oriented)
    rng = np.random.default_rng(2)
    d = rng.normal(size=(120_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    points = (d * rng.uniform(0.92, 1.1, (len(d), 1))).astype(np.float32)
    normals = d + 0.3 * rng.normal(size=d.shape)
    normals = (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)
    r = 0.04
    t, face, ng = target.cast_pair(points, normals, r)  # both rays to the full range: the reference
    ok = np.isfinite(t) & (t <= r)
    if agreement is not None:
        cos = np.einsum("snk,nk->sn", ng, normals)
        ok &= (cos if oriented else np.abs(cos)) >= agreement
    t = np.where(ok, t, np.inf)
    neg = t[1] < t[0]
    dist = np.where(neg, -t[1], t[0])
    valid = np.isfinite(dist)
    hits = nearest_along_normals(target, points, normals, r, agreement)
    np.testing.assert_array_equal(hits.valid, valid)
    np.testing.assert_array_equal(hits.distance, np.where(valid, dist, 0.0).astype(np.float32))
    np.testing.assert_array_equal(hits.face, np.where(valid, np.where(neg, face[1], face[0]), -1))
    assert 0.2 < valid.mean() < 0.99 and neg[valid].mean() > 0.1  # both sides and misses occur


def test_scan_barycentrics_are_triangle_barycentrics_bit_for_bit():
    from shert_addon.core.registration.targets import MeshTarget
    from shert_addon.core.mesh_ops import triangle_barycentrics
    from shert_addon.core.texture.transfer import _scan_barycentrics

    v, f = _two_spheres()
    target = MeshTarget(v, f)
    rng = np.random.default_rng(3)
    face = rng.integers(0, len(f), 5000)
    w = rng.dirichlet(np.ones(3), 5000) + rng.normal(scale=0.1, size=(5000, 3))
    points = np.einsum("kc,kcd->kd", w, target.vertices.astype(np.float64)[target.faces[face]]).astype(np.float32)
    face[:3] = face[0]  # repeated faces are fine
    expected = triangle_barycentrics(points, target.vertices.astype(np.float64)[target.faces[face]])
    np.testing.assert_array_equal(_scan_barycentrics(target, face, points), expected)


def test_biharmonic_fill_from_free_rows_matches_the_full_bilaplacian_solve():
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from shert_addon.core.registration.completion import smooth_fill
    from shert_addon.core.mesh_ops import uniform_laplacian

    v, f = _two_spheres()
    lap = uniform_laplacian(f, len(v))
    rng = np.random.default_rng(4)
    fixed = rng.random(len(v)) < 0.6
    fixed[len(v) // 2:] = False  # the outer sphere has no fixed vertex: pinned to 0
    values = rng.normal(size=len(v))
    x = smooth_fill(lap, values, fixed, order=2)
    free = ~fixed
    op = (lap @ lap).tocsr()  # the whole bilaplacian, as before
    np.testing.assert_array_equal((lap[free] @ lap).toarray(), op[free].toarray())
    a = op[free][:, free].tocsc()
    rhs = -(op[free][:, fixed] @ values[fixed])
    outer = np.flatnonzero(free) >= len(v) // 2
    a = a + sp.diags(outer.astype(float)).tocsc()
    rhs[outer] = 0.0
    np.testing.assert_allclose(x[free], spla.spsolve(a, rhs), atol=1e-10)
    np.testing.assert_array_equal(x[fixed], values[fixed])
    assert np.all(x[len(v) // 2:] == 0.0)


def test_a_covered_scan_goes_through_its_rounds_when_the_refit_moves_the_body(anny_body, anny_subtemplate):
    """On a scan the first SNS covers (>= 90 %), the first refit decides: here it moves the body
    past ``rounds.MIN_MOVE_CM``, so the rounds run and say how far; with a larger threshold the
    same pass is skipped, the body kept exactly as given (the stand-in cases: test_refit)."""
    from shert_addon.core.registration.pipeline import RegistrationSettings
    from shert_addon.core.inputs.scan import ScanData
    from shert_addon.devkit.subjects import make_subject
    from shert_addon.core.registration.rounds import alternate
    from shert_addon.services.registration import build_report, register_scan

    subject = make_subject(anny_body, seed=5, scan_triangles=60_000)
    scan = ScanData(subject.scan.vertices, subject.scan.faces)
    r = register_scan(scan, anny_subtemplate, subject.params, RegistrationSettings(refit_rounds=1),
                      texture_resolution=None).result
    assert 1.0 - r.follow["hole_fraction_before"] >= 0.9
    assert r.refit[0]["round"] == 1 and r.refit[0]["moved_cm"] >= 0.2 and "round1_refit_s" in r.timings
    report = build_report(r, len(scan.faces), (scan.vertices, scan.faces), "scan", n_points=2000)
    assert report["refit"] == r.refit
    notes, calls = [], []
    skipped = alternate(r, lambda p: calls.append(p) or r, 1, lambda f, m: notes.append(m), skip_coverage=0.9,
                        min_move_cm=10.0)
    assert not calls and skipped.params is r.params and "covers" in skipped.refit[0]["skipped"]
    assert any("rounds skipped" in m for m in notes)


# --------------------------------------------------------------------- issue 15, fourth pass
def test_growing_an_index_set_matches_the_whole_mesh_dilation(anny_subtemplate):
    from shert_addon.core.mesh_ops import dilate_vertex_mask, grow_vertex_set

    st = anny_subtemplate
    rng = np.random.default_rng(3)
    for rings in (0, 1, 3):
        seeds = rng.choice(st.n_vertices, size=40, replace=False)
        mask = np.zeros(st.n_vertices, bool)
        mask[seeds] = True
        grown = grow_vertex_set(seeds, st.adjacency, rings)
        np.testing.assert_array_equal(grown, np.flatnonzero(dilate_vertex_mask(mask, st.adjacency, rings)))
    assert grow_vertex_set(np.zeros(0, int), st.adjacency, 2).size == 0


def test_texel_helpers_match_the_per_texel_gathers(anny_subtemplate):
    """Texel interpolation, the texel -> vertex weight sums and their memo give what the
    (T, 3, C) gathers and per-channel bincounts gave."""
    from shert_addon.core.texture import uvmap
    from shert_addon.core.texture.fill import texel_vertex_colors

    st = anny_subtemplate
    raster = uvmap.UVRaster.from_uvs(st.corner_uvs, 256)
    rng = np.random.default_rng(4)
    values = rng.random((st.n_vertices, 3)).astype(np.float32)
    f = st.faces[raster.texel_faces]
    expected = np.einsum("tk,tkd->td", raster.texel_bary, values[f])
    np.testing.assert_allclose(raster.interpolate(st.faces, values), expected, rtol=1e-6, atol=1e-7)
    assert raster.corner_vertices(st.faces) is raster.corner_vertices(st.faces)  # memoised per faces array
    assert raster.corner_vertices(st.faces.copy()) is not raster.corner_vertices(st.faces)

    texture = rng.random((256, 256, 3)).astype(np.float32)
    known = rng.random((256, 256)) < 0.7
    colors, seen = texel_vertex_colors(texture, known, raster, st.faces, st.n_vertices)
    vid = f.reshape(-1)
    w = raster.texel_bary.astype(np.float64).reshape(-1)
    k = known.reshape(-1)[raster.texels]
    kw = w * np.repeat(k, 3)
    wk = np.bincount(vid, weights=kw, minlength=st.n_vertices)
    total = np.bincount(vid, weights=w, minlength=st.n_vertices)
    col = texture.reshape(-1, 3)[raster.texels].astype(np.float64)
    sums = np.stack([np.bincount(vid, weights=kw * np.repeat(col[:, c], 3), minlength=st.n_vertices)
                     for c in range(3)], axis=1)
    np.testing.assert_allclose(colors, sums / np.maximum(wk, 1e-12)[:, None], rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(seen, (wk > 1e-9) & (wk >= 0.5 * np.maximum(total, 1e-12)))


@pytest.mark.parametrize("columns", [None, 3])
def test_spd_solve_qdldl_and_superlu_agree(anny_subtemplate, columns):
    """The fills' solver: QDLDL's LDL^T (when installed) and both SuperLU variants give the
    same solution of a pinned mesh Laplacian system."""
    from shert_addon.core.mesh_ops import grow_vertex_set
    from shert_addon.core.registration.sparse_solve import solve_spd, solver_name

    assert solver_name() == "qdldl"  # pinned in requirements.txt: the set-up installs it

    st = anny_subtemplate
    free = np.zeros(st.n_vertices, bool)
    free[grow_vertex_set(np.arange(0, st.n_vertices, 997), st.adjacency, 4)] = True
    lap = st.laplacian
    a = lap[free][:, free].tocsc()
    rng = np.random.default_rng(5)
    rhs = rng.random(int(free.sum())) if columns is None else rng.random((int(free.sum()), columns))
    ref = solve_spd(a, rhs, use_qdldl=False, symmetric_superlu=False)
    np.testing.assert_allclose(a @ ref, rhs, atol=1e-9)
    for kwargs in (dict(), dict(use_qdldl=False)):
        np.testing.assert_allclose(solve_spd(a, rhs, **kwargs), ref, rtol=1e-9, atol=1e-11)


def test_a_background_texture_is_the_same_and_its_failure_leaves_nothing(anny_body, anny_subtemplate):
    """Register makes the texture in a background thread while it builds the Blender objects
    (``register_scan(..., texture_async=True)``): the same texture as made in line; and when
    making it fails, the error reaches the caller and no half-built object stays."""
    from concurrent.futures import Future

    import bpy

    from shert_addon.blender.io import reset_scene
    from shert_addon.core.inputs.scan import ScanData
    from shert_addon.devkit.subjects import make_subject
    from shert_addon.services import scene
    from shert_addon.services.registration import Registered, register_scan

    s = make_subject(anny_body, seed=6, scan_triangles=30_000)
    scan = ScanData(s.scan.vertices, s.scan.faces, s.scan.colors)
    inline = register_scan(scan, anny_subtemplate, s.params, texture_resolution=128)
    later = register_scan(scan, anny_subtemplate, s.params, texture_resolution=128, texture_async=True)
    assert later.pending is not None and later.texture is None
    np.testing.assert_array_equal(later.wait_texture(), inline.texture)
    assert later.pending is None and later.wait_texture() is later.texture

    reset_scene()
    rig = scene.posed_body_rig("anny", "", s.params)
    before = {o.name for o in bpy.data.objects}
    failed: Future = Future()
    failed.set_exception(MemoryError("no memory for the texture"))
    with pytest.raises(MemoryError, match="no memory"):
        scene.make_result_object(Registered(inline.result, None, "vertex_colors", pending=failed), rig, "subject")
    assert {o.name for o in bpy.data.objects} == before
    again = Registered(inline.result, None, "vertex_colors", pending=failed)
    for _ in range(2):  # the error is raised each time it is asked for, never turned into "no texture"
        with pytest.raises(MemoryError):
            again.wait_texture()
    waiting: Future = Future()
    dropped = Registered(inline.result, None, "vertex_colors", pending=waiting)
    dropped.discard()
    assert waiting.cancelled() and dropped.pending is None and dropped.wait_texture() is None
    reset_scene()


def test_skin_matrix_straight_from_the_slots_matches_the_coo_build(anny_subtemplate):
    """The CSR built straight from the (N, K) weight slots equals the COO build (a bone in two
    slots summed), and a bone index out of range is refused rather than stored."""
    import scipy.sparse as sp

    from shert_addon.core.body.lbs import _skin_matrix

    st = anny_subtemplate
    n_bones = int(st.skin_indices.max()) + 1
    got = _skin_matrix(st.skin_indices, st.skin_weights, n_bones)
    w = st.skin_weights.astype(np.float64)
    w /= w.sum(axis=1, keepdims=True)
    n, k = st.skin_indices.shape
    coo = sp.csr_matrix((w.ravel(), (np.repeat(np.arange(n), k), st.skin_indices.ravel())), shape=(n, n_bones))
    assert abs(got - coo).max() < 1e-15
    bad = st.skin_indices.copy()
    bad[0, 0] = n_bones
    with pytest.raises(ValueError, match="skin indices"):
        _skin_matrix(bad, st.skin_weights, n_bones)
