"""Tests for shert_addon.core.texture.uvmap (UV rasterisation, padding, bilinear read-back)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from shert_addon.core.texture import uvmap
from shert_addon.core.mesh_ops import unique_edges

N_BODY = 9383          # SMPL-X vertices >= this are the two eyeballs (identical, overlapping UVs)


# ---------------------------------------------------------------- fixtures ---
def two_island_grid(n: int = 40, seed: int = 0):
    """Planar grid (x, y) in [0, 1]^2 cut at x = 0.5 into two UV islands.

    Island A (x <= 0.5): u = 0.05 + 0.8 x, v = 0.1 + 0.8 y.  Island B (x >= 0.5)
    is mirrored in both axes: u = 0.55 + 0.8 (1 - x), v = 0.9 - 0.8 y.  Interior
    vertices are jittered; positions (x, y, 0.3 x + 0.2 y) are affine in UV on
    each island.  Returns vertices (N, 3), faces (M, 3), corner_uvs (M, 3, 2),
    the seam vertex mask (N,) and the island-boundary vertex mask (N,).
    """
    rng = np.random.default_rng(seed)
    g = np.linspace(0.0, 1.0, n + 1)
    x, y = (a.ravel() for a in np.meshgrid(g, g, indexing="xy"))
    interior = (x > 0) & (x < 1) & (y > 0) & (y < 1) & ~np.isclose(x, 0.5)
    x = x + interior * rng.uniform(-0.3, 0.3, x.size) / n
    y = y + interior * rng.uniform(-0.3, 0.3, y.size) / n
    vertices = np.stack([x, y, 0.3 * x + 0.2 * y], axis=1)
    i, j = (a.ravel() for a in np.meshgrid(np.arange(n), np.arange(n), indexing="xy"))
    a, b, c, d = j * (n + 1) + i, j * (n + 1) + i + 1, (j + 1) * (n + 1) + i, (j + 1) * (n + 1) + i + 1
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    in_b = np.tile(i >= n // 2, 2)[:, None]
    fx, fy = x[faces], y[faces]
    u = np.where(in_b, 0.55 + 0.8 * (1 - fx), 0.05 + 0.8 * fx)
    v = np.where(in_b, 0.9 - 0.8 * fy, 0.1 + 0.8 * fy)
    seam = np.isclose(x, 0.5)
    boundary = seam | np.isclose(x, 0) | np.isclose(x, 1) | np.isclose(y, 0) | np.isclose(y, 1)
    return vertices, faces, np.stack([u, v], axis=2), seam, boundary


def texel_centres(resolution: int) -> np.ndarray:
    """(R, R, 2) UV of every texel centre (row 0 = top)."""
    r, c = np.meshgrid(np.arange(resolution), np.arange(resolution), indexing="ij")
    return np.stack([(c + 0.5) / resolution, 1.0 - (r + 0.5) / resolution], axis=2)


def brute_inside(corner_uvs: np.ndarray, points: np.ndarray, margin: float) -> np.ndarray:
    """(P,) True where a point (P, 2) lies inside some triangle by at least ``margin`` in barycentrics."""
    p0, e1, e2 = corner_uvs[:, 0], corner_uvs[:, 1] - corner_uvs[:, 0], corner_uvs[:, 2] - corner_uvs[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    d = points[:, None] - p0[None]
    b1 = (d[..., 0] * e2[:, 1] - d[..., 1] * e2[:, 0]) / det
    b2 = (e1[:, 0] * d[..., 1] - e1[:, 1] * d[..., 0]) / det
    return np.any((b1 >= margin) & (b2 >= margin) & (1 - b1 - b2 >= margin), axis=1)


def load_obj(path: Path):
    """v / vt / f of a triangle OBJ: vertices (N, 3), faces (M, 3), corner_uvs (M, 3, 2)."""
    lines = path.read_text().splitlines()
    def rows(tag):
        return [ln.split()[1:] for ln in lines if ln.startswith(tag + " ")]
    v = np.array(rows("v"), dtype=np.float64)[:, :3]
    vt = np.array(rows("vt"), dtype=np.float64)[:, :2]
    corners = np.array([[c.split("/")[:2] for c in r[:3]] for r in rows("f")], dtype=np.int64) - 1
    return v, corners[..., 0], vt[corners[..., 1]]


def midpoint_subdivide(vertices, faces, corner_uvs):
    """One 1-to-4 midpoint subdivision; corner UVs carried to the edge midpoints."""
    edges, face_edges = unique_edges(faces)
    v = np.concatenate([vertices, 0.5 * (vertices[edges[:, 0]] + vertices[edges[:, 1]])])
    m = len(vertices) + face_edges                       # midpoints of (0,1), (1,2), (2,0)
    a, b, c = faces.T
    m01, m12, m20 = m.T
    f = np.concatenate([np.stack(t, 1) for t in
                        ([a, m01, m20], [m01, b, m12], [m20, m12, c], [m01, m12, m20])])
    u0, u1, u2 = corner_uvs[:, 0], corner_uvs[:, 1], corner_uvs[:, 2]
    h01, h12, h20 = (u0 + u1) / 2, (u1 + u2) / 2, (u2 + u0) / 2
    uv = np.concatenate([np.stack(t, 1) for t in
                         ([u0, h01, h20], [h01, u1, h12], [h20, h12, u2], [h01, h12, h20])])
    return v, f, uv


@pytest.fixture(scope="module")
def smplx_body():
    """SMPL-X template without the eyeballs: (vertices, faces, corner_uvs)."""
    from smplx_fixture import find_template_obj

    try:
        path = find_template_obj()  # shared/data/ beside the repository
    except FileNotFoundError:
        pytest.skip("SMPL-X template OBJ not available")
    v, f, uv = load_obj(path)
    keep = np.all(f < N_BODY, axis=1)
    return v[:N_BODY], f[keep], uv[keep]


# ------------------------------------------------------------ rasterisation ---
@pytest.mark.parametrize("resolution", [7, 64, 100, 512])
@pytest.mark.parametrize("flip", [False, True])
def test_two_triangle_square_has_no_cracks(resolution, flip):
    """Both diagonals of the unit square pass through texel centres: all must be covered."""
    quad = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    tris = [[0, 1, 3], [1, 2, 3]] if flip else [[0, 1, 2], [0, 2, 3]]
    face_id, bary = uvmap.rasterize_face_ids(quad[tris], resolution)
    assert face_id.dtype == np.int32 and bary.dtype == np.float32
    assert np.all(face_id >= 0)
    assert set(np.unique(face_id)) == {0, 1}


def test_coverage_matches_brute_force_and_barycentrics_reconstruct_centres():
    """Fan of a random convex polygon (shared edges everywhere) vs. an independent inside test."""
    rng = np.random.default_rng(1)
    angles = np.sort(rng.uniform(0, 2 * np.pi, 40))
    ring = 0.5 + 0.4 * np.stack([np.cos(angles), np.sin(angles)], 1)
    centre = ring.mean(axis=0)
    uvs = np.stack([np.broadcast_to(centre, ring.shape), ring, np.roll(ring, -1, axis=0)], axis=1)
    R = 128
    face_id, bary = uvmap.rasterize_face_ids(uvs, R)
    pts = texel_centres(R).reshape(-1, 2)
    inside = brute_inside(uvs, pts, 1e-9).reshape(R, R)
    polygon = brute_inside(uvs, pts, -1e-3).reshape(R, R)   # generous: no texel outside
    assert np.all(face_id[inside] >= 0)
    assert not np.any((face_id >= 0) & ~polygon)
    covered = face_id >= 0
    b = bary[covered].astype(np.float64)
    assert np.all(b >= 0) and np.allclose(b.sum(axis=1), 1, atol=1e-6)
    recon = np.einsum("tk,tkd->td", b, uvs[face_id[covered]])
    np.testing.assert_allclose(recon, texel_centres(R)[covered], atol=1e-6)
    assert np.all(bary[~covered] == 0)


def test_row_zero_is_top_of_texture():
    """A triangle in the top-left UV corner (u ~ 0, v ~ 1) lands in row 0, column 0."""
    R = 16
    tri = np.array([[[0.0, 1.0], [0.0, 0.75], [0.25, 1.0]]])
    face_id, _ = uvmap.rasterize_face_ids(tri, R)
    rows, cols = np.nonzero(face_id == 0)
    assert face_id[0, 0] == 0 and face_id[R - 1, 0] == -1 and face_id[0, R - 1] == -1
    assert rows.max() < R // 4 and cols.max() < R // 4
    raster = uvmap.UVRaster(face_id, _)
    image, mask = uvmap.rasterize(np.array([1.0, 0.75, 1.0]), np.array([[0, 1, 2]]), raster)
    expected_v = 1.0 - (np.arange(R) + 0.5) / R
    np.testing.assert_allclose(image[rows, cols, 0], expected_v[rows], atol=1e-6)


def test_overlap_tie_break_is_deterministic():
    """Two copies of one triangle: the lower face index wins every texel."""
    tri = np.array([[0.1, 0.1], [0.9, 0.1], [0.5, 0.9]])
    face_id, _ = uvmap.rasterize_face_ids(np.stack([tri, tri]), 64)
    assert set(np.unique(face_id)) == {-1, 0}


def test_degenerate_and_outside_faces_cover_nothing():
    uvs = np.array([[[0.2, 0.2], [0.5, 0.5], [0.8, 0.8]],          # zero area
                    [[1.5, 1.5], [2.0, 1.5], [1.5, 2.0]]])         # off the texture
    face_id, _ = uvmap.rasterize_face_ids(uvs, 32)
    assert np.all(face_id == -1)


def test_raster_cache_reuses_rasterisation():
    _, _, uvs, _, _ = two_island_grid(8)
    uvmap.clear_raster_cache()
    a = uvmap.UVRaster.from_uvs(uvs, 64)
    assert uvmap.UVRaster.from_uvs(uvs.copy(), 64) is a
    assert uvmap.UVRaster.from_uvs(uvs, 32) is not a
    assert uvmap.UVRaster.from_uvs(uvs + 1e-3, 64) is not a


# -------------------------------------------------------------------- maps ---
def test_per_corner_linear_field_is_exact_at_texel_centres():
    _, faces, uvs, _, _ = two_island_grid(10)
    A = np.array([[1.0, -2.0, 0.5], [3.0, 0.25, -1.0]])
    raster = uvmap.UVRaster.from_uvs(uvs, 128)
    image, mask = uvmap.rasterize(uvs @ A, faces, raster)
    assert image.shape == (128, 128, 3) and image.dtype == np.float32
    np.testing.assert_allclose(image[mask], texel_centres(128)[mask] @ A, atol=1e-5)
    assert np.all(image[~mask] == 0)


def test_per_vertex_and_per_corner_inputs_agree():
    vertices, faces, uvs, _, _ = two_island_grid(10)
    raster = uvmap.UVRaster.from_uvs(uvs, 64)
    a, ma = uvmap.rasterize(vertices, faces, raster)
    b, mb = uvmap.rasterize(vertices[faces], faces, raster)
    np.testing.assert_array_equal(a, b)
    scalar, _ = uvmap.rasterize(vertices[:, 2], faces, raster)
    np.testing.assert_array_equal(scalar[..., 0], a[..., 2])


@pytest.mark.parametrize("island_aware", [False, True])
def test_grid_positions_round_trip(island_aware):
    """Positions affine in UV per island, rasterised at 512 and read back.

    Bounds: interior vertices (2x2 lookup footprint fully inside the island)
    are exact up to float32: max error < 1e-5 (bbox diagonal ~1.5).  Island
    boundary vertices read padded / renormalised texels at most ~1 texel off:
    error < 1 texel times the field's gradient (|dX/du| <= 1.25 * 1.05 / 512 per
    texel, so < 3e-3).  A flipped row convention puts island B upside down and
    fails both by orders of magnitude.
    """
    vertices, faces, uvs, seam, boundary = two_island_grid(40)
    R = 512
    raster = uvmap.UVRaster.from_uvs(uvs, R)
    image, mask = uvmap.rasterize(vertices, faces, raster)
    if island_aware:
        out = uvmap.resample_to_vertices(image, faces, uvs, len(vertices), raster=raster)
    else:
        padded, _ = uvmap.pad_islands(image, mask, 2)
        out = uvmap.resample_to_vertices(padded, faces, uvs, len(vertices))
    err = np.linalg.norm(out - vertices, axis=1)
    assert err[~boundary].max() < 1e-5
    assert err.max() < 1.0 * 1.25 * 1.05 * np.sqrt(2) / R
    assert err[seam].max() < 1.0 * 1.25 * 1.05 * np.sqrt(2) / R


def test_seam_vertices_average_their_uv_copies():
    """A seam vertex with two UVs gets the corner-count-weighted mean of both lookups."""
    vertices, faces, uvs, seam, _ = two_island_grid(12)
    raster = uvmap.UVRaster.from_uvs(uvs, 256)
    image, mask = uvmap.rasterize(vertices, faces, raster)
    padded, _ = uvmap.pad_islands(image, mask, 2)
    out = uvmap.resample_to_vertices(padded, faces, uvs, len(vertices))
    corner = uvmap.sample_bilinear(padded, uvs.reshape(-1, 2)).astype(np.float64)
    vid = faces.ravel()
    for s in np.flatnonzero(seam)[[0, 5, -1]]:
        copies = np.unique(uvs.reshape(-1, 2)[vid == s].round(9), axis=0)
        assert len(copies) == 2
        np.testing.assert_allclose(out[s], corner[vid == s].mean(axis=0), atol=1e-9)
        assert np.linalg.norm(out[s] - vertices[s]) < 1.25 * 1.05 * np.sqrt(2) / 256


def test_unreferenced_vertices_get_zero():
    vertices, faces, uvs, _, _ = two_island_grid(6)
    raster = uvmap.UVRaster.from_uvs(uvs, 64)
    image, mask = uvmap.rasterize(vertices, faces, raster)
    out = uvmap.resample_to_vertices(image, faces, uvs, len(vertices) + 2)
    assert out.shape == (len(vertices) + 2, 3)
    assert np.all(out[-2:] == 0)
    assert uvmap.resample_to_vertices(image[..., 0], faces, uvs, len(vertices)).shape == (len(vertices),)


def test_vertex_mask_image():
    vertices, faces, uvs, _, _ = two_island_grid(12)
    raster = uvmap.UVRaster.from_uvs(uvs, 128)
    everything = uvmap.rasterize_vertex_mask(np.ones(len(vertices), bool), faces, raster)
    np.testing.assert_array_equal(everything, raster.mask)
    holes = vertices[:, 1] < 0.3
    soft = uvmap.rasterize_vertex_mask(holes, faces, raster, threshold=None)
    hard = uvmap.rasterize_vertex_mask(holes, faces, raster)
    assert soft.dtype == np.float32 and soft.min() >= 0 and soft.max() <= 1 + 1e-6
    np.testing.assert_array_equal(hard, soft >= 0.5)
    # island A has v = 0.1 + 0.8 y: texels well below y = 0.3 - cell are masked, well above are not
    v = texel_centres(128)[..., 1]
    u = texel_centres(128)[..., 0]
    in_a = raster.mask & (u < 0.45)
    y = (v - 0.1) / 0.8
    assert np.all(hard[in_a & (y < 0.3 - 2 / 12)])
    assert not np.any(hard[in_a & (y > 0.3 + 2 / 12)])


# ------------------------------------------------------------ pad & lookup ---
def test_pad_islands_fills_nearest_values_within_radius():
    image = np.zeros((10, 10, 2), dtype=np.float32)
    mask = np.zeros((10, 10), bool)
    image[2, 2], image[2, 7] = (5, -5), (9, -9)
    mask[2, 2] = mask[2, 7] = True
    padded, pmask = uvmap.pad_islands(image, mask, 1.5)
    assert tuple(padded[2, 3]) == (5, -5) and tuple(padded[3, 3]) == (5, -5)   # dist 1 and sqrt 2
    assert tuple(padded[2, 6]) == (9, -9)
    assert not pmask[2, 4] and tuple(padded[2, 4]) == (0, 0)                    # dist 2 > 1.5
    assert pmask.sum() == 2 * 9
    full, fmask = uvmap.pad_islands(image, mask, None)
    assert fmask.all()
    assert full[2, 4, 0] == 5 and full[2, 5, 0] == 9 and full[9, 0, 0] == 5 and full[9, 9, 0] == 9
    np.testing.assert_array_equal(image[2, 2], [5, -5])                         # input untouched


def test_sample_bilinear_conventions():
    rng = np.random.default_rng(3)
    H, W = 6, 9
    image = rng.normal(size=(H, W, 2)).astype(np.float32)
    r, c = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    uv = np.stack([(c.ravel() + 0.5) / W, 1 - (r.ravel() + 0.5) / H], axis=1)
    np.testing.assert_allclose(uvmap.sample_bilinear(image, uv), image.reshape(-1, 2), atol=1e-6)
    corners = uvmap.sample_bilinear(image, np.array([[0.0, 1.0], [1.0, 0.0], [-1.0, 2.0]]))
    np.testing.assert_allclose(corners, image[[0, H - 1, 0], [0, W - 1, 0]], atol=1e-6)
    mid = uvmap.sample_bilinear(image[..., 0], np.array([[1.0 / W, 1 - 0.5 / H]]))  # between cols 0 and 1
    np.testing.assert_allclose(mid, [(image[0, 0, 0] + image[0, 1, 0]) / 2], atol=1e-6)


# ---------------------------------------------------------------- SMPL-X ---
def test_smplx_template_round_trip_at_1024(smplx_body):
    """Body positions through a 1024 map and back.

    Measured: median ~0.1 mm, p99 ~6 mm, max ~2 cm (max where UV triangles are
    under one texel, i.e. a texel spans ~1-2 cm of body).  Asserted: median
    < 0.5 mm, p99 < 1 cm, max < 3 cm with island-aware lookups, and those never
    worse than nearest-padding lookups.
    """
    v, f, uv = smplx_body
    t0 = time.perf_counter()
    raster = uvmap.UVRaster.from_uvs(uv, 1024, use_cache=False)
    t1 = time.perf_counter()
    image, mask = uvmap.rasterize(v, f, raster)
    out = uvmap.resample_to_vertices(image, f, uv, len(v), raster=raster)
    t2 = time.perf_counter()
    print(f"\nSMPL-X body {len(f)} faces @1024: rasterise {t1 - t0:.2f}s, map+resample {t2 - t1:.2f}s")
    err = np.linalg.norm(out - v, axis=1)
    padded, _ = uvmap.pad_islands(image, mask, 2)
    err_pad = np.linalg.norm(uvmap.resample_to_vertices(padded, f, uv, len(v)) - v, axis=1)
    print(f"error median {np.median(err):.2e} p99 {np.percentile(err, 99):.2e} max {err.max():.2e} "
          f"(padded lookups max {err_pad.max():.2e})")
    assert 0.7 < mask.mean() < 0.85
    assert np.median(err) < 5e-4 and np.percentile(err, 99) < 1e-2 and err.max() < 3e-2
    assert err.max() <= err_pad.max() + 1e-9


def test_sub_smplx_300k_faces_rasterise_and_read_back(smplx_body):
    """Two midpoint subdivisions -> 299,712 faces (SHERT's sub-SMPL-X); rasterise at 1024 (the
    seconds are printed), and the map reads the positions back."""
    v, f, uv = midpoint_subdivide(*midpoint_subdivide(*smplx_body))
    assert len(f) == 299_712 and len(v) == 149_921
    t0 = time.perf_counter()
    raster = uvmap.UVRaster.from_uvs(uv, 1024, use_cache=False)
    t1 = time.perf_counter()
    image, mask = uvmap.rasterize(v, f, raster)
    padded, _ = uvmap.pad_islands(image, mask, 2)
    t2 = time.perf_counter()
    out = uvmap.resample_to_vertices(padded, f, uv, len(v))
    t3 = time.perf_counter()
    print(f"\nsub-SMPL-X {len(f)} faces @1024: rasterise {t1 - t0:.2f}s, "
          f"map+pad {t2 - t1:.2f}s, resample {t3 - t2:.2f}s")
    assert 0.7 < mask.mean() < 0.85  # the layout's coverage, as for the base mesh
    assert np.median(np.linalg.norm(out - v, axis=1)) < 2e-4


def test_large_rasterisations_are_cached_on_disk(anny_subtemplate, tmp_path, monkeypatch):
    from shert_addon.core.texture import uvmap

    monkeypatch.setenv("SHERT_CACHE_DIR", str(tmp_path))
    uvmap.clear_raster_cache()
    fresh = uvmap.UVRaster.from_uvs(anny_subtemplate.corner_uvs, 256)
    files = list(tmp_path.glob("uvraster_*_256.npz"))
    assert len(files) == 1
    uvmap.clear_raster_cache()  # forget the in-memory copy: the next one comes from disk
    cached = uvmap.UVRaster.from_uvs(anny_subtemplate.corner_uvs, 256)
    np.testing.assert_array_equal(cached.face_id, fresh.face_id)
    np.testing.assert_array_equal(cached.barycentrics, fresh.barycentrics)
    files[0].write_bytes(b"broken")  # a corrupt entry is rebuilt
    uvmap.clear_raster_cache()
    np.testing.assert_array_equal(uvmap.UVRaster.from_uvs(anny_subtemplate.corner_uvs, 256).face_id, fresh.face_id)
    uvmap.clear_raster_cache()
