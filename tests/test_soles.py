"""Issue 23, fifth pass: a kept shoe cut off at the scan's floor (a standing scan sees no sole)
gets a flat sole on the floor, joined to the shoe's sampled sides, nothing below it."""
from __future__ import annotations

import numpy as np
import pytest

from shert_addon.core.mesh_ops import face_normals, vertex_adjacency, uniform_laplacian
from shert_addon.core.registration import soles
from shert_addon.core.registration.pipeline import Registrar, RegistrationSettings
from shert_addon.core.registration.targets import MeshTarget
from shert_addon.devkit.subjects import random_params
from test_parts_shoes import _shoe_scan


def _cut_at_floor(scan_v, scan_f, shoe, depth: float = 0.02):
    """The scan without its faces below the plane ``depth`` above the shoe's lowest point (an
    open shoe, as a scanner that never looks up from the floor leaves it)."""
    cut = float(scan_v[shoe, 2].min()) + depth
    faces = scan_f[(scan_v[scan_f][:, :, 2] >= cut).all(axis=1)]
    used, faces = np.unique(faces, return_inverse=True)
    return scan_v[used], faces.reshape(-1, 3)


@pytest.fixture(scope="module")
def cut_shoe(anny_body, anny_subtemplate):
    params = random_params(anny_body, 5, pose_scale=0.3)
    scan_v, scan_f, shoe = _shoe_scan(anny_subtemplate, params)
    scan_v, faces = _cut_at_floor(scan_v, scan_f, shoe)
    target = MeshTarget(scan_v, faces)
    floor = float(scan_v[:, 2].min())
    new = Registrar(anny_subtemplate).register(target, params)
    old = Registrar(anny_subtemplate, RegistrationSettings(soles=None)).register(target, params)
    return anny_subtemplate, floor, new, old


def _foot(st, label="foot.L"):
    return np.asarray(st.vertex_part) == st.body.part_labels.index(label)


def test_the_cut_shoes_sole_lies_flat_on_the_floor(cut_shoe):
    st, floor, new, old = cut_shoe
    foot = _foot(st)
    assert new.parts["foot.L"]["source"] == "scan"
    assert abs(new.parts["foot.L"]["sole_z"] - floor) < 1e-4  # the scan's lowest plane under the shoe
    assert new.parts["foot.L"]["sole_vertices"] > 100
    z = new.posed_vertices[foot, 2] - floor
    assert z.min() > -0.002  # nothing of the shoe below the floor
    # the completed sole: down-facing faces of the template, all corners completed, near the floor
    tn = face_normals(new.template_posed, st.faces)
    sole_faces = (tn[:, 2] < -0.5) & foot[st.faces].all(1) & new.completed_mask[st.faces].all(1)
    near = sole_faces & (new.posed_vertices[st.faces][:, :, 2] < floor + 0.006).all(1)
    assert near.sum() > 100
    height = np.abs(new.posed_vertices[st.faces[near]][:, :, 2] - floor)
    assert np.percentile(height, 90) < 0.001  # on the plane, not spread over the 6 mm above it
    flat = near.copy()
    flat[near] = height.max(axis=1) < 0.0005
    n = face_normals(new.posed_vertices, st.faces[flat])
    assert flat.sum() > 100 and (n[:, 2] < 0).mean() > 0.97  # facing the floor (a bare toe's sub-mm faces may flip: 1.6 %)
    # without the flat sole the fill of the bare foot's sole goes through the floor
    assert (old.posed_vertices[foot, 2] - floor).min() < -0.004


def test_no_face_of_the_shoe_flips(cut_shoe):
    st, floor, new, old = cut_shoe
    foot_faces = _foot(st)[st.faces].any(1)
    cos = np.einsum("ij,ij->i", face_normals(new.posed_vertices, st.faces), face_normals(new.template_posed, st.faces))
    assert (cos[foot_faces] < 0).sum() <= (np.einsum("ij,ij->i", face_normals(old.posed_vertices, st.faces),
                                                        face_normals(old.template_posed, st.faces))[foot_faces] < 0).sum()


def test_a_sole_the_scan_saw_is_left_alone(anny_body, anny_subtemplate):
    """A bare foot scanned whole (the scan the posed template): no plane, nothing moved."""
    params = random_params(anny_body, 5, pose_scale=0.3)
    st = anny_subtemplate
    posed = st.pose(params.shape, params.pose).vertices
    result = Registrar(st).register(MeshTarget(posed, st.faces), params)
    assert all("sole_z" not in result.parts[k] for k in ("foot.L", "foot.R"))


def test_flatten_sole_on_a_grid():
    """A bowl-shaped completed patch below z = 0 framed by fixed samples comes out flat on z = 0,
    the samples unmoved."""
    k = 21
    x, y = np.meshgrid(np.linspace(-1, 1, k), np.linspace(-1, 1, k))
    posed = np.stack([x.ravel(), y.ravel(), 0.05 + 0.0 * x.ravel()], 1) * [0.05, 0.05, 1.0]
    quads = np.array([[i * k + j, i * k + j + 1, (i + 1) * k + j] for i in range(k - 1) for j in range(k - 1)]
                     + [[i * k + j + 1, (i + 1) * k + j + 1, (i + 1) * k + j] for i in range(k - 1) for j in range(k - 1)])
    faces = quads[:, ::-1]  # facing down (-z), as a sole does
    r2 = (x ** 2 + y ** 2).ravel()
    final = posed.copy()
    final[:, 2] = 0.05 - 0.08 * np.clip(1.0 - r2, 0.0, None)  # a blob 3 cm through the floor at the centre
    sampled = r2 > 0.8
    adj = vertex_adjacency(faces, len(posed))
    lap = uniform_laplacian(faces, len(posed), adj)
    normals = np.tile([0.0, 0.0, -1.0], (len(posed), 1))
    out, sole = soles.flatten_sole(final, posed, normals, sampled, np.ones(len(posed), bool), ~sampled, 0.0, lap, adj)
    assert sole.sum() > 0.5 * (~sampled).sum()
    assert np.abs(out[sole, 2]).max() < 1e-9 and out[:, 2].min() > -1e-6
    assert np.array_equal(out[sampled], final[sampled])
