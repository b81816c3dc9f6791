"""Tests for shert_addon.core.metrics.measures.  Run the timing by hand:
``.venv/bin/python tests/test_metrics.py``."""
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shert_addon.core import mesh_ops
from shert_addon.core.metrics import measures as metrics  # noqa: E402


# ---------------------------------------------------------------------------
# test meshes
# ---------------------------------------------------------------------------

def icosphere(level: int, radius: float = 1.0):
    """Unit icosphere (20 * 4**level faces, outward CCW) scaled by ``radius``."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(level):
        edges, fe = mesh_ops.unique_edges(f)
        mid = v[edges].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        e = fe + len(v)
        v = np.concatenate([v, mid])
        a, b, c = f.T
        ab, bc, ca = e.T
        f = np.concatenate([np.stack(x, axis=1) for x in
                            ([a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca])])
    return v * radius, f


def grid(n: int, size: float = 1.0):
    """Flat n x n square grid in the z = 0 plane, 2 n^2 faces."""
    x = np.linspace(0.0, size, n + 1)
    gx, gy = np.meshgrid(x, x, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    b, c, d = a + n + 1, a + n + 2, a + 1
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def torus(nu: int, nv: int, big: float = 0.5, small: float = 0.2):
    """Torus grid, 2 nu nv faces."""
    u, w = np.meshgrid(np.arange(nu) * 2 * np.pi / nu, np.arange(nv) * 2 * np.pi / nv, indexing="ij")
    v = np.stack([(big + small * np.cos(w)) * np.cos(u), (big + small * np.cos(w)) * np.sin(u),
                  small * np.sin(w)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a, b = i * nv + j, ((i + 1) % nu) * nv + j
    c, d = ((i + 1) % nu) * nv + (j + 1) % nv, i * nv + (j + 1) % nv
    return v, np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])


def rotation(axis: int, degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def reference_closest(p, a, b, c):
    """Scalar region-based closest point on triangle (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return a
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        return a + d1 / (d1 - d3) * ab
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        return a + d2 / (d2 - d6) * ac
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        return b + (d4 - d3) / ((d4 - d3) + (d5 - d6)) * (c - b)
    den = 1.0 / (va + vb + vc)
    return a + ab * vb * den + ac * vc * den


def tricky_points(v, f, rng, n):
    """Points near vertices, near edge points, on faces (+ normal offsets) and far away."""
    tri = v[f]
    scale = np.ptp(v, axis=0).max()
    pick = rng.integers(0, len(f), n)
    near_v = tri[pick, rng.integers(0, 3, n)] + rng.normal(scale=1e-3 * scale, size=(n, 3))
    t = rng.random((n, 1))
    e = rng.integers(0, 3, n)
    near_e = (tri[pick, e] * t + tri[pick, (e + 1) % 3] * (1 - t)
              + rng.normal(scale=1e-2 * scale, size=(n, 3)))
    on, sf = metrics.sample_surface(v, f, n, seed=int(rng.integers(1 << 30)))
    off = on + mesh_ops.face_normals(v, f)[sf] * rng.normal(scale=0.05 * scale, size=(n, 1))
    far = v.mean(axis=0) + rng.normal(size=(n // 4, 3)) * 30 * scale
    return np.concatenate([near_v, near_e, on, off, far])


def brute_force(points, v, f):
    tri = v[f]
    q, d2 = metrics.point_triangle_closest(points[:, None], tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])
    return np.sqrt(d2.min(axis=1))


# ---------------------------------------------------------------------------
# exact distances
# ---------------------------------------------------------------------------

def test_point_triangle_kernel_matches_region_reference():
    rng = np.random.default_rng(1)
    tri = rng.normal(size=(300, 3, 3))
    tri[:10, 2] = tri[:10, 0] + 0.5 * (tri[:10, 1] - tri[:10, 0])  # collinear (degenerate)
    tri[10:15, 1] = tri[10:15, 0]                                   # repeated vertex
    tri[15:40, 2] = (0.5 * (tri[15:40, 0] + tri[15:40, 1])
                     + 1e-3 * rng.normal(size=(25, 3)))  # slivers
    pts = np.concatenate([rng.normal(size=(300, 3)) * 2,
                          tri[:, 0] + rng.normal(scale=1e-3, size=(300, 3)),
                          0.5 * (tri[:, 1] + tri[:, 2]) + rng.normal(scale=1e-3, size=(300, 3)),
                          rng.normal(size=(300, 3)) * 100])
    tri = np.tile(tri, (4, 1, 1))
    q, d2 = metrics.point_triangle_closest(pts, tri[:, 0], tri[:, 1], tri[:, 2])
    ok = np.arange(len(pts)) % 300 >= 15  # the scalar reference divides by zero on degenerate ones
    ref = np.array([reference_closest(p, *t) for p, t in zip(pts[ok], tri[ok])])
    d = np.sqrt(d2)
    assert np.allclose(d[ok], np.linalg.norm(pts[ok] - ref, axis=1), atol=1e-9, rtol=1e-9)
    assert np.allclose(np.linalg.norm(pts - q, axis=1), d, atol=1e-12)
    # degenerate triangles: the answer is the nearest point of the three segments
    dense = np.linspace(0, 1, 2001)[:, None, None]
    for i in range(15):
        seg = np.concatenate([tri[i, s] + dense * (tri[i, (s + 1) % 3] - tri[i, s]) for s in range(3)])
        assert d[i] <= np.linalg.norm(seg[:, 0] - pts[i], axis=1).min() + 1e-9


@pytest.mark.parametrize("mesh", ["sphere", "soup", "grid"])
def test_closest_points_exact_against_brute_force(mesh):
    rng = np.random.default_rng(7)
    if mesh == "sphere":
        v, f = icosphere(3)
        v = v * (1 + 0.05 * rng.normal(size=(len(v), 1)))
    elif mesh == "soup":  # sizes over 3 orders of magnitude -> split triangles, several classes
        v = rng.normal(size=(600, 3))
        f = np.arange(600).reshape(-1, 3)
        centre = rng.normal(size=(200, 1, 3))
        v = (centre + (v.reshape(200, 3, 3) - centre) * 10.0 ** rng.uniform(-3, 0.5, (200, 1, 1))).reshape(-1, 3)
    else:
        v, f = grid(20)
    pts = tricky_points(v, f, rng, 500)
    index = metrics.ClosestPointIndex(v, f)
    if mesh == "soup":
        assert len(index.classes) > 1 and index.all.n > len(f)
    d, q, fi = index.query(pts)
    ref = brute_force(pts, v, f)
    assert np.allclose(d, ref, rtol=1e-10, atol=1e-12)
    # the closest point lies on the reported face and at the reported distance
    tri = v[f[fi]]
    _, d_face = metrics.point_triangle_closest(pts, tri[:, 0], tri[:, 1], tri[:, 2])
    assert np.allclose(np.sqrt(d_face), d, rtol=1e-10, atol=1e-12)
    assert np.allclose(np.linalg.norm(pts - q, axis=1), d, rtol=1e-10, atol=1e-12)


def test_large_mesh_passes_in_face_chunks_give_the_same_bits(monkeypatch):
    """The index's face frames and the sampler's areas, a chunk of faces at a time (what a
    2M-face scan needs to stay under its memory budget), equal the whole-mesh pass bit for
    bit; int32 faces index as they are."""
    rng = np.random.default_rng(5)
    v = rng.normal(size=(900, 3))
    f = np.arange(900).reshape(-1, 3)
    pts = tricky_points(v, f, rng, 300)
    whole = metrics.ClosestPointIndex(v, f).query(pts), metrics.sample_surface(v, f, 500, 2)
    monkeypatch.setattr(metrics, "_CHUNK", 7)
    chunked = metrics.ClosestPointIndex(v, f.astype(np.int32)).query(pts), metrics.sample_surface(v, f, 500, 2)
    for a, b in zip(whole[0] + whole[1], chunked[0] + chunked[1]):
        np.testing.assert_array_equal(a, b)
    assert np.allclose(whole[0][0], brute_force(pts, v, f), rtol=1e-10, atol=1e-12)


def test_closest_points_small_chunks_and_tiny_k_stay_exact():
    rng = np.random.default_rng(3)
    v, f = icosphere(2)
    pts = tricky_points(v, f, rng, 200)
    index = metrics.ClosestPointIndex(v, f, k=1, max_pairs=64)
    d, _, _ = index.query(pts)
    assert np.allclose(d, brute_force(pts, v, f), rtol=1e-10, atol=1e-12)
    assert metrics.closest_points(np.zeros((0, 3)), v, f)[0].shape == (0,)


# ---------------------------------------------------------------------------
# sampling and distance metrics
# ---------------------------------------------------------------------------

def test_sample_surface_area_weighted_and_deterministic():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [8, 0, 0], [5, 2, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])  # areas 0.5 and 3
    p, fi = metrics.sample_surface(v, f, 40_000, seed=5)
    p2, fi2 = metrics.sample_surface(v, f, 40_000, seed=5)
    assert np.array_equal(p, p2) and np.array_equal(fi, fi2)
    assert not np.array_equal(p, metrics.sample_surface(v, f, 40_000, seed=6)[0])
    assert abs((fi == 1).mean() - 3 / 3.5) < 0.01
    d, _, _ = metrics.closest_points(p, v[f[1]], np.array([[0, 1, 2]]))
    assert np.all(d[fi == 1] < 1e-12)
    # uniform inside the triangle: the mean is the centroid
    assert np.allclose(p[fi == 1].mean(axis=0), v[3:].mean(axis=0), atol=0.02)


def test_p2s_direction_ground_truth_to_result():
    """A result covering only half of the ground truth: its own surface lies on the GT
    (result -> GT = 0) but half the GT is far from it, which the paper's P2S counts."""
    v, f = icosphere(4)
    half = f[(v[f][:, :, 2] > 0).all(axis=1)]
    m = metrics.registration_metrics(v, half, v, f, n_points=20_000)
    assert m["p2s_result_to_gt_cm"] < 1e-6
    assert m["p2s_cm"] > 20.0  # the lower half is ~0.5-1 m from the upper one (unit sphere)
    assert 0.45 < m["p2s_over_3cm_fraction"] < 0.55  # about the lower half
    assert np.isclose(m["chamfer_cm"], 0.5 * (m["p2s_cm"] + m["p2s_result_to_gt_cm"]))


def test_sphere_p2s_is_one_centimetre():
    v, f = icosphere(4)
    assert abs(metrics.p2s_cm(v, f, v * 1.01, f, n_points=20_000) - 1.0) < 0.02
    assert abs(metrics.p2s_cm(v * 1.01, f, v, f, n_points=20_000) - 1.0) < 0.02
    assert abs(metrics.chamfer_cm(v, f, v * 1.01, f, n_points=20_000) - 1.0) < 0.02
    assert abs(metrics.p2s_cm(v, f, v * 1.01, f, n_points=20_000, scale=2.0) - 2.0) < 0.04


def test_chamfer_with_itself_is_zero():
    v, f = icosphere(3)
    assert metrics.chamfer_cm(v, f, v, f, n_points=20_000) < 1e-9


def test_icon_scale():
    v, f = icosphere(1)
    assert np.isclose(metrics.icon_scale(v * [1, 1, 0.9]), 1.758 / 1.8)
    assert np.isclose(metrics.icon_scale(v * [1, 0.5, 1], up_axis=1), 1.758 / 1.0)


# ---------------------------------------------------------------------------
# quality and holes
# ---------------------------------------------------------------------------

def test_triangle_quality_known_values():
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0], [0, 1, 0]], float)
    eq = metrics.mesh_quality(v, np.array([[0, 1, 2]]))
    assert np.isclose(eq["g_avg"], 1.0) and eq["theta_lt30_pct"] == 0.0
    # right isosceles, legs 1: area 1/2, semi-perimeter (2 + sqrt 2)/2, longest sqrt 2
    # G = 2 sqrt3 (1/2) / ((2 + sqrt2)/2 * sqrt2) = sqrt3 / (sqrt2 + 1) = sqrt3 (sqrt2 - 1)
    g, angle = mesh_ops.triangle_quality(v, np.array([[0, 1, 3]]))
    assert np.isclose(g[0], np.sqrt(3) * (np.sqrt(2) - 1)) and np.isclose(angle[0], 45.0)
    thin = np.array([[0, 0, 0], [1, 0, 0], [0.5, 0.1, 0]], float)
    both = np.concatenate([v[:3], thin])
    q = metrics.mesh_quality(both, np.array([[0, 1, 2], [3, 4, 5]]))
    assert np.isclose(q["theta_lt30_pct"], 50.0) and q["g_avg"] < 1.0


def test_hole_fraction_known_case():
    v, f = grid(4)  # unit square, 32 equal faces
    hole = v[:, 0] < 0.1  # the 5 vertices on the x = 0 border
    # faces touching x = 0: the first column of squares, 8 of 32 faces
    assert np.isclose(metrics.hole_fraction(hole, v, f), 8 / 32)
    assert np.isclose(metrics.hole_vertex_fraction(hole), 5 / 25)
    assert metrics.hole_fraction(np.zeros(len(v), bool), v, f) == 0.0
    # area weighting: stretch the hole column to twice the width -> 2/5 of the area
    v2 = v.copy()
    v2[:, 0] = np.where(v[:, 0] > 0.2, v[:, 0] + 0.25, v[:, 0] * 2)
    assert np.isclose(metrics.hole_fraction(hole, v2, f), 0.5 / 1.25)


def test_registration_metrics_and_outside_holes():
    gt_v, f = icosphere(4)
    res_v = gt_v.copy()
    hole = gt_v[:, 2] > 0.8  # inpainted cap, pushed 5 cm out
    res_v[hole] *= 1.05
    m = metrics.registration_metrics(res_v, f, gt_v, f, hole, n_points=20_000)
    assert set(m) >= {"p2s_cm", "chamfer_cm", "g_avg", "theta_lt30_pct", "hole_fraction",
                      "chamfer_cm_outside_holes", "p2s_result_to_gt_cm"}
    assert np.isclose(m["chamfer_cm"], metrics.chamfer_cm(res_v, f, gt_v, f, n_points=20_000))
    # P2S in the paper's (ICON's) direction: ground-truth samples -> result surface
    assert np.isclose(m["p2s_cm"], metrics.p2s_cm(gt_v, f, res_v, f, n_points=20_000, seed=1))
    assert np.isclose(m["p2s_result_to_gt_cm"], metrics.p2s_cm(res_v, f, gt_v, f, n_points=20_000))
    assert np.isclose(m["chamfer_cm_outside_holes"],
                      metrics.chamfer_cm_outside_holes(res_v, f, gt_v, f, hole, n_points=20_000))
    assert m["chamfer_cm"] > 0.3 and m["chamfer_cm_outside_holes"] < 0.05
    # the cap is 10 % of the sphere's height: area fraction 0.1 (plus the face ring)
    assert 0.1 < m["hole_fraction"] < 0.13
    assert 0.9 < m["g_avg"] < 1.0 and m["theta_lt30_pct"] == 0.0


# ---------------------------------------------------------------------------
# normals
# ---------------------------------------------------------------------------

def test_point_normal_consistency():
    v, f = icosphere(3)
    box = v * [1.0, 0.5, 0.3]  # no rotational symmetry about z
    assert metrics.normal_consistency(box, f, box, f, n_points=5000) > 1 - 1e-9
    rotated = box @ rotation(2, 40).T
    assert metrics.normal_consistency(box, f, rotated, f, n_points=5000) < 0.95
    # point-based consistency ignores orientation
    assert metrics.normal_consistency(box, f, box, f[:, ::-1], n_points=5000) > 1 - 1e-9


def test_rendered_normals_front_view():
    v, f = icosphere(4)
    n, hit = metrics.render_normal_images(v, f, resolution=64)
    assert n.shape == (4, 64, 64, 3) and hit.shape == (4, 64, 64)
    # the disc covers pi/4 (r / half)^2 of each image (half = 1.01 r)
    assert np.allclose(hit.mean(axis=(1, 2)), np.pi / 4 / 1.01 ** 2, atol=0.02)
    assert np.allclose(n[:, 32, 32], [0, 0, 1], atol=0.05)  # centre faces the camera
    assert n[0, 32, 60, 0] > 0.8 and n[0, 4, 32, 1] > 0.8   # right edge +x, top +y
    assert np.all(n[~hit] == 0)


def test_rendered_normal_error():
    v, f = icosphere(3)
    body = v * [0.3, 0.2, 0.9]
    assert metrics.normal_image_error(body, f, body, f, resolution=64) == 0.0
    flipped = metrics.normal_image_error(body, f, body, f[:, ::-1], resolution=64)
    assert np.isclose(flipped, 4.0, atol=0.05)  # raw: |n - (-n)|^2 = 4 on every hit pixel
    colour = metrics.normal_image_error(body, f, body, f[:, ::-1], resolution=64, encoding="color")
    assert np.isclose(colour, 1.0, atol=0.02)
    tilted = metrics.normal_image_error(body, f, body @ rotation(0, 20).T, f, resolution=64)
    assert 0.05 < tilted < 2.0
    assert metrics.normal_image_error(body, f, body, f, resolution=64, smooth=False) == 0.0


# ---------------------------------------------------------------------------
# manual timing
# ---------------------------------------------------------------------------

def _timing():
    for name, (v, f) in (("torus 1000x250", torus(1000, 250)), ("icosphere L7", icosphere(7)),
                         ("icosphere L8", icosphere(8))):
        t0 = time.perf_counter()
        index = metrics.ClosestPointIndex(v, f)
        build = time.perf_counter() - t0
        pts, _ = metrics.sample_surface(v, f, 200_000, seed=1)
        for noise in (0.0, 0.005, 0.02):
            p = pts + np.random.default_rng(0).normal(scale=noise, size=pts.shape)
            t0 = time.perf_counter()
            index.query(p)
            print(f"{name}: {len(f)} faces, build {build:.2f}s, 200k points "
                  f"(noise {noise * 100:.1f} cm) {time.perf_counter() - t0:.2f}s")
    v, f = icosphere(7)
    t0 = time.perf_counter()
    metrics.normal_image_error(v, f, v * 1.01, f, resolution=256)
    print(f"normal_image_error 256^2 x 4 views x 2 meshes ({len(f)} faces): {time.perf_counter() - t0:.2f}s")


if __name__ == "__main__":
    _timing()


# ---------------------------------------------------------------------------
# issue 26, third pass: the same figures, cheaper
# ---------------------------------------------------------------------------

def _reference_quality(v, f):
    """triangle_quality and edge_lengths as they were: (M, 3) stacks, an arccos per corner."""
    t = v[f]
    lengths = np.stack([np.linalg.norm(t[:, 1] - t[:, 2], axis=1), np.linalg.norm(t[:, 2] - t[:, 0], axis=1),
                        np.linalg.norm(t[:, 0] - t[:, 1], axis=1)], axis=1)
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    g = 2.0 * np.sqrt(3.0) * area / np.maximum(0.5 * lengths.sum(axis=1) * lengths.max(axis=1), 1e-30)
    a, b, c = lengths.T
    cos = np.stack([(b**2 + c**2 - a**2) / np.maximum(2 * b * c, 1e-30), (c**2 + a**2 - b**2) / np.maximum(2 * c * a, 1e-30),
                    (a**2 + b**2 - c**2) / np.maximum(2 * a * b, 1e-30)], axis=1)
    return lengths, area, g, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).min(axis=1)


def _reference_frames(v, f):
    """The index's face frames as they were, from (M, 3, 3) corners."""
    tri = v[f]
    c = tri.mean(axis=1)
    radius = np.sqrt(metrics._dot(tri - c[:, None], tri - c[:, None]).max(axis=1))
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return c, radius, np.where(length > 0, n / np.maximum(length, 1e-300), 0.0)


def _reference_morton(points):
    lo = points.min(axis=0)
    span = max(float((points.max(axis=0) - lo).max()), 1e-30)
    grid = ((points - lo) / span * 1023).astype(np.uint64)
    code = np.zeros(len(points), dtype=np.uint64)
    for a in range(3):
        x = grid[:, a].copy()
        for shift, mask in ((16, 0x030000FF), (8, 0x0300F00F), (4, 0x030C30C3), (2, 0x09249249)):
            x = (x | (x << np.uint64(shift))) & np.uint64(mask)
        code |= x << np.uint64(a)
    return np.argsort(code, kind="stable")


def test_column_passes_give_the_same_bits_as_the_array_passes():
    """Triangle quality, edge lengths, areas, the index's face frames and Morton order computed
    by coordinate column (issue 26's cheaper metrics) equal the (M, 3)-array formulas bit for
    bit, on a skewed mesh with degenerate and needle faces: report.json's figures do not move."""
    rng = np.random.default_rng(9)
    v, f = icosphere(3)
    v = v * [1.0, 0.4, 1.7] + rng.normal(0, 0.02, v.shape)
    f = np.concatenate([f, [[0, 0, 1], [2, 3, 3]]])  # two degenerate faces
    v[5] = v[6] + 1e-9  # a needle
    lengths, area, g, angle = _reference_quality(v, f)
    g2, angle2 = mesh_ops.triangle_quality(v, f)
    np.testing.assert_array_equal(mesh_ops.edge_lengths(v, f), lengths)
    np.testing.assert_array_equal(mesh_ops.face_areas(v, f), area)
    np.testing.assert_array_equal(g2, g)
    np.testing.assert_array_equal(angle2, angle)
    for a, b in zip(metrics._face_frames(v, f), _reference_frames(v, f)):
        np.testing.assert_array_equal(a, b)
    pts = rng.normal(size=(5000, 3)) * [1, 3, 0.2]
    np.testing.assert_array_equal(metrics._morton_order(pts), _reference_morton(pts))


def test_registration_metrics_exact_against_brute_force():
    """The cheaper index still gives exact distances: the P2S of registration_metrics equals
    the brute-force closest-triangle mean of the same samples (to float rounding)."""
    rng = np.random.default_rng(4)
    res_v, res_f = icosphere(3)
    gt_v, gt_f = icosphere(2, 1.02)
    gt_v = gt_v + rng.normal(0, 0.005, gt_v.shape)
    m = metrics.registration_metrics(res_v, res_f, gt_v, gt_f, np.zeros(len(res_v), bool), n_points=400)
    pts, _ = metrics.sample_surface(gt_v, gt_f, 400, 1)
    assert np.isclose(m["p2s_cm"], brute_force(pts, res_v, res_f).mean() * 100, rtol=1e-10)
    pts, _ = metrics.sample_surface(res_v, res_f, 400, 0)
    assert np.isclose(m["p2s_result_to_gt_cm"], brute_force(pts, gt_v, gt_f).mean() * 100, rtol=1e-10)
