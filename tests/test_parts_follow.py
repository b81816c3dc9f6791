"""Issue 23 items 2, 4, 5: parts by evidence, the final follow step, the artefact figure."""
import numpy as np
import pytest

from grid_mesh import grid
from shert_addon.core.mesh_ops import face_normals, uniform_laplacian, vertex_adjacency, vertex_areas
from shert_addon.core.metrics.artefacts import artefact_figure, seam_band
from shert_addon.core.registration import parts
from shert_addon.core.registration.follow import FollowSettings, follow_scan
from shert_addon.core.registration.targets import MeshTarget
from shert_addon.devkit.sns_bench import uv_sphere


@pytest.fixture(scope="module")
def plane():
    v, f = grid(40)
    adj = vertex_adjacency(f, len(v))
    return v, f, adj, uniform_laplacian(f, len(v), adj)


def test_a_part_the_scan_covers_smoothly_keeps_the_scan_a_missing_or_noisy_one_the_template(plane):
    v, f, adj, _ = plane
    labels = ["body", "hand.L", "hand.R", "face", "foot.L"]
    part = np.select([v[:, 0] < 0.05, v[:, 0] < 0.1, v[:, 0] < 0.15], [1, 2, 3], 4).astype(np.int8)
    rng = np.random.default_rng(0)
    d = 0.015 + 0.005 * np.sin(20 * v[:, 1])  # a shoe or fist 1-2 cm off the template, smooth
    d = np.where(part == 3, 0.01 + rng.normal(0, 0.006, len(v)), d)  # the face: noise
    valid = part != 2  # hand.R: nothing sampled
    valid &= ~((part == 4) & (v[:, 1] > 0.015))  # foot.L: only a sliver sampled (under a tenth)
    evidence = parts.part_evidence(d, valid, None, part, labels, vertex_areas(v, f), adj)
    assert set(evidence) == {"hand.L", "hand.R", "face", "foot.L"}  # the labels this body has
    assert evidence["hand.L"]["coverage"] > 0.95 and evidence["hand.L"]["noise_mm"] < 0.5
    assert evidence["face"]["noise_mm"] > 3.0 and evidence["hand.R"]["coverage"] == 0.0
    decision = parts.decide_parts(evidence)
    source = {k: v["source"] for k, v in decision.items()}
    assert source == {"hand.L": "scan", "hand.R": "template", "face": "template", "foot.L": "template"}
    assert "coverage" in decision["hand.R"]["why"] and "noise" in decision["face"]["why"]
    # a shoe seen over its top third only (a crouch's, under the cuffs) keeps the scan: nearer than a bare foot
    third = (part != 4) | (v[:, 1] <= 0.06)
    shoe = parts.decide_parts(parts.part_evidence(d, valid | ((part == 4) & third), None, part, labels,
                                                  vertex_areas(v, f), adj))["foot.L"]
    assert 0.2 < shoe["coverage"] < 0.4 and shoe["source"] == "scan"
    rough = np.where(part == 4, d + rng.normal(0, 0.00095, len(v)), d)  # ... but not a partly seen one this rough
    worn = parts.decide_parts(parts.part_evidence(rough, valid | ((part == 4) & third), None, part, labels,
                                                  vertex_areas(v, f), adj))["foot.L"]
    assert 1.1 < worn["noise_mm"] < 1.5 and worn["source"] == "template" and "noise" in worn["why"]
    # an explicit list is obeyed whatever the evidence; "auto" beside it decides the rest
    assert parts.forced_labels(("hands",)) == (False, ("hand.L", "hand.R"))
    explicit = parts.decide_parts(evidence, *parts.forced_labels(("hands",))[::-1])
    assert {k: v["source"] for k, v in explicit.items()} == {"hand.L": "template", "hand.R": "template",
                                                             "face": "scan", "foot.L": "scan"}
    auto, forced = parts.forced_labels(("auto", "face"))
    mixed = parts.decide_parts(evidence, forced, auto)
    assert mixed["face"]["why"] == "asked" and mixed["hand.L"]["source"] == "scan"


def test_follow_reaches_a_target_within_reach_without_flipping_faces(plane):
    v, f, adj, lap = plane
    n = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    scan_v, scan_f = grid(30, size=0.3, z=0.012)  # the scan 1.2 cm above, beyond the template's edges
    scan_v[:, :2] -= 0.05
    target = MeshTarget(scan_v, scan_f)
    # a completed patch sagging up to 1.5 cm under the scan, continuous with the sampled rest (on it)
    r = np.linalg.norm(v[:, :2] - 0.1, axis=1)
    d0 = 0.012 - 0.015 * np.clip(1.0 - r / 0.06, 0.0, 1.0) ** 2
    assert (d0 < 0.002).sum() > 10 and (d0 < 0.01).sum() > 100
    d, on_scan, fig = follow_scan(v, n, d0, f, target, np.ones(len(v), bool), lap, adj, FollowSettings())
    np.testing.assert_allclose(d, 0.012, atol=1e-3)
    assert on_scan.mean() > 0.95 and fig["on_scan_before"] < 0.95 < fig["on_scan"]
    moved = v + d[:, None] * n
    assert (face_normals(moved, f)[:, 2] > 0.5).all()  # no face flipped against the template's (+z)
    # out of reach (5 cm off, reach 3 cm): nothing moves; fixed vertices never move
    far = MeshTarget(scan_v + [0, 0, 0.05], scan_f)
    d_far, on_far, _ = follow_scan(v, n, np.zeros(len(v)), f, far, np.ones(len(v), bool), lap, adj)
    assert np.abs(d_far).max() < 1e-9 and not on_far.any()
    keep = v[:, 1] < 0.05
    d_keep, _, _ = follow_scan(v, n, np.zeros(len(v)), f, target, ~keep, lap, adj)
    assert np.abs(d_keep[keep]).max() == 0.0 and d_keep[v[:, 1] > 0.15].min() > 0.011


def test_follow_pulls_back_a_step_that_would_fold_faces(plane):
    v, f, adj, lap = plane
    n = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    # a scan with a 2.5 cm cliff: following it exactly would stand faces on edge
    sv, sf = grid(60, size=0.3)
    sv[:, :2] -= 0.05
    sv[:, 2] = np.where(sv[:, 0] > 0.1, 0.025, 0.0)
    d, _, fig = follow_scan(v, n, np.zeros(len(v)), f, MeshTarget(sv, sf), np.ones(len(v), bool), lap, adj,
                            FollowSettings(max_turn=1.0))
    moved = v + d[:, None] * n
    assert (face_normals(moved, f)[:, 2] >= np.cos(1.0) - 1e-6).all()


def test_fold_test_on_the_moved_faces_only_is_the_whole_mesh_test(plane, monkeypatch):
    """Each pull-back loop tests only the faces with a free vertex (the others keep the
    accepted state): the same result, bit for bit, as testing every face."""
    from shert_addon.core.registration import follow, follow_solve

    v, f, adj, lap = plane
    n = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    sv, sf = grid(60, size=0.3)
    sv[:, :2] -= 0.05
    sv[:, 2] = np.where(sv[:, 0] > 0.1, 0.025, 0.0) + np.where(sv[:, 1] > 0.12, 0.01, 0.0)
    movable = v[:, 1] < 0.15  # a part of the grid: the free set and its faces are a subset
    args = (v, n, np.zeros(len(v)), f, MeshTarget(sv, sf), movable, lap, adj, FollowSettings(max_turn=1.0))
    d, on, fig = follow_scan(*args)
    assert fig["pulled_back_faces"] > 0 and len(follow_solve._faces_touching(f, np.flatnonzero(movable), len(v))) < len(f)
    monkeypatch.setattr(follow_solve, "_faces_touching", lambda faces, vertices, n_vertices: np.arange(len(faces)))
    d_all, on_all, fig_all = follow_scan(*args)
    np.testing.assert_array_equal(d, d_all)
    np.testing.assert_array_equal(on, on_all)
    assert fig == fig_all


def test_a_folded_face_drops_its_hits_and_the_change_is_solved_again_smoothly(plane):
    """The pull-back of a folded face: its hits dropped and the smooth change solved again
    ("resolve", the default) follows both levels of a 2 cm cliff with no face folded and a
    smaller peak curvature than scaling the change down around it ("scale", the first
    version, which gives up and leaves the far level unreached)."""
    v, f, adj, lap = plane
    n = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    sv, sf = grid(60, size=0.3)
    sv[:, :2] -= 0.05
    sv[:, 2] = np.where(sv[:, 0] > 0.1, 0.02, 0.0)
    out = {}
    for mode in ("scale", "resolve"):
        d, on_scan, fig = follow_scan(v, n, np.zeros(len(v)), f, MeshTarget(sv, sf), np.ones(len(v), bool), lap, adj,
                                      FollowSettings(max_turn=1.0, pullback=mode))
        assert (face_normals(v + d[:, None] * n, f)[:, 2] >= np.cos(1.0) - 1e-6).all()
        out[mode] = d, on_scan, np.abs(lap @ d).max()
    d, on_scan, peak = out["resolve"]
    np.testing.assert_allclose(d[v[:, 0] > 0.16], 0.02, atol=1e-3)  # the far level reached
    assert np.abs(d[v[:, 0] < 0.04]).max() < 1e-3 and on_scan.mean() > 0.9
    assert peak < 0.8 * out["scale"][2] and out["scale"][0][v[:, 0] > 0.16].mean() < 0.01


def bumpy_sphere(n_rings, n_segments, amplitude=0.0, radius=0.15):
    v, f = uv_sphere(n_rings, n_segments, radius)
    if amplitude:
        u = v / radius
        v = v * (1.0 + amplitude * np.sign(np.sin(25 * u[:, 0]) * np.sin(25 * u[:, 1])))[:, None]
    return v, f


def test_artefact_figure_reads_one_on_a_smooth_result_and_more_on_a_ridged_one():
    scan = bumpy_sphere(60, 120)
    smooth = bumpy_sphere(90, 170)  # another tessellation of the same sphere
    ridged = bumpy_sphere(90, 170, amplitude=0.04)
    kw = dict(n_centres=800, spacing=0.006)
    same = artefact_figure(*smooth, *scan, **kw)
    assert 0.8 < same["ratio_p50"] < 1.25 and same["centres"] > 500
    rough = artefact_figure(*ridged, *scan, **kw)
    assert rough["ratio_p50"] > 1.5 * same["ratio_p50"] and rough["ratio_p90"] > same["ratio_p90"]
    # the seam band: vertices near both a completed and a sampled vertex
    adj = vertex_adjacency(smooth[1], len(smooth[0]))
    completed = smooth[0][:, 2] > 0.05
    band = seam_band(completed, adj, rings=2)
    assert band.any() and not band[smooth[0][:, 2] > 0.1].any()
    with_seam = artefact_figure(*smooth, *scan, seam=band, **kw)
    assert with_seam["seam_centres"] > 0 and 0.7 < with_seam["seam_ratio_p50"] < 1.4


def test_report_has_the_parts_follow_and_artefact_blocks(anny_body, anny_subtemplate):
    from shert_addon.core.inputs.scan import ScanData
    from shert_addon.core.registration.pipeline import RegistrationSettings
    from shert_addon.devkit.subjects import make_subject
    from shert_addon.services.registration import build_report, register_scan

    subject = make_subject(anny_body, seed=5, scan_triangles=40_000)
    scan = ScanData(subject.scan.vertices, subject.scan.faces)
    r = register_scan(scan, anny_subtemplate, subject.params, RegistrationSettings(), texture_resolution=None).result
    report = build_report(r, len(scan.faces), (scan.vertices, scan.faces), "scan", n_points=2000)
    labels = {"hand.L", "hand.R", "foot.L", "foot.R", "face", "head"}
    assert set(report["parts"]) == labels
    for label, block in report["parts"].items():
        assert block["source"] in ("scan", "template") and 0.0 <= block["coverage"] <= 1.0
    template = [k for k, b in report["parts"].items() if b["source"] == "template"]
    on_template = np.isin(anny_subtemplate.vertex_part, [anny_body.part_labels.index(k) for k in template])
    np.testing.assert_array_equal(r.template_mask, on_template)
    np.testing.assert_array_equal(r.displacement[r.template_mask], 0.0)
    assert report["follow"]["on_scan"] >= report["follow"]["on_scan_before"]
    assert report["metrics"]["hole_fraction"] == pytest.approx(r.hole_fraction)
    assert r.hole_mask.sum() <= (r.completed_mask | r.hole_mask).sum()
    art = report["artefacts"]
    assert art["centres"] > 500 and 0.5 < art["ratio_p50"] < 3.0 and "seam_ratio_p50" in art
    # the old behaviour on request: the listed parts from the template, no follow step
    old = RegistrationSettings()
    old.completion.replace, old.follow.enabled = ("face", "hands", "feet"), False
    r_old = register_scan(scan, anny_subtemplate, subject.params, old, texture_resolution=None).result
    assert {k for k, v in r_old.parts.items() if v["source"] == "template"} == labels - {"head"}
    assert not r_old.follow and r_old.hole_fraction >= r.hole_fraction
    # the Blender result says which vertices came from the template (a vertex group and an attribute)
    import bpy  # noqa: F401
    from shert_addon.blender.result import TEMPLATE_ATTRIBUTE, TEMPLATE_GROUP, build_result_objects

    _, obj = build_result_objects(r_old, "parts_test")
    assert obj.vertex_groups.get(TEMPLATE_GROUP) is not None
    values = np.zeros(len(obj.data.vertices), np.float32)
    obj.data.attributes[TEMPLATE_ATTRIBUTE].data.foreach_get("value", values)
    np.testing.assert_array_equal(values > 0.5, r_old.template_mask)
    assert dict(obj["shert_parts"]) == {k: v["source"] for k, v in r_old.parts.items()}


def test_a_kept_part_takes_the_smooth_samples_a_second_cast_finds_at_its_holes(plane):
    """``resample_kept_parts``: the holes of a part kept from the scan (a shoe whose first SNS
    culled its toe box) take the second cast's samples where they are smooth; a part taken
    from the template and the sampled vertices are not touched, and a rough sample is left out."""
    v, f, adj, _ = plane
    labels = ["body", "foot.L", "hand.L"]
    part = np.select([v[:, 0] < 0.07, v[:, 0] < 0.14], [1, 2], 0).astype(np.int8)
    shoe = 0.02 + 0.01 * v[:, 1]  # the shoe 2-2.2 cm off the bare foot, smooth
    valid = (part == 0) | ((part == 1) & (v[:, 1] < 0.1))  # the first SNS: half the shoe, no hand
    first = np.where(valid, shoe, 0.0)
    second = shoe.copy()
    spike = np.flatnonzero((part == 1) & (v[:, 1] > 0.15))[5]
    second[spike] += 0.02  # one ray through a gap: 2 cm off its neighbours
    asked = []

    def run(cast, overrides):
        asked.append((cast.copy(), overrides))
        return second, cast.copy()  # every cast vertex sampled

    decision = {"foot.L": {"source": "scan"}, "hand.L": {"source": "template"}}
    d, ok, counts = parts.resample_kept_parts(run, decision, part, labels, first, valid, adj)
    (cast, overrides), = asked
    np.testing.assert_array_equal(cast, part == 1)  # only the kept part is cast again
    assert overrides["t_stretch"] is None and overrides["t_connect"] < 500
    hole = (part == 1) & ~valid
    assert ok[hole].mean() > 0.95 and not ok[spike]  # the shoe's holes sampled, the spike left out
    np.testing.assert_allclose(d[hole & ok], shoe[hole & ok])
    np.testing.assert_array_equal(d[valid], first[valid])  # the first samples kept as they were
    assert not ok[part == 2].any()  # the template's hand stays a hole
    assert counts == {"foot.L": int((hole & ok).sum())}
    # nothing kept from the scan: nothing cast
    asked.clear()
    same = parts.resample_kept_parts(run, {"foot.L": {"source": "template"}}, part, labels, first, valid, adj)
    assert not asked and same[2] == {} and same[1] is valid
