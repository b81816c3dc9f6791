"""Tests of the virtual scanner (shert_addon.core.synthetic)."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from shert_addon.core import mesh_ops
from shert_addon.devkit import synthetic

SMALL_TRIANGLES = 80_000  # fast test setting (~1 s per scan on 2 cores)


def sample_surface(vertices, faces, n, seed=0):
    """(n, 3) points uniformly distributed on a triangle mesh."""
    rng = np.random.default_rng(seed)
    area = mesh_ops.face_areas(vertices, faces)
    f = rng.choice(len(faces), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    t = vertices[faces[f]]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])


@pytest.fixture(scope="module")
def body():
    return synthetic.stick_figure_mesh(0.01)


@pytest.fixture(scope="module")
def small_voxel(body):
    return synthetic.voxel_size_for_triangles(*body, SMALL_TRIANGLES)


@pytest.fixture(scope="module")
def body_scan(body, small_voxel):
    return synthetic.virtual_scan(*body, voxel_size=small_voxel, seed=0)


@pytest.fixture(scope="module")
def sphere():
    centre, radius = np.array([0.1, -0.2, 1.0]), 0.3
    v, f = synthetic.implicit_mesh(lambda p: np.linalg.norm(p - centre, axis=1) - radius,
                                   centre - radius, centre + radius, 0.01)
    return v, f, centre, radius


def test_stick_figure_is_closed_human_like(body):
    v, f = body
    edges, face_edges = mesh_ops.unique_edges(f)
    assert np.all(np.bincount(face_edges.ravel()) == 2)  # closed 2-manifold edges
    assert 1.6 < v[:, 2].max() < 1.9 and abs(v[:, 2].min()) < 1e-3
    assert v[:, 1].min() < -0.15  # feet point forward (-Y)
    n = mesh_ops.face_normals(v, f)
    c = v[f].mean(axis=1)
    head = c[:, 2] > 1.6
    assert np.mean(np.sum(n[head] * (c[head] - [0, 0, 1.62]), axis=1) > 0) > 0.99  # outward


def test_sphere_scan_is_accurate(sphere):
    v, f, centre, radius = sphere
    scan = synthetic.virtual_scan(v, f, voxel_size=0.005, depth_noise_std=0.0005)
    r = np.linalg.norm(scan.vertices - centre, axis=1)
    assert np.abs(r - radius).mean() < 0.002
    assert np.abs(r - radius).max() < 0.006
    n = mesh_ops.vertex_normals(scan.vertices, scan.faces)
    assert np.mean(np.sum(n * (scan.vertices - centre), axis=1) > 0) > 0.99  # outward faces


def test_holes_only_where_cameras_cannot_see(body, body_scan):
    v, f = body
    scan_points = cKDTree(sample_surface(body_scan.vertices, body_scan.faces, 1_000_000))
    n = mesh_ops.vertex_normals(v, f)
    sole = (v[:, 2] < 0.01) & (n[:, 2] < -0.9)
    # sole interior: at least 2 cm from any vertex not facing down
    edge_dist, _ = cKDTree(v[n[:, 2] > -0.5]).query(v[sole])
    interior = v[sole][edge_dist > 0.02]
    assert len(interior) > 50
    assert scan_points.query(interior)[0].min() > 0.01
    chest = (v[:, 2] > 1.1) & (v[:, 2] < 1.3) & (np.abs(v[:, 0]) < 0.08) & (n[:, 1] < -0.9)
    assert chest.sum() > 50
    assert scan_points.query(v[chest])[0].max() < 0.003


def test_scan_is_close_to_body(body, body_scan):
    gt = cKDTree(sample_surface(*body, 1_000_000))
    d, _ = gt.query(body_scan.vertices)
    assert d.mean() < 0.002 and np.percentile(d, 99) < 0.005


def test_scan_has_own_topology(body, body_scan):
    v, f = body
    d, _ = cKDTree(v).query(body_scan.vertices)
    assert d.min() > 1e-6
    assert len(body_scan.vertices) != len(v)


def test_scan_is_clean(body_scan):
    v, f = body_scan.vertices, body_scan.faces
    assert v.dtype == np.float64 and f.dtype == np.int64 and f.shape[1] == 3
    assert np.all(mesh_ops.face_areas(v, f) > 0)
    assert np.all(np.diff(np.sort(f, axis=1), axis=1) > 0)
    assert np.array_equal(np.unique(f), np.arange(len(v)))  # no unused vertices
    counts = np.bincount(mesh_ops.face_components(f))
    assert counts.min() >= 0.01 * counts.max()


def test_same_seed_same_scan_other_seed_other_noise(body, small_voxel, body_scan):
    again = synthetic.virtual_scan(*body, voxel_size=small_voxel, seed=0)
    assert np.array_equal(again.vertices, body_scan.vertices)
    assert np.array_equal(again.faces, body_scan.faces)
    other = synthetic.virtual_scan(*body, voxel_size=small_voxel, seed=1)
    if len(other.vertices) == len(body_scan.vertices):
        assert not np.allclose(other.vertices, body_scan.vertices)
    d, _ = cKDTree(body_scan.vertices).query(other.vertices)
    assert np.median(d) > 1e-5 and d.mean() < 0.005  # different noise, same body


@pytest.mark.parametrize("target", [50_000, 150_000])
def test_voxel_size_for_triangles(body, target):
    voxel = synthetic.voxel_size_for_triangles(*body, target)
    scan = synthetic.virtual_scan(*body, voxel_size=voxel, colors=False)
    assert 0.7 * target < len(scan.faces) < 1.3 * target


def test_marching_cubes_ignores_unobserved_cubes():
    grid = synthetic._Grid(np.zeros(3), 1.0, (10, 10, 10))
    volume = np.broadcast_to(np.arange(10.0)[:, None, None] - 4.5, grid.shape).astype(np.float32)
    mask = np.zeros(grid.shape, bool)
    mask[:5] = True  # the crossing at x = 4.5 has an unobserved end
    assert len(synthetic._extract(volume, np.ones_like(mask), grid)[1]) > 0
    for observed in (mask, ~mask):  # either end of the crossing unobserved
        with pytest.raises(RuntimeError):  # skimage: no surface found
            synthetic._extract(volume, observed, grid)
    mask[:] = False
    mask[:, :5] = True  # rows y = 0..4 observed everywhere
    verts, faces = synthetic._extract(volume, mask, grid)
    assert len(faces) > 0 and verts[np.unique(faces)][:, 1].max() <= 4.0 + 1e-9


def test_clothing_displacement(body):
    v, f = body
    d = synthetic.clothing_displacement(v, f, seed=3, amplitude=0.01)
    assert d.shape == (len(v),) and d.min() >= 0 and d.max() == pytest.approx(0.01)
    assert np.array_equal(d, synthetic.clothing_displacement(v, f, seed=3, amplitude=0.01))
    assert np.abs(d - synthetic.clothing_displacement(v, f, seed=4, amplitude=0.01)).max() > 1e-3
    edges, _ = mesh_ops.unique_edges(f)
    jump = np.abs(d[edges[:, 0]] - d[edges[:, 1]])
    assert jump.max() < 0.2 * 0.01 and jump.mean() < 0.02 * 0.01  # smooth on 1 cm edges


def test_clothed_scan_lies_outside_body(body, small_voxel):
    v, f = body
    d = synthetic.clothing_displacement(v, f, seed=2, amplitude=0.02)
    clothed = v + d[:, None] * mesh_ops.vertex_normals(v, f)
    scan = synthetic.virtual_scan(clothed, f, voxel_size=small_voxel, colors=False)
    inside = synthetic.stick_figure_sdf(scan.vertices)
    assert np.mean(inside > -0.002) > 0.99 and inside.mean() > 0.005


def test_colors_depend_on_position(body, body_scan):
    c = body_scan.colors
    assert c.shape == (len(body_scan.vertices), 3) and c.dtype == np.float32
    assert c.min() >= 0 and c.max() <= 1
    z_range = (body[0][:, 2].min(), body[0][:, 2].max())
    assert np.array_equal(c, synthetic.clothing_colors(body_scan.vertices, z_range, seed=0))
    z = body_scan.vertices[:, 2]
    shoes, shirt = c[z < 0.05].mean(axis=0), c[(z > 1.0) & (z < 1.3)].mean(axis=0)
    assert np.abs(shoes - shirt).max() > 0.05


def test_fixed_image_size_fits_body(body):
    v, _ = body
    cams = synthetic.ring_cameras(v, n_cameras=6, camera_heights=(0.3, 0.9), image_size=(480, 640))
    assert len(cams) == 12
    for cam in cams:
        assert (cam.width, cam.height) == (480, 640)
        u, w, z = cam.project(v)
        assert z.min() > 0.5 and u.min() >= 0 and w.min() >= 0
        assert u.max() < cam.width and w.max() < cam.height


def test_transforms_round_trip():
    rotation, translation = synthetic.random_rigid_transform(5, max_angle_deg=90, max_translation=0.5)
    assert np.allclose(rotation @ rotation.T, np.eye(3)) and np.linalg.det(rotation) == pytest.approx(1)
    assert np.all(np.abs(translation) <= 0.5)
    p = np.random.default_rng(0).normal(size=(100, 3))
    q = synthetic.apply_transform(p, rotation, translation, scale=1000.0)
    back = synthetic.apply_transform(q - translation, rotation.T, None, scale=1e-3)
    assert np.allclose(back, p)
