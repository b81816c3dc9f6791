"""No stage undoes another (issue 24, item 5): what the refinement moves passes the same shard
test and repair as SNS (``pipeline.refine_result`` -> ``completion.repair_shards``), so a
refiner that makes shards comes out repaired, and the rest of its surface is left as it made it.
A fake refiner on the posed sub-template (no scan, no network)."""
import numpy as np
import pytest

from shert_addon.core.mesh_ops import distorted_face_mask, vertex_normals
from shert_addon.core.metrics.measures import distortion_fraction
from shert_addon.core.registration.pipeline import RegistrationResult, refine_result
from shert_addon.devkit.subjects import random_params


class SpikeRefiner:
    """Moves the whole surface 2 mm up (a harmless refinement: no face changes shape), then a
    few vertices ``far`` metres along ``direction`` ("normal" or "tangent"): shards."""

    name = "spike"

    def __init__(self, spikes, far=0.12, direction="normal"):
        self.spikes, self.far, self.direction = spikes, far, direction

    def refine(self, positions, context, target, colors=None, iterations=1):
        n = context.template_normals
        out = positions + np.array([0.0, 0.0, 0.002])
        move = n[self.spikes]
        if self.direction == "tangent":
            move = np.cross(move, [0.0, 0.0, 1.0])
            move /= np.linalg.norm(move, axis=1, keepdims=True)
        out[self.spikes] += self.far * move
        return out


@pytest.fixture(scope="module")
def result_factory(anny_body, anny_subtemplate):
    st = anny_subtemplate
    params = random_params(anny_body, seed=3)
    posed = st.pose(params.shape, params.pose)

    def make():
        t = posed.vertices.copy()  # a registration that is the template itself: no shard
        none = np.zeros(st.n_vertices, bool)
        return RegistrationResult(st, params, t.copy(), t.copy(), t, np.zeros(st.n_vertices), none, none, 0.0, {})
    return make


def _spikes(st, count=6):
    torso = np.flatnonzero(st.vertex_part == st.body.part_labels.index("body")) if "body" in st.body.part_labels \
        else np.arange(st.n_vertices)
    return np.random.default_rng(0).choice(torso, count, replace=False)


@pytest.mark.parametrize("direction", ["normal", "tangent"])
def test_refinement_shards_come_out_repaired(result_factory, anny_subtemplate, direction):
    st = anny_subtemplate
    spikes = _spikes(st)
    refiner = SpikeRefiner(spikes, direction=direction)
    unrepaired = refine_result(result_factory(), refiner, None, None, 1, max_stretch=None)
    before = distortion_fraction(unrepaired.template_posed, unrepaired.posed_vertices, st.faces, st.face_edges)
    assert before > 0  # the fake refiner really makes shards
    res = refine_result(result_factory(), refiner, None, None, 1)
    assert res.timings["refine_shard_faces"] > 0
    bad = distorted_face_mask(res.template_posed, res.posed_vertices, st.faces, st.face_pairs)
    assert not bad.any()
    # the repair is local: far from the spikes the refined surface is the refiner's
    far = np.linalg.norm(res.template_posed[:, None] - res.template_posed[spikes][None], axis=2).min(1) > 0.1
    np.testing.assert_allclose(res.posed_vertices[far], unrepaired.posed_vertices[far], atol=1e-6)
    # the spikes are pulled back to the refined surface around them, not left 12 cm out
    offset = np.einsum("ij,ij->i", res.posed_vertices - res.template_posed,
                       vertex_normals(res.template_posed, st.faces))
    assert np.abs(offset[spikes]).max() < 0.03
    # the result stays coherent: displacement and rest vertices follow the repaired surface
    np.testing.assert_allclose(res.displacement, offset, atol=1e-9)
    assert np.isfinite(res.rest_vertices).all()


def test_a_clean_refinement_is_left_as_it_is(result_factory, anny_subtemplate):
    refiner = SpikeRefiner(np.zeros(0, np.int64))
    a = refine_result(result_factory(), refiner, None, None, 1)
    b = refine_result(result_factory(), refiner, None, None, 1, max_stretch=None)
    assert a.timings["refine_shard_faces"] == 0
    np.testing.assert_array_equal(a.posed_vertices, b.posed_vertices)


def test_the_reports_distortion_is_taken_on_the_refined_mesh(result_factory, anny_subtemplate):
    from shert_addon.services.registration import build_report

    st = anny_subtemplate
    refiner = SpikeRefiner(_spikes(st))
    raw = build_report(refine_result(result_factory(), refiner, None, None, 1, max_stretch=None), 100,
                       (None, None), "scan", n_points=None)
    fixed = build_report(refine_result(result_factory(), refiner, None, None, 1), 100, (None, None), "scan",
                         n_points=None)
    assert raw["metrics"]["distortion"] > 0 and fixed["metrics"]["distortion"] == 0
    assert fixed["completion"]["refiner"] == "spike"
