"""The dressed family (MakeHuman's CC0 garments on anny): the binding reproduces the assets,
garments follow shape and pose, the split keeps held-out garments out of development
subjects, subjects are deterministic and their scans valid meshes; the real-capture
figures of the bench. Needs ../shared/data/makehuman_assets_cc0 (or $SHERT_MAKEHUMAN_ASSETS)."""
import numpy as np
import pytest

from shert_addon.core import mesh_ops
from shert_addon.core.body.base import Pose
from shert_addon.core.metrics.measures import ClosestPointIndex, p2s_cm
from shert_addon.core.inputs.params import BodyParams
from shert_addon.devkit import dressed, makehuman
from shert_addon.devkit.capture_figures import summarise_capture, wrong_limbs
from shert_addon.devkit.capture_poses import POSES, capture_pose

ASSETS = makehuman.find_assets()
needs_assets = pytest.mark.skipif(ASSETS is None, reason=f"MakeHuman CC0 assets not found ({makehuman.ASSETS_SUBDIR} "
                                  f"above the repository, or ${makehuman.ASSETS_ENV})")
HELD_OUT_SEED = dressed.SPLIT_SEEDS["heldout"][0] + 3


@pytest.fixture(scope="module")
def wardrobe(anny_body):
    return makehuman.load_wardrobe(anny_body)


@pytest.fixture(scope="module")
def subject(anny_body, wardrobe):
    return dressed.make_dressed_subject(anny_body, HELD_OUT_SEED, scan_triangles=10_000, wardrobe=wardrobe)


@needs_assets
def test_the_binding_reproduces_the_assets_on_the_template(anny_body, wardrobe):
    base, _ = makehuman.read_obj(ASSETS / "base" / "base.obj")
    hm08 = wardrobe.carrier.evaluate(anny_body.template)
    assert np.abs(hm08 - makehuman.hm08_to_anny(base)).max() < 1e-6  # helpers carried exactly at rest
    obj, _ = makehuman.read_obj(ASSETS / "clothes" / "fedora01" / "fedora.obj")  # shaped on the raw base mesh
    hat = wardrobe.garments["fedora"].rest_vertices(hm08)
    assert np.abs(hat - makehuman.hm08_to_anny(obj)).max() < 1e-4
    assert {"suit", "shoes", "hair", "hat"} == {g.kind for g in wardrobe.garments.values()}
    assert len(wardrobe.names("suit")) == 12 and len(wardrobe.names("hair")) == 10


@needs_assets
def test_the_split_is_disjoint_and_fixed(wardrobe):
    for kind in ("suit", "shoes", "hair", "hat"):
        dev, held = (set(dressed.garment_pool(wardrobe, kind, s)) for s in ("dev", "heldout"))
        assert dev and held and not dev & held and dev | held == set(wardrobe.names(kind))
        assert held == set(dressed.HELD_OUT[kind])
    assert set(dressed.SKIRTS) <= set(dressed.HELD_OUT["suit"])
    for seed in range(40):  # outfits of either split draw only from their own pool
        for split in ("dev", "heldout"):
            outfit = dressed.draw_outfit(wardrobe, split, np.random.default_rng(seed))
            assert all(name in dressed.garment_pool(wardrobe, kind, split) for kind, name in outfit.items())
    assert dressed.split_of(0) == "dev" and dressed.split_of(HELD_OUT_SEED) == "heldout"
    with pytest.raises(ValueError, match="no split"):
        dressed.split_of(-1)


def _suit_to_body_cm(body, wardrobe, params, suit="male_casualsuit02") -> np.ndarray:
    """(G,) distance (cm) of each suit vertex to the posed body surface."""
    verts, faces, parts = dressed.dress(body, wardrobe, params, {"suit": suit})
    posed = body.pose(params.shape, params.pose).vertices
    return ClosestPointIndex(posed, body.faces).query(verts[parts == 1])[0] * 100.0


@needs_assets
def test_garments_follow_shape_and_pose(anny_body, wardrobe):
    """A suit stays on the body in every capture pose and on other shapes: its distance to
    the posed body's surface is what it is at rest (an unskinned suit would be metres off)."""
    rest = BodyParams("anny", anny_body.default_shape(), Pose.zero(anny_body.n_bones))
    at_rest = _suit_to_body_cm(anny_body, wardrobe, rest)
    assert np.percentile(at_rest, 90) < 4.0
    for k, name in enumerate(POSES):
        rng = np.random.default_rng(k)
        shape = np.clip(anny_body.default_shape() + rng.uniform(-0.3, 0.3, len(anny_body.shape_names)), 0, 1)
        params = BodyParams("anny", shape, Pose(capture_pose(anny_body, shape, name, rng), np.zeros(3)))
        d = _suit_to_body_cm(anny_body, wardrobe, params)
        assert np.median(d) < np.median(at_rest) + 0.5, name
        assert np.percentile(d, 90) < np.percentile(at_rest, 90) + 2.0, name


@needs_assets
def test_subjects_are_deterministic_and_held_out(anny_body, wardrobe, subject):
    again = dressed.make_dressed_subject(anny_body, HELD_OUT_SEED, scan_triangles=10_000, wardrobe=wardrobe)
    assert np.array_equal(again.scan.vertices, subject.scan.vertices) and again.outfit == subject.outfit
    other = dressed.make_dressed_subject(anny_body, HELD_OUT_SEED + 1, scan_triangles=10_000, wardrobe=wardrobe)
    assert not np.array_equal(other.params.shape, subject.params.shape)
    assert subject.split == "heldout" and subject.pose in POSES
    assert all(name in dressed.HELD_OUT[kind] for kind, name in subject.outfit.items())


@needs_assets
def test_the_scan_is_a_valid_mesh_of_the_dressed_body(anny_body, subject):
    v, f = subject.scan.vertices, subject.scan.faces
    assert np.isfinite(v).all() and f.min() >= 0 and f.max() < len(v) and 8_000 < len(f) < 20_000
    assert (mesh_ops.face_areas(v, f) > 0).all() and len(np.unique(np.sort(f, axis=1), axis=0)) == len(f)
    rel = v[f] - v.mean(axis=0)
    assert np.einsum("ij,ij->i", rel[:, 0], np.cross(rel[:, 1], rel[:, 2])).sum() > 0  # outward
    assert subject.scan.colors.shape == (len(v), 3)
    assert p2s_cm(v, f, subject.gt_vertices, subject.gt_faces, n_points=5_000) < 1.0  # it scans the dressed body
    # the ground truth: the garment-free body of those parameters, its joints, standing on the floor (or jumping)
    posed = anny_body.pose(subject.params.shape, subject.params.pose)
    assert np.allclose(posed.vertices, subject.body_vertices) and np.allclose(posed.joints, subject.joints)
    lowest = subject.gt_vertices[:, 2].min()
    assert 0.12 <= lowest <= 0.35 if subject.pose == "jump" else lowest == pytest.approx(0.0, abs=1e-9)
    assert set(np.unique(subject.gt_parts)) >= {0, 1}


def test_wrong_limbs_and_the_target_table():
    names = ["elbow.L", "wrist.L", "knee.R", "ankle.R"]
    true = np.zeros((4, 3))
    est = true.copy()
    est[1] = (0.0, 0.15, 0.0)  # the left wrist 15 cm off: the left forearm is wrong
    assert wrong_limbs(names, est, true) == ["left forearm"]
    rows = [{"far_fraction": 0.01, "wrong_limbs": [], **{f"{k}_cm": 1.0 for k in (
        "scan_to_result", "scan_to_result_p50", "result_to_scan", "result_to_scan_p50", "body_to_scan",
        "body_to_scan_after_refit")}}, {"seed": 1, "error": "refused"}]
    rows[0]["far_fraction"] = 0.05
    s = summarise_capture(rows)
    assert s["refused"] == 1 and s["far_worst"] == 0.05 and s["subjects_over_3pct"] == 1 and s["wrong_limbs"] == 0


def test_far_share_by_part_names_where_the_far_scan_is(anny_subtemplate):
    """``far_by_part``: a scan with the left hand moved 10 cm off the result has its far points
    at hand.L, the shares sum to the far fraction, and every face has a region."""
    from shert_addon.devkit.capture_figures import FAR_REGIONS, face_regions, registration_distances

    st = anny_subtemplate
    region = face_regions(st)
    assert region.shape == (len(st.faces),) and region.min() >= 0 and region.max() < len(FAR_REGIONS)
    assert {FAR_REGIONS[i] for i in np.unique(region)} == set(FAR_REGIONS)  # limbs and torso split the body
    posed = st.pose(st.body.default_shape(), Pose(np.zeros((st.body.n_bones, 3)), np.zeros(3))).vertices
    scan = posed.copy()
    hand = np.asarray(st.vertex_part) == st.body.part_labels.index("hand.L")
    scan[hand] += (0.0, 0.0, 0.10)
    out = registration_distances(scan, st.faces, posed, st.faces, None, region, list(FAR_REGIONS))
    assert out["far_fraction"] > 0.005
    assert sum(out["far_by_part"].values()) == pytest.approx(out["far_fraction"], abs=1e-4)
    assert max(out["far_by_part"], key=out["far_by_part"].get) == "hand.L"
