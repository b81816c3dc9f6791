"""End-to-end core registration on synthetic scans with known ground truth."""
import numpy as np
import pytest

from shert_addon.core.metrics import measures as metrics
from shert_addon.core.body import Pose
from shert_addon.core.inputs.params import BodyParams
from shert_addon.core.registration.pipeline import Registrar, RegistrationError, RegistrationSettings
from shert_addon.core.registration.targets import MeshTarget, index_builds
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
    offset = result.posed_vertices - result.template_posed
    np.testing.assert_allclose(result.displacement, np.einsum("ij,ij->i", offset, n), atol=1e-9)
    # along the normal everywhere but on the kept feet, which are cast along smoothed normals (parts.py)
    feet = np.isin(anny_subtemplate.vertex_part, [anny_subtemplate.body.part_labels.index(p) for p in
                                                  ("foot.L", "foot.R") if result.parts[p]["source"] == "scan"])
    # and around a flat sole (soles.py: its fill moves the completed vertices within 4 rings in 3-D)
    from shert_addon.core.mesh_ops import dilate_vertex_mask

    soled = np.isin(anny_subtemplate.vertex_part, [anny_subtemplate.body.part_labels.index(p) for p in
                                                   ("foot.L", "foot.R") if "sole_z" in result.parts[p]])
    feet |= dilate_vertex_mask(soled, anny_subtemplate.adjacency, 4)
    np.testing.assert_allclose(offset[~feet], result.displacement[~feet, None] * n[~feet], atol=1e-9)
    assert np.isfinite(result.displacement).all()
    # the parts the evidence gave to the template (core/registration/parts.py) are the template's
    assert set(result.parts) == {"hand.L", "hand.R", "foot.L", "foot.R", "face", "head"}
    template = [k for k, v in result.parts.items() if v["source"] == "template"]
    on_template = np.isin(anny_subtemplate.vertex_part, [anny_subtemplate.body.part_labels.index(p) for p in template])
    np.testing.assert_array_equal(result.template_mask, on_template)
    np.testing.assert_array_equal(result.displacement[on_template], 0.0)
    assert result.completed_mask[result.hole_mask].all()


def test_rest_result_poses_back_onto_the_scan(result, anny_subtemplate):
    p = result.params
    posed = anny_subtemplate.pose(p.shape, p.pose, rest_vertices=result.rest_vertices)
    np.testing.assert_allclose(posed.vertices, result.posed_vertices, atol=1e-8)


def test_skinning_alone_is_the_posed_bodys(result, anny_subtemplate):
    """``SubTemplate.skinning`` (the follow step's and the garment's unskinning) gives the
    transforms ``pose`` gives, without posing a vertex."""
    p = result.params
    posed = anny_subtemplate.pose(p.shape, p.pose)
    frames, world, skinning = anny_subtemplate.skinning(p.shape, p.pose)
    np.testing.assert_array_equal(skinning, posed.skinning)
    np.testing.assert_array_equal(world, posed.world_frames)
    np.testing.assert_array_equal(frames, posed.rest_frames)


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


def _sns_rays(subtemplate, subject):
    """The SNS query of ``subject``'s scan: origins, directions (2 x 194k rays: +n, -n of the
    sub-template posed by the true parameters) and the query range (metres)."""
    from shert_addon.core.mesh_ops import vertex_normals
    from shert_addon.core.registration.sns import SNSSettings

    posed = subtemplate.pose(subject.params.shape, subject.params.pose)
    n = vertex_normals(posed.vertices, subtemplate.faces)
    qr = SNSSettings().range_for(posed.vertices, float(np.ptp(posed.rest_vertices[:, 2])))
    return np.concatenate([posed.vertices, posed.vertices]), np.concatenate([n, -n]), qr


def test_threaded_casts_hit_what_one_embree_call_hits(anny_subtemplate, subject):
    """MeshTarget splits a large batch over threads: every one of the 388k SNS rays gets the
    hit (face, distance, normal) of one plain ``scene.run`` over embreex's public API."""
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    o, d, qr = _sns_rays(anny_subtemplate, subject)
    target = MeshTarget(subject.scan.vertices, subject.scan.faces)
    t, face, ng = target.cast(o, d, max_dist=qr)
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, subject.scan.vertices.astype(np.float32), subject.scan.faces.astype(np.int32))
    ref = scene.run(o.astype(np.float32), d.astype(np.float32), dists=np.full(len(o), qr, np.float32), output=1)
    assert len(o) > 350_000 and 0.5 < (face >= 0).mean() < 1.0
    np.testing.assert_array_equal(face, ref["primID"])
    hit = face >= 0
    np.testing.assert_array_equal(t[hit], ref["tfar"][hit])
    assert np.isinf(t[~hit]).all()
    ref_n = ref["Ng"][hit] / np.linalg.norm(ref["Ng"][hit], axis=1, keepdims=True)
    np.testing.assert_allclose(ng[hit], ref_n, atol=1e-6)


def _first_hits(origins, dirs, tri, cand, reach):
    """Brute-force nearest hits in float64 (Moeller-Trumbore): per ray (R, 3) the nearest of
    its candidate triangles cand (list of index arrays) into tri (T, 3, 3) within ``reach``.
    Returns face (R,) (-1: none), t (R,), and whether a candidate passes within 1e-5
    (barycentric) of an edge inside the reach (an ambiguous ray)."""
    ray = np.repeat(np.arange(len(cand)), [len(c) for c in cand])
    c = np.concatenate(cand)
    o, d, a = origins[ray], dirs[ray], tri[c, 0]
    e1, e2 = tri[c, 1] - a, tri[c, 2] - a
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    inv = 1.0 / np.where(np.abs(det) > 1e-18, det, np.inf)
    s = o - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = np.einsum("ij,ij->i", d, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    margin = np.minimum(np.minimum(u, v), 1.0 - u - v)
    inside = (np.abs(det) > 1e-18) & (t >= 0) & (t <= reach)
    hit = inside & (margin >= 0)
    near_edge = np.zeros(len(cand), bool)
    np.logical_or.at(near_edge, ray, inside & (np.abs(margin) < 1e-5))
    best_t = np.full(len(cand), np.inf)
    np.minimum.at(best_t, ray[hit], t[hit])
    face = np.full(len(cand), -1)
    win = hit & (t == best_t[ray])
    face[ray[win]] = c[win]
    return face, best_t, near_edge


def test_embree_hits_are_the_exact_nearest_hits(anny_subtemplate, subject):
    """On a real scan (120k triangles) and 20k of its SNS rays, MeshTarget's hit is the
    nearest ray-triangle intersection that a float64 brute force finds, ray by ray (rays
    that graze an edge, where either neighbour is right, are left out: a handful)."""
    from scipy.spatial import cKDTree

    o, d, qr = _sns_rays(anny_subtemplate, subject)
    pick = np.random.default_rng(0).choice(len(o), 20_000, replace=False)
    o, d = o[pick].astype(np.float32).astype(np.float64), d[pick].astype(np.float32).astype(np.float64)
    target = MeshTarget(subject.scan.vertices, subject.scan.faces)
    t, face, _ = target.cast(o, d, max_dist=qr)
    tri = target.vertices.astype(np.float64)[target.faces]
    centre = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centre[:, None], axis=2).max()
    cand = cKDTree(centre).query_ball_point(o + 0.5 * qr * d, 0.5 * qr + radius)
    ref_face, ref_t, ambiguous = _first_hits(o, d, tri, [np.asarray(c, int) for c in cand], np.float32(qr))
    clear = ~ambiguous
    assert ambiguous.mean() < 0.005 and 0.5 < (ref_face[clear] >= 0).mean() < 1.0
    np.testing.assert_array_equal(face[clear], ref_face[clear])
    hit = clear & (face >= 0)
    np.testing.assert_allclose(t[hit], ref_t[hit], atol=1e-5)


def test_a_registration_indexes_the_scan_once(anny_subtemplate, subject):
    """SNS and the texture lookup (rays and its nearest-vertex fallback) share one BVH; the
    follow step builds the scan's one exact index, and the report's metrics against the scan
    reuse it (only the result's own is built) with the figures a fresh float64 index of the
    scan gives (its float32 vertices move them by < 1e-6 cm)."""
    from shert_addon.core.inputs.scan import ScanData
    from shert_addon.services.registration import build_report, index_builds_since, register_scan

    before = index_builds()
    scan = ScanData(subject.scan.vertices, subject.scan.faces, subject.scan.colors)
    made = register_scan(scan, anny_subtemplate, subject.params, texture_resolution=256)
    built = index_builds_since(before)
    assert built["embree_bvh"] == 1
    assert built.get("scan_kdtree", 0) <= 1 and built.get("closest_point_index", 0) <= 1, built
    assert made.result.follow["closest_moved"] > 0
    reference = (scan.vertices, scan.faces)
    report = build_report(made.result, len(scan.faces), reference, "scan", n_points=10_000,
                          index_builds_before=before, reference_index=metrics.target_index(scan.target))
    assert report["scan_index_builds"]["closest_point_index"] == 2, report["scan_index_builds"]  # the scan, the result
    plain = build_report(made.result, len(scan.faces), reference, "scan", n_points=10_000)
    for key in ("p2s_cm", "p2s_over_3cm_fraction", "p2s_result_to_gt_cm", "chamfer_cm_outside_holes"):
        assert abs(report["metrics"][key] - plain["metrics"][key]) < 1e-6, key


def test_the_follow_steps_last_test_on_the_vertices_it_can_change_is_the_whole_test(result, subject, monkeypatch):
    """The closest-point phase tests for "on the scan" at the end only the vertices whose
    masks that can change: the same masks, bit for bit, as testing every counted vertex."""
    import copy

    from shert_addon.core.registration import follow

    def run():
        r = copy.copy(result)
        r.timings = dict(result.timings)
        return follow.follow_result(r, MeshTarget(subject.scan.vertices, subject.scan.faces))

    fast = run()
    monkeypatch.setattr(follow, "_changeable", lambda result, counted, on_scan: counted)
    plain = run()
    assert fast.follow["hole_fraction"] < fast.follow["hole_fraction_before"]
    np.testing.assert_array_equal(fast.posed_vertices, plain.posed_vertices)
    np.testing.assert_array_equal(fast.hole_mask, plain.hole_mask)
    np.testing.assert_array_equal(fast.completed_mask, plain.completed_mask)
    assert fast.follow == plain.follow
