"""Motion: AMASS-style files, retargeting (exact on SMPL-X, by name onto anny), the Action, and
the animated glTF's round trip."""
import bpy
import numpy as np
import pytest

from shert_addon.blender import armature as arm
from shert_addon.blender.io import export_objects, reset_scene
from shert_addon.core.body import lbs
from shert_addon.core.inputs import motion as mo
from shert_addon.core.inputs.scan_checks import Y_UP_TO_Z_UP as C
from shert_addon.services import animation, scene

T, FPS = 12, 24.0


def write_motion(path, full_pose, trans, split=False):
    t = len(full_pose)
    flat = full_pose.reshape(t, 165)
    if split:
        np.savez(path, root_orient=flat[:, :3], pose_body=flat[:, 3:66], pose_jaw=flat[:, 66:69],
                 pose_eye=flat[:, 69:75], pose_hand=flat[:, 75:], trans=trans, mocap_frame_rate=FPS)
    else:
        np.savez(path, poses=flat, trans=trans, mocap_frame_rate=FPS, gender="neutral")
    return path


def random_motion(seed=0, scale=0.3):
    rng = np.random.default_rng(seed)
    pose = rng.normal(scale=scale, size=(T, 55, 3)) * np.linspace(0, 1, T)[:, None, None]
    trans = np.cumsum(rng.normal(scale=0.01, size=(T, 3)), axis=0)
    return pose, trans


def test_motion_files(tmp_path):
    pose, trans = random_motion()
    a = mo.load_motion(write_motion(tmp_path / "a.npz", pose, trans))
    b = mo.load_motion(write_motion(tmp_path / "b.npz", pose, trans, split=True))
    assert a.n_frames == T and a.fps == FPS and np.allclose(a.full_pose, pose) and np.allclose(b.full_pose, pose)
    smplh = np.concatenate([pose[:, :22], pose[:, 25:]], axis=1).reshape(T, 156)  # SMPL+H: no jaw / eyes
    np.savez(tmp_path / "h.npz", poses=smplh, trans=trans, mocap_framerate=60.0)
    h = mo.load_motion(tmp_path / "h.npz")
    assert h.fps == 60.0 and np.allclose(h.full_pose[:, 25:], pose[:, 25:]) and not h.full_pose[:, 22:25].any()
    np.savez(tmp_path / "bad.npz", poses=np.zeros((T, 99)))
    with pytest.raises(mo.MotionError, match="165"):
        mo.load_motion(tmp_path / "bad.npz")


def test_smplx_rig_is_posed_exactly_and_amass_world_agrees(smplx_body):
    body, shape = smplx_body, smplx_body.default_shape() + 0.5
    pose, trans = random_motion(1)
    y_up = mo.Motion(pose, trans, FPS, "Y")
    frames = body.rest_frames(shape)
    rot = mo.retarget(mo.world_rotations(y_up, mo.SMPLX_PARENTS), body.bone_names, body.parents, frames,
                      {j: j for j in mo.JOINT_NAMES}, align_rest=False)
    pelvis = body.joints(shape)[0]
    tr = mo.root_translations(y_up, pelvis, np.zeros(3))
    for t in (0, T // 2, T - 1):  # the same as SMPL-X's own parameters, frame by frame
        p = body.pose_from_smplx(shape, pose[t], trans[t])
        np.testing.assert_allclose(lbs.rotvec_to_matrix(rot[t]), p.matrices(), atol=1e-9)
        np.testing.assert_allclose(tr[t], p.translation, atol=1e-12)
    # the same motion in AMASS's Z-up world: root' = C R_root, trans' = C (J0 + trans) - J0
    j0 = C.T @ pelvis
    root = lbs.matrix_to_rotvec(C @ lbs.rotvec_to_matrix(pose[:, 0]))
    z_pose = pose.copy()
    z_pose[:, 0] = root
    z_up = mo.Motion(z_pose, (j0 + trans) @ C.T - j0, FPS, "Z")
    rot_z = mo.retarget(mo.world_rotations(z_up, mo.SMPLX_PARENTS), body.bone_names, body.parents, frames,
                        {j: j for j in mo.JOINT_NAMES}, align_rest=False)
    np.testing.assert_allclose(rot_z, rot, atol=1e-9)
    np.testing.assert_allclose(mo.root_translations(z_up, pelvis, np.zeros(3)), tr, atol=1e-12)


def anny_world(anny_body, rotations, bone):
    frames = anny_body.rest_frames(anny_body.default_shape())
    world, _ = lbs.forward_kinematics(frames, anny_body.parents, rotations)
    return world[anny_body.bone_names.index(bone)]


def test_anny_retarget_stands_in_t_pose_and_follows_the_elbow(anny_body):
    pose = np.zeros((2, 55, 3))
    pose[:, 0] = [np.pi / 2, 0, 0]  # AMASS: the root stands the Y-up model up in a Z-up world
    pose[1, mo.JOINT_NAMES.index("left_elbow")] = [0, np.pi / 2, 0]  # about SMPL-X's up (Y) axis
    m = mo.Motion(pose, np.zeros((2, 3)), FPS, "Z")
    frames = anny_body.rest_frames(anny_body.default_shape())
    rot = mo.retarget(mo.world_rotations(m, mo.SMPLX_PARENTS), anny_body.bone_names, anny_body.parents, frames,
                      mo.ANNY_BONES, align_rest=True)
    for bone, direction in (("upperarm01.L", [1, 0, 0]), ("upperarm01.R", [-1, 0, 0]),
                            ("lowerarm01.L", [1, 0, 0]), ("upperleg01.L", [0, 0, -1]), ("spine03", [0, 0, 1])):
        np.testing.assert_allclose(anny_world(anny_body, rot[0], bone)[:3, 1], direction, atol=1e-6)
    # frame 1: the forearm turned 90 degrees about the up axis: +X -> +Y (backwards), upper arm unchanged
    np.testing.assert_allclose(anny_world(anny_body, rot[1], "lowerarm01.L")[:3, 1], [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(anny_world(anny_body, rot[1], "upperarm01.L")[:3, 1], [1, 0, 0], atol=1e-6)


def deformation(rig, bone, frame):
    """World-space deformation matrix of a bone at a frame (independent of its rest axes)."""
    bpy.context.scene.frame_set(frame)
    pb = rig.pose.bones[bone]
    return np.array(rig.matrix_world @ pb.matrix @ pb.bone.matrix_local.inverted())


def test_animate_file_and_gltf_round_trip(anny_body, tmp_path):
    reset_scene()
    rig = scene.add_body("anny")
    rig.children[0]["shert_result"] = True  # stands in for a registered result
    export_objects([rig], tmp_path / "result.blend")
    pose, trans = random_motion(2, scale=0.25)
    pose[:, 0] = [np.pi / 2, 0, 0]
    motion = write_motion(tmp_path / "walk.npz", pose, trans)
    report = animation.animate_file(tmp_path / "result.blend", motion, tmp_path / "anim.glb")
    assert report["frames"] == T and report["bones_driven"] == len(mo.ANNY_BONES)
    rig = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    assert rig.animation_data.action.name == "walk" and bpy.context.scene.frame_end == T
    # the Action plays the retargeted poses
    frames = arm.rest_matrices(rig, anny_body.bone_names)
    expect = mo.retarget(mo.world_rotations(mo.load_motion(motion), mo.SMPLX_PARENTS), anny_body.bone_names,
                         anny_body.parents, frames, mo.ANNY_BONES, align_rest=True)
    k = T - 3
    bpy.context.scene.frame_set(1 + k)
    got = arm.get_pose(rig, anny_body.bone_names)
    np.testing.assert_allclose(lbs.rotvec_to_matrix(got.rotations), lbs.rotvec_to_matrix(expect[k]), atol=1e-5)
    before = {b: deformation(rig, b, 1 + k) for b in ("lowerarm01.L", "head", "upperleg01.R")}
    # re-import the animated glTF: the same bone deformation at the same frame
    reset_scene()
    assert bpy.ops.import_scene.gltf(filepath=str(tmp_path / "anim.glb")) == {"FINISHED"}
    imported = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    assert imported.animation_data is not None and imported.animation_data.action is not None
    for bone, m in before.items():
        np.testing.assert_allclose(deformation(imported, bone, 1 + k), m, atol=2e-3)  # rotation and location
    assert np.abs(deformation(imported, "head", 1 + k) - deformation(imported, "head", 1)).max() > 0.05  # it moves
    reset_scene()


def test_apply_motion_operator(anny_body, tmp_path):
    import shert_addon

    reset_scene()
    shert_addon.register()
    try:
        rig = scene.add_body("anny")
        pose, trans = random_motion(3)
        pose[:, 0] = [np.pi / 2, 0, 0]
        path = write_motion(tmp_path / "jump.npz", pose, trans)
        bpy.context.view_layer.objects.active = rig.children[0]  # the result (or its rig) active
        assert bpy.ops.shert.animate(filepath=str(path)) == {"FINISHED"}
        assert rig.animation_data.action.name == "jump"
        n_actions = len(bpy.data.actions)
        np.savez(tmp_path / "bad.npz", poses=np.zeros((3, 7)))
        with pytest.raises(RuntimeError, match="165"):
            bpy.ops.shert.animate(filepath=str(tmp_path / "bad.npz"))
        assert len(bpy.data.actions) == n_actions
    finally:
        shert_addon.unregister()
        reset_scene()
