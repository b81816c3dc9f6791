"""SDF targets: the grid file format, mesh -> SDF, and registration against an SDF agreeing
with registration against the same subject as a mesh."""
from __future__ import annotations

import numpy as np
import pytest

from shert_addon.core.inputs import sdf
from shert_addon.core.registration.pipeline import Registrar, RegistrationSettings
from shert_addon.core.registration.targets import ImplicitTarget, MeshTarget, nearest_along_normals
from shert_addon.devkit.sns_bench import uv_sphere
from shert_addon.devkit.subjects import make_subject


def test_grid_file_round_trip_and_bounds(tmp_path):
    ax = np.linspace(-1, 1, 21)
    g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1)
    values = np.linalg.norm(g, axis=-1) - 0.5
    np.savez(tmp_path / "b.npz", values=values, bounds=[[-1, -1, -1], [1, 1, 1]])
    grid = sdf.load_sdf_npz(tmp_path / "b.npz")
    assert grid.spacing == pytest.approx(0.1) and np.allclose(grid.origin, -1)
    assert grid(np.array([[0.5, 0, 0], [0, 0, 0.8]])) == pytest.approx([0.0, 0.3], abs=1e-3)
    sdf.save_sdf_npz(tmp_path / "o.npz", grid)
    again = sdf.load_sdf_npz(tmp_path / "o.npz")
    assert np.array_equal(again.values, grid.values) and again.spacing == grid.spacing
    np.savez(tmp_path / "bad.npz", values=values, bounds=[[-1, -1, -1], [1, 1, 3]])
    with pytest.raises(sdf.SDFError, match="regular"):
        sdf.load_sdf_npz(tmp_path / "bad.npz")
    np.savez(tmp_path / "none.npz", values=values + 2)
    with pytest.raises(sdf.SDFError, match="no sign change"):
        sdf.load_sdf_npz(tmp_path / "none.npz")


def test_mesh_to_sdf_of_an_open_sphere_matches_the_analytic_distance():
    v, f = uv_sphere(48, 96, radius=0.3)
    keep = ~(v[f][:, :, 2] > 0.29).all(axis=1)  # a small hole at the pole: parity voting copes
    grid = sdf.mesh_to_sdf(v, f[keep], voxel_size=0.02, margin=0.1)
    ax = [grid.origin[i] + grid.spacing * np.arange(grid.values.shape[i]) for i in range(3)]
    p = np.stack(np.meshgrid(*ax, indexing="ij"), -1)
    exact = np.linalg.norm(p, axis=-1) - 0.3
    near = (np.abs(exact) < 0.02) & (p[..., 2] < 0.2)  # within a voxel, away from the hole
    assert np.abs(grid.values[near] - exact[near]).max() < 0.004  # facetting of the sphere
    assert (np.sign(grid.values) == np.sign(exact))[np.abs(exact) > 0.01].all()
    mv, mf = sdf.sdf_to_mesh(grid)
    assert np.abs(np.linalg.norm(mv, axis=1) - 0.3).max() < 0.005
    a, b, c = mv[mf[:, 0]], mv[mf[:, 1]], mv[mf[:, 2]]
    assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() > 0  # outward winding


@pytest.fixture(scope="module")
def subject(anny_body):
    return make_subject(anny_body, seed=3, scan_triangles=60_000)


def test_subject_as_sdf_registers_like_the_mesh(subject, anny_subtemplate):
    s = subject
    registrar = Registrar(anny_subtemplate)
    mesh = registrar.register(MeshTarget(s.scan.vertices, s.scan.faces), s.params)
    grid = sdf.mesh_to_sdf(s.scan.vertices, s.scan.faces, voxel_size=0.006)
    implicit = registrar.register(ImplicitTarget(grid), s.params)
    d = np.linalg.norm(mesh.posed_vertices - implicit.posed_vertices, axis=1)
    both = ~mesh.hole_mask & ~implicit.hole_mask
    assert both.mean() > 0.95 * (~mesh.hole_mask).mean()
    assert d[both].mean() < 0.002  # the bar: within 2 mm
    assert np.median(d) < 0.001

    # an analytic SDF (a callable): the grid's surface pushed out by 4 mm moves every sampled
    # (not completed) vertex out along its template normal by 4 mm, on the default path (the kept
    # parts' second cast included: its shards, once repaired, count as completed), on every part
    # (the head and face once snapped to 0 within a step of the surface: docs/benchmarks.md
    # "Issue 23, fourth pass")
    offset = registrar.register(ImplicitTarget(lambda p: grid(p) - 0.004, step=grid.spacing), s.params)
    sampled = ~implicit.completed_mask & ~offset.completed_mask
    shift = offset.displacement[sampled] - implicit.displacement[sampled]
    assert np.median(shift) == pytest.approx(0.004, abs=0.0007)
    st = anny_subtemplate
    for part in ("head", "hand.L", "foot.L"):
        on = (st.vertex_part == st.body.part_labels.index(part))[sampled]
        assert on.sum() > 500 and np.median(shift[on]) == pytest.approx(0.004, abs=0.0007), part


def test_an_implicit_ray_near_the_surface_finds_it_on_its_own_side():
    """A point 2 mm inside a plane, one grid step (6 mm) from nothing on its -n side: the cast
    finds the plane at +2 mm, not the ray's origin on the side without a crossing."""
    target = ImplicitTarget(lambda p: p[:, 2] - 0.002, step=0.006)
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.004], [0.2, 0.0, 0.002]])
    normals = np.tile([0.0, 0.0, 1.0], (3, 1))
    hits = nearest_along_normals(target, points, normals, 0.06, normal_agreement=0.0)
    assert hits.valid.all()
    assert hits.distance == pytest.approx([0.002, -0.002, 0.0], abs=1e-6)
    # a ray grazing a sphere without crossing it still takes the touch (the fallback inside the ray)
    ball = ImplicitTarget(lambda p: np.linalg.norm(p - [0.03, 0.0031, 0.0], axis=1) - 0.003, step=0.006)
    t, _, _ = ball.cast_pair(np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]), 0.06)
    assert t[0, 0] == pytest.approx(0.03, abs=1e-6) and np.isinf(t[1, 0])


def test_an_unsigned_distance_within_half_a_step_is_taken_at_the_origin():
    """An unsigned distance (no sign change) 2 mm beside the points, step 1 cm: the origin is the
    touch (as before), while a signed one 2 mm away is found on its own side."""
    points, normals = np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]])
    unsigned = ImplicitTarget(lambda p: np.abs(p[:, 2] - 0.002), step=0.01)
    hits = nearest_along_normals(unsigned, points, normals, 0.1)
    assert hits.valid.all() and hits.distance[0] == pytest.approx(0.0)
    signed = ImplicitTarget(lambda p: p[:, 2] - 0.002, step=0.01)
    hits = nearest_along_normals(signed, points, normals, 0.1)
    assert hits.valid.all() and hits.distance[0] == pytest.approx(0.002, abs=1e-6)
