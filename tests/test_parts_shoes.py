"""Issue 23, fourth pass: a shoe over the template's bare foot is taken from the scan (cast
along smoothed normals, its faces tested for folds, not shrunk back by the 3 x stretch test);
a foot the scan shows only as noise goes to the template."""
from __future__ import annotations

import numpy as np
import pytest

from shert_addon.core.mesh_ops import dilate_vertex_mask, vertex_normals
from shert_addon.core.metrics.measures import ClosestPointIndex
from shert_addon.core.registration import parts
from shert_addon.core.registration.pipeline import Registrar, RegistrationSettings
from shert_addon.core.registration.targets import MeshTarget
from shert_addon.devkit.subjects import random_params


def _shoe_scan(st, params, noise: float = 0.0, seed: int = 0):
    """(scan vertices, faces, the shoe's vertices (N,) bool): the posed sub-template with its
    left foot inside a shoe: the foot smoothed into a blob (no toes) and pushed 1.8 cm out along
    smoothed normals, ramped in over the eight rings above the ankle's edge; ``noise`` (m):
    a random offset per shoe vertex (a shredded scan: 4 mm reads 1.8 mm rough, over the 1.1 mm a
    partly seen foot may be)."""
    posed = st.pose(params.shape, params.pose).vertices.astype(np.float64)
    foot = np.asarray(st.vertex_part) == st.body.part_labels.index("foot.L")
    ramp = np.zeros(len(posed))
    inside = foot.copy()
    for k in range(8):  # rings in from the ankle's edge
        edge = inside & dilate_vertex_mask(~inside, st.adjacency, 1)
        ramp[edge] = k / 8.0
        inside &= ~edge
    ramp[inside] = 1.0
    blob = posed.copy()
    deg = np.asarray(st.adjacency.sum(axis=1)).ravel()
    for _ in range(200):  # the toes melted into a shoe's toe box
        blob = np.where(foot[:, None], blob + 0.5 * ((st.adjacency @ blob) / deg[:, None] - blob), blob)
    normals = parts.smoothed_normals(blob, vertex_normals(blob, st.faces), st.adjacency, foot, 0.03)
    shoe = np.where(foot[:, None], ramp[:, None] * (blob + 0.018 * normals) + (1 - ramp[:, None]) * posed, posed)
    if noise:
        shoe[foot] += np.random.default_rng(seed).normal(0.0, noise, (int(foot.sum()), 3))
    return shoe, st.faces, foot & (ramp > 0.5)


@pytest.fixture(scope="module")
def shoe_case(anny_body, anny_subtemplate):
    params = random_params(anny_body, 5, pose_scale=0.3)
    return anny_subtemplate, params, _shoe_scan(anny_subtemplate, params)


def _shoe_distance_cm(result, scan_v, shoe):
    """Mean distance (cm) from the scan's shoe vertices to the result."""
    return float(ClosestPointIndex(result.posed_vertices, result.faces).query(scan_v[shoe])[0].mean() * 100.0)


def test_a_shoe_is_taken_from_the_scan_not_shrunk_back_onto_the_bare_foot(shoe_case):
    st, params, (scan_v, scan_f, shoe) = shoe_case
    target = MeshTarget(scan_v, scan_f)
    new = Registrar(st).register(target, params)
    old = Registrar(st, RegistrationSettings(resample_parts=parts.PartResample(smooth_parts=()))).register(
        target, params)
    assert new.parts["foot.L"]["source"] == "scan" and old.parts["foot.L"]["source"] == "scan"
    near_new, near_old = _shoe_distance_cm(new, scan_v, shoe), _shoe_distance_cm(old, scan_v, shoe)
    assert near_new < 0.5 and near_new < 0.5 * near_old, (near_new, near_old)  # the shoe, not the bare foot
    foot = np.asarray(st.vertex_part) == st.body.part_labels.index("foot.L")
    assert new.hole_mask[foot].mean() < old.hole_mask[foot].mean()
    right = np.asarray(st.vertex_part) == st.body.part_labels.index("foot.R")  # the bare foot: as before
    assert np.abs(new.posed_vertices[right] - old.posed_vertices[right]).max() < 1e-3


def test_a_shoe_the_scan_shows_as_noise_goes_to_the_template(shoe_case):
    st, params, _ = shoe_case
    scan_v, scan_f, _ = _shoe_scan(st, params, noise=0.004)
    r = Registrar(st).register(MeshTarget(scan_v, scan_f), params)
    assert r.parts["foot.L"]["source"] == "template", r.parts["foot.L"]
    foot = np.asarray(st.vertex_part) == st.body.part_labels.index("foot.L")
    assert r.template_mask[foot].all()
    assert np.abs(r.displacement[foot]).max() < 1e-6  # the template's foot, not the noise


def test_smoothed_normals_stay_at_the_edge_and_turn_parallel_inside():
    from grid_mesh import grid
    from shert_addon.core.mesh_ops import vertex_adjacency

    v, f = grid(40)
    adj = vertex_adjacency(f, len(v))
    rng = np.random.default_rng(1)
    n = np.tile([0.0, 0.0, 1.0], (len(v), 1)) + rng.normal(0, 0.5, (len(v), 3)) * (v[:, :1] > 0.1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    mask = v[:, 0] > 0.1
    s = parts.smoothed_normals(v, n, adj, mask, 0.03)
    np.testing.assert_array_equal(s[~mask], n[~mask])
    np.testing.assert_allclose(np.linalg.norm(s, axis=1), 1.0, atol=1e-6)
    deep = v[:, 0] > 0.15
    assert np.degrees(np.arccos(np.clip(s[deep] @ [0, 0, 1.0], -1, 1))).max() < 15  # the scatter averaged away


def test_a_kept_foot_whose_recast_is_sparse_goes_to_the_template():
    """``redecide_recast``: the feet cast along smoothed normals are decided again on what that
    cast left them; a shoe sampled over the part stays the scan's, one left with a sliver goes to
    the template (its vertices returned), and a part outside ``smooth_parts`` is not touched."""
    from grid_mesh import grid
    from shert_addon.core.mesh_ops import vertex_adjacency, vertex_areas

    v, f = grid(40)
    adj = vertex_adjacency(f, len(v))
    labels = ["body", "foot.L", "foot.R", "hand.L"]
    part = np.select([v[:, 0] < 0.05, v[:, 0] < 0.1, v[:, 0] < 0.15], [1, 2, 3], 0).astype(np.int8)
    d = 0.02 + 0.005 * np.sin(20 * v[:, 1])  # a smooth shoe 2 cm off
    valid = (part != 2) | (v[:, 1] < 0.012)  # foot.R: a sliver left after the recast
    valid &= (part != 3) | (v[:, 1] < 0.012)  # hand.L as sparse, but not a smoothed part
    decision = {k: {"source": "scan", "why": "sampled over the part"} for k in labels[1:]}
    sent = parts.redecide_recast(decision, d, valid, part, labels, vertex_areas(v, f), adj)
    assert decision["foot.L"]["source"] == "scan" and decision["foot.L"]["recast"]["coverage"] > 0.95
    assert decision["foot.R"]["source"] == "template" and "after the recast" in decision["foot.R"]["why"]
    assert decision["hand.L"] == {"source": "scan", "why": "sampled over the part"}
    np.testing.assert_array_equal(sent, part == 2)


def test_the_stretch_allowance_covers_the_kept_faces_only():
    """``stretch_allowance``: the faces with a corner (``every``: all corners) in the mask get
    the larger allowance; the others keep the template's edge."""
    faces = np.array([[0, 1, 2], [1, 2, 3], [3, 4, 5]])
    longest = np.ones(3, np.float32)
    mask = np.array([True, True, True, False, False, False])
    np.testing.assert_allclose(parts.stretch_allowance(longest, faces, mask, 10.0), [100, 100, 1])
    np.testing.assert_allclose(parts.stretch_allowance(longest, faces, mask, 10.0, every=True), [100, 1, 1])
    assert parts.stretch_allowance(longest, faces, None, 10.0) is longest


def test_only_the_recast_feet_skip_the_star_space_culling():
    """A kept hand beside a kept (smoothed) shoe is cast as without it: with the star-space
    culling, in its own call; the recast foot alone without it."""
    import scipy.sparse as sp

    labels = ["body", "hand.L", "foot.L"]
    vertex_part = np.repeat([0, 1, 2], 4)
    n = len(vertex_part)
    adjacency = sp.diags([np.ones(n - 1), np.ones(n - 1)], [-1, 1], format="csr")
    decision = {"hand.L": {"source": "scan"}, "foot.L": {"source": "scan"}}
    calls = []

    def run(cast, overrides):
        calls.append((cast.copy(), dict(overrides)))
        return np.full(n, 0.01), cast.copy()

    displacement, valid = np.zeros(n), np.zeros(n, bool)
    foot = vertex_part == 2
    parts.resample_kept_parts(run, decision, vertex_part, labels, displacement, valid, adjacency, recast=foot)
    assert len(calls) == 2
    (hand_cast, hand_over), (foot_cast, foot_over) = calls
    np.testing.assert_array_equal(hand_cast, vertex_part == 1)
    np.testing.assert_array_equal(foot_cast, foot)
    assert "cull_canonical" not in hand_over and foot_over["cull_canonical"] is False
    calls.clear()  # without a recast: one call, as before the shoes
    parts.resample_kept_parts(run, decision, vertex_part, labels, displacement, valid, adjacency)
    assert len(calls) == 1 and "cull_canonical" not in calls[0][1]
    np.testing.assert_array_equal(calls[0][0], vertex_part > 0)
