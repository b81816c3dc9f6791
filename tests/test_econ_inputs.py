"""ECON / ICON output folders as input: their layout and conventions, written by the test."""
import json

import numpy as np
import pytest
import torch

from shert_addon.core.inputs import econ
from shert_addon.core.body.smplx import JOINT_NAMES
from shert_addon.core.inputs.scan_checks import Y_UP_TO_Z_UP
from shert_addon.devkit.subjects import make_subject, random_params
from shert_addon.services import inputs

SCALE = 1.37  # ECON's normalisation of the image crop (any value)


def write_obj(path, vertices, faces=None):
    lines = [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in vertices]
    lines += [] if faces is None else [f"f {a} {b} {c}" for a, b, c in np.asarray(faces) + 1]
    path.write_text("\n".join(lines) + "\n")


def to_smplx_frame(points_z_up):
    return np.asarray(points_z_up) @ Y_UP_TO_Z_UP  # Z up -> SMPL-X's Y up (C.T p)


@pytest.fixture(scope="module")
def subject(smplx_body):
    params = random_params(smplx_body, seed=4, pose_scale=0.5)
    return make_subject(smplx_body, seed=4, scan_triangles=60_000, params=params)


def write_econ(root, body, subject, with_body_mesh=True):
    """ECON's layout: <out>/econ/obj/<name>_0_full.obj, _smpl_00.obj, _smpl_00.npy (tensors)."""
    d = root / "econ" / "obj"
    d.mkdir(parents=True)
    full, transl = body.pose_to_smplx(subject.params.shape, subject.params.pose)
    j = {n: i for i, n in enumerate(JOINT_NAMES)}
    t = lambda a: torch.tensor(np.asarray(a, np.float32))  # noqa: E731
    info = {"betas": t(subject.params.shape[None]), "global_orient": t(full[None, :1]),
            "body_pose": t(full[None, 1:22]), "jaw_pose": t(full[None, j["jaw"]:j["jaw"] + 1]),
            "left_hand_pose": t(full[None, 25:40]), "right_hand_pose": t(full[None, 40:55]),
            "transl": t(transl), "expression": t(np.zeros((1, 50))), "scale": t([SCALE])}
    np.save(d / "img_smpl_00.npy", info, allow_pickle=True)
    econ_frame = lambda p: to_smplx_frame(p) * SCALE @ econ.ECON_FLIP  # ((M + t) * s) * (1, -1, -1)  # noqa: E731
    write_obj(d / "img_0_full.obj", econ_frame(subject.scan.vertices), subject.scan.faces)
    if with_body_mesh:
        write_obj(d / "img_smpl_00.obj", econ_frame(body.pose(subject.params.shape, subject.params.pose).vertices))
    return root


def test_econ_folder_comes_back_in_the_body_frame(smplx_body, subject, tmp_path):
    for with_mesh in (True, False):  # measured frame / ECON's convention with its saved scale
        root = write_econ(tmp_path / f"econ_{with_mesh}", smplx_body, subject, with_mesh)
        scan, params, files = inputs.read_reconstruction(root, smplx_body)
        assert files.kind == "econ" and files.name == "img"
        np.testing.assert_allclose(scan.vertices, subject.scan.vertices, atol=2e-5)
        assert np.array_equal(scan.faces, subject.scan.faces)
        np.testing.assert_allclose(params.pose.rotations, subject.params.pose.rotations, atol=1e-5)
        np.testing.assert_allclose(params.shape, subject.params.shape, atol=1e-6)
        assert ("fitted" if with_mesh else "convention") in scan.frame.notes[0]


def test_icon_folder_with_6d_and_matrix_rotations_and_a_mirrored_frame(smplx_body, subject, tmp_path):
    from shert_addon.core.body.lbs import rotvec_to_matrix

    d = tmp_path / "results" / "icon-filter" / "obj"
    d.mkdir(parents=True)
    full, transl = smplx_body.pose_to_smplx(subject.params.shape, subject.params.pose)
    mats = rotvec_to_matrix(full)
    info = {"betas": torch.tensor(subject.params.shape[None]), "orient": torch.tensor(mats[None, :1]),
            "pose": torch.tensor(mats[None, 1:22, :, :2].reshape(1, 21, 6)),  # 6D: first two columns
            "trans": torch.tensor(transl[None])}
    np.save(d / "img_smpl.npy", info, allow_pickle=True)
    mirror = np.diag([1.0, 1.0, -1.0])
    icon_frame = lambda p: (to_smplx_frame(p) * 0.8 + [0.1, 0.2, 0.3]) @ mirror  # (M s + t) * (1, 1, -1)  # noqa: E731
    write_obj(d / "img_refine.obj", icon_frame(subject.scan.vertices), subject.scan.faces[:, ::-1])
    # ICON saves no hand poses: the body mesh is posed with flat hands
    flat = full.copy()
    flat[22:] = 0.0
    body_pose = smplx_body.pose_from_smplx(subject.params.shape, flat, transl)
    write_obj(d / "img_smpl.obj", icon_frame(smplx_body.pose(subject.params.shape, body_pose).vertices))
    scan, params, files = inputs.read_reconstruction(tmp_path / "results", smplx_body)
    assert files.kind == "icon" and files.mesh.name == "img_refine.obj"
    np.testing.assert_allclose(scan.vertices, subject.scan.vertices, atol=2e-5)
    assert np.array_equal(scan.faces, subject.scan.faces)  # re-wound after the mirror: outward again
    np.testing.assert_allclose(params.pose.rotations[1:22], subject.params.pose.rotations[1:22], atol=1e-5)


def test_bad_folders_say_what_is_wrong(smplx_body, anny_body, subject, tmp_path):
    root = write_econ(tmp_path / "econ", smplx_body, subject)
    with pytest.raises(ValueError, match="--body smplx"):
        inputs.read_reconstruction(root, anny_body)
    with pytest.raises(econ.ReconstructionError, match="no ECON"):
        inputs.read_reconstruction(tmp_path / "econ" / "econ" / "obj", smplx_body, name="other")
    info = np.load(root / "econ" / "obj" / "img_smpl_00.npy", allow_pickle=True).item()
    info["body_pose"] = info["body_pose"] + 0.4  # another run's parameters
    np.save(root / "econ" / "obj" / "img_smpl_00.npy", info, allow_pickle=True)
    with pytest.raises(econ.ReconstructionError, match="do not pose the body"):
        inputs.read_reconstruction(root, smplx_body)


def test_register_an_econ_folder(smplx_body, smplx_file, subject, tmp_path):
    from shert_addon.services.register_command import RegisterRequest, register_file

    root = write_econ(tmp_path / "econ", smplx_body, subject)
    request = RegisterRequest(tmp_path / "r.glb", econ=root, report=tmp_path / "r.json",
                              options={"body": "smplx", "smplx_model": smplx_file.parent, "texture": 256})
    report = register_file(request, progress=lambda f, m: None)
    assert report["reconstruction"]["kind"] == "econ" and report["template_vertices"] == 149_921
    assert report["uv_source"] == "model file"
    assert report["metrics"]["chamfer_cm_outside_holes"] < 0.5
    assert json.loads((tmp_path / "r.json").read_text())["target"] == "mesh"
