from pathlib import Path

import numpy as np
import pytest

from shert_addon.core.body import lbs
from shert_addon.core.body import BodyModelError, Pose, load_body_model
from shert_addon.core.body.smplx import Y_UP_TO_Z_UP

REFERENCE = Path(__file__).parent / "data" / "anny_reference.npz"


def random_pose(body, seed=0, scale=0.3):
    rng = np.random.default_rng(seed)
    return Pose(rng.normal(scale=scale, size=(body.n_bones, 3)), rng.normal(scale=0.2, size=3))


def test_rotvec_matrix_round_trip():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(500, 3))
    r[0] = 0.0
    r[1] = [np.pi, 0, 0]
    m = lbs.rotvec_to_matrix(r)
    np.testing.assert_allclose(m @ np.swapaxes(m, 1, 2), np.broadcast_to(np.eye(3), m.shape), atol=1e-12)
    np.testing.assert_allclose(lbs.rotvec_to_matrix(lbs.matrix_to_rotvec(m)), m, atol=1e-9)


def test_anny_matches_anny_rest_shapes(anny_body):
    """Our evaluation of the asset against anny's own outputs (its load time: ``bench``'s
    ``load_body_s``)."""
    ref = np.load(REFERENCE)
    for i in range(3):
        shape = ref[f"phenotype_{i}"]
        np.testing.assert_allclose(anny_body.rest_vertices(shape), ref[f"rest_vertices_{i}"], atol=2e-6)
        np.testing.assert_allclose(anny_body.rest_frames(shape), ref[f"rest_bone_poses_{i}"], atol=2e-6)
    assert anny_body.n_vertices == 12164 and anny_body.n_bones == 104
    assert 1.5 < anny_body.height(anny_body.default_shape()) < 1.8


@pytest.mark.parametrize("kind", ["anny", "smplx"])
def test_pose_unpose_round_trip(kind, anny_body, smplx_body):
    body = anny_body if kind == "anny" else smplx_body
    shape = body.default_shape() + 0.1
    pose = random_pose(body)
    posed = body.pose(shape, pose)
    rest = lbs.unskin_vertices(posed.vertices, body.skin_indices, body.skin_weights, posed.skinning)
    np.testing.assert_allclose(rest, posed.rest_vertices, atol=1e-8)
    zero = body.pose(shape, Pose.zero(body.n_bones))
    np.testing.assert_allclose(zero.vertices, zero.rest_vertices, atol=1e-10)  # zero pose = rest pose
    np.testing.assert_allclose(zero.world_frames, zero.rest_frames, atol=1e-12)


def test_root_translation_moves_everything(anny_body):
    shape = anny_body.default_shape()
    t = np.array([0.3, -0.1, 0.5])
    moved = anny_body.pose(shape, Pose(np.zeros((anny_body.n_bones, 3)), t)).vertices
    np.testing.assert_allclose(moved - anny_body.rest_vertices(shape), np.broadcast_to(t, moved.shape), atol=1e-10)


def test_rotating_a_bone_moves_its_subtree_rigidly(anny_body):
    shape = anny_body.default_shape()
    j = anny_body.bone_index("lowerarm01.L")
    rot = np.zeros((anny_body.n_bones, 3))
    rot[j] = [0.0, 0.0, 0.7]
    posed = anny_body.pose(shape, Pose(rot))
    # the elbow (head of lowerarm) stays put; the hand's head moves
    np.testing.assert_allclose(posed.joints[j], posed.rest_frames[j, :3, 3], atol=1e-12)
    hand = anny_body.bone_index("wrist.L")
    assert np.linalg.norm(posed.joints[hand] - posed.rest_frames[hand, :3, 3]) > 0.05
    # bones outside the subtree do not move
    np.testing.assert_allclose(posed.joints[anny_body.bone_index("head")],
                               posed.rest_frames[anny_body.bone_index("head"), :3, 3], atol=1e-12)


def test_star_pose_spreads_the_legs(anny_body, smplx_body):
    for body in (anny_body, smplx_body):
        shape = body.default_shape()
        rest = body.pose(shape, Pose.zero(body.n_bones))
        star = body.pose(shape, body.star_pose(shape))
        feet = [i for i, n in enumerate(body.bone_names) if n in ("foot.L", "foot.R", "left_foot", "right_foot")]
        gap_rest = abs(rest.joints[feet[0], 0] - rest.joints[feet[1], 0])
        gap_star = abs(star.joints[feet[0], 0] - star.joints[feet[1], 0])
        assert gap_star > gap_rest + 0.3, body.name  # ~0.5 rad per hip on ~0.8 m legs


def test_smplx_file_topology_and_parts(smplx_body):
    assert smplx_body.n_vertices == 9383 and len(smplx_body.faces) == 18732  # eyeballs dropped
    assert smplx_body.n_bones == 55 and smplx_body.faces.max() < 9383
    counts = np.bincount(smplx_body.vertex_part, minlength=len(smplx_body.part_labels))
    assert all(counts[smplx_body.part_labels.index(p)] > 100 for p in ("hand.L", "hand.R", "foot.L", "head", "face"))
    # Z up after conversion, feet at the bottom, facing -Y (the nose is in front)
    rest = smplx_body.rest_vertices(smplx_body.default_shape())
    assert np.ptp(rest[:, 2]) > np.ptp(rest[:, 1])
    face = rest[smplx_body.vertex_part == smplx_body.part_labels.index("face")]
    assert face[:, 1].mean() < rest[:, 1].mean()


def test_smplx_pose_conversion_matches_smpl_lbs(smplx_body):
    """Our Blender-convention LBS reproduces SMPL's own kinematics exactly."""
    body = smplx_body
    rng = np.random.default_rng(3)
    betas, full_pose, transl = rng.normal(size=10), rng.normal(scale=0.3, size=(55, 3)), rng.normal(size=3)
    ours = body.pose(betas, body.pose_from_smplx(betas, full_pose, transl)).vertices
    c = Y_UP_TO_Z_UP
    joints, rest = body.joints(betas) @ c, body.rest_vertices(betas) @ c  # back to SMPL-X's Y up
    rot = lbs.rotvec_to_matrix(full_pose)
    world = np.zeros((55, 4, 4))
    for j in range(55):
        local = np.eye(4)
        local[:3, :3] = rot[j]
        p = body.parents[j]
        local[:3, 3] = joints[j] - (joints[p] if p >= 0 else 0.0)
        world[j] = local if p < 0 else world[p] @ local
    skin = world.copy()
    skin[:, :3, 3] -= np.einsum("jab,jb->ja", world[:, :3, :3], joints)
    reference = lbs.skin_vertices(rest, body.skin_indices, body.skin_weights, skin) + transl
    np.testing.assert_allclose(ours @ c, reference, atol=1e-7)
    back, back_t = body.pose_to_smplx(betas, body.pose_from_smplx(betas, full_pose, transl))
    np.testing.assert_allclose(lbs.rotvec_to_matrix(back), rot, atol=1e-9)
    np.testing.assert_allclose(back_t, transl, atol=1e-12)


def test_smplx_errors_are_clear(tmp_path, smplx_file):
    with pytest.raises(BodyModelError, match="--smplx-model"):
        load_body_model("smplx", None)
    with pytest.raises(BodyModelError, match="not found"):
        load_body_model("smplx", tmp_path / "nowhere")
    bad = tmp_path / "SMPLX_NEUTRAL.npz"
    bad.write_bytes(b"this is not a zip file")
    with pytest.raises(BodyModelError, match="cannot read"):
        load_body_model("smplx", bad)
    z = dict(np.load(smplx_file))
    del z["J_regressor"]
    partial = tmp_path / "partial.npz"
    np.savez(partial, **z)
    with pytest.raises(BodyModelError, match="missing J_regressor"):
        load_body_model("smplx", partial)
    z = dict(np.load(smplx_file))
    z["weights"] = z["weights"][:, :10]
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, **z)
    with pytest.raises(BodyModelError, match="inconsistent"):
        load_body_model("smplx", wrong)
    with pytest.raises(BodyModelError, match="unknown body model"):
        load_body_model("mano")
