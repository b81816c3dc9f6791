"""End-to-end core registration on synthetic scans with known ground truth."""
import numpy as np
import pytest

from shert_addon.core.metrics import measures as metrics
from shert_addon.core.body import Pose
from shert_addon.core.inputs.params import BodyParams
from shert_addon.core.registration.pipeline import Registrar, RegistrationError, RegistrationSettings
from shert_addon.core.registration.targets import MeshTarget
from shert_addon.devkit.subjects import make_subject


@pytest.fixture(scope="module")
def subject(anny_body):
    return make_subject(anny_body, seed=3, scan_triangles=120_000)


@pytest.fixture(scope="module")
def result(anny_subtemplate, subject):
    return Registrar(anny_subtemplate).register(MeshTarget(subject.scan.vertices, subject.scan.faces), subject.params)


def test_scan_is_its_own_topology(subject, anny_subtemplate):
    assert len(subject.scan.faces) > 80_000
    assert len(subject.scan.vertices) != anny_subtemplate.n_vertices


def test_registration_matches_ground_truth_outside_holes(result, subject, anny_subtemplate):
    m = metrics.registration_metrics(result.posed_vertices, anny_subtemplate.faces, subject.gt_vertices,
                                     subject.gt_faces, result.hole_mask, n_points=30_000)
    assert m["chamfer_cm_outside_holes"] < 0.5  # the project target
    assert m["chamfer_cm"] < 1.0
    assert 0.01 < result.hole_fraction < 0.3  # soles, top of the head, ... are unseen
    # against the bare posed template the result is much closer to the truth
    t = metrics.registration_metrics(result.template_posed, anny_subtemplate.faces, subject.gt_vertices,
                                     subject.gt_faces, result.hole_mask, n_points=30_000)
    assert m["chamfer_cm_outside_holes"] < 0.5 * t["chamfer_cm_outside_holes"]
    q_template = metrics.mesh_quality(result.template_posed, anny_subtemplate.faces)
    assert m["g_avg"] > q_template["g_avg"] - 0.03  # SNS keeps the template's triangles


def test_result_is_template_plus_normal_displacement(result, anny_subtemplate):
    from shert_addon.core.mesh_ops import vertex_normals

    n = vertex_normals(result.template_posed, anny_subtemplate.faces)
    np.testing.assert_allclose(result.posed_vertices, result.template_posed + result.displacement[:, None] * n,
                               atol=1e-9)
    assert np.isfinite(result.displacement).all()
    hands = np.isin(anny_subtemplate.vertex_part, [anny_subtemplate.body.part_labels.index(p)
                                                   for p in ("hand.L", "hand.R")])
    np.testing.assert_array_equal(result.displacement[hands], 0.0)  # replaced by the template
    assert result.completed_mask[result.hole_mask].all()


def test_rest_result_poses_back_onto_the_scan(result, anny_subtemplate):
    p = result.params
    posed = anny_subtemplate.pose(p.shape, p.pose, rest_vertices=result.rest_vertices)
    np.testing.assert_allclose(posed.vertices, result.posed_vertices, atol=1e-8)


def test_misaligned_body_is_refused(anny_subtemplate, subject):
    shifted = BodyParams(subject.params.body_model, subject.params.shape,
                         Pose(subject.params.pose.rotations, subject.params.pose.translation + [0.6, 0.0, 0.0]))
    with pytest.raises(RegistrationError, match="covers only"):
        Registrar(anny_subtemplate).register(MeshTarget(subject.scan.vertices, subject.scan.faces), shifted)


def test_settings_change_the_outcome(anny_subtemplate, subject, result):
    strict = RegistrationSettings()
    strict.sns.t_angle = 0.15  # cull any triangle turned more than ~9 degrees: far more holes
    strict.max_hole_fraction = 1.0
    r = Registrar(anny_subtemplate, strict).register(MeshTarget(subject.scan.vertices, subject.scan.faces), subject.params)
    assert r.hole_fraction > result.hole_fraction


def test_hole_mask_in_uv(result):
    uv = result.hole_mask_uv(256)
    assert uv.shape == (256, 256) and uv.dtype == bool
    covered = uv.mean()
    assert 0.0 < covered < 0.5  # some texels are holes, most are not


def test_smplx_path_registers_a_synthetic_scan(smplx_body):
    """The whole pipeline on the self-made SMPL-X-format model (paper topology)."""
    from shert_addon.devkit.subjects import random_params
    from shert_addon.core.registration.subtemplate import build_subtemplate

    st = build_subtemplate(smplx_body)
    assert (st.n_vertices, len(st.faces)) == (149_921, 299_712)
    params = random_params(smplx_body, seed=2, pose_scale=0.5)
    subject = make_subject(smplx_body, seed=2, scan_triangles=100_000, params=params)
    r = Registrar(st).register(MeshTarget(subject.scan.vertices, subject.scan.faces), subject.params)
    m = metrics.registration_metrics(r.posed_vertices, st.faces, subject.gt_vertices, subject.gt_faces, r.hole_mask,
                                     n_points=20_000)
    assert m["chamfer_cm_outside_holes"] < 0.5
    assert r.hole_fraction < 0.4


def test_shared_buffer_bvh_gives_the_same_registration(anny_subtemplate, subject, result, monkeypatch):
    """MeshTarget hands Embree the arrays in place (and sets the scene options); with that
    path switched off it falls back to embreex's copying TriangleMesh: same registration."""
    from shert_addon.core.registration import targets

    assert MeshTarget(subject.scan.vertices, subject.scan.faces).build_options["shared_buffers"]
    monkeypatch.setattr(targets, "_scene_pointer", lambda *args: None)
    plain = MeshTarget(subject.scan.vertices, subject.scan.faces)
    assert not plain.build_options["shared_buffers"]
    again = Registrar(anny_subtemplate).register(plain, subject.params)
    np.testing.assert_array_equal(again.posed_vertices, result.posed_vertices)
    np.testing.assert_array_equal(again.hole_mask, result.hole_mask)


def test_the_morton_build_gives_the_same_registration(anny_subtemplate, subject, result):
    """Large scans get Embree's low-quality (Morton) build (``targets.auto_build``): the same
    hits, so the same registration, as the default build."""
    from shert_addon.core.registration.targets import MORTON_BUILD_MIN_FACES, auto_build

    assert auto_build(MORTON_BUILD_MIN_FACES)[0] == "low" and auto_build(MORTON_BUILD_MIN_FACES - 1)[0] == "medium"
    morton = MeshTarget(subject.scan.vertices, subject.scan.faces, quality="low")
    assert morton.build_options["quality"] == "low" and morton.build_options["shared_buffers"]
    again = Registrar(anny_subtemplate).register(morton, subject.params)
    np.testing.assert_array_equal(again.posed_vertices, result.posed_vertices)
    np.testing.assert_array_equal(again.hole_mask, result.hole_mask)


def test_a_registration_indexes_the_scan_once(anny_subtemplate, subject):
    """SNS and the texture lookup (rays and its nearest-vertex fallback) share one BVH."""
    from shert_addon.core.inputs.scan import ScanData
    from shert_addon.core.registration.targets import index_builds
    from shert_addon.services.registration import index_builds_since, register_scan

    before = index_builds()
    scan = ScanData(subject.scan.vertices, subject.scan.faces, subject.scan.colors)
    register_scan(scan, anny_subtemplate, subject.params, texture_resolution=256)
    built = index_builds_since(before)
    assert built["embree_bvh"] == 1
    assert built.get("scan_kdtree", 0) <= 1 and "closest_point_index" not in built
