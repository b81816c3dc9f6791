import json
import pickle

import numpy as np
import pytest

from shert_addon.core.body import lbs
from shert_addon.core.body import Pose
from shert_addon.core.inputs.params import BodyParams, ParamsFileError, load_body_params, save_body_params
from shert_addon.core.inputs.scan_checks import ScanError, check_mesh, detect_frame
from shert_addon.core.inputs.scan_geometry import normalize_scan


def test_shert_json_round_trip(anny_body, tmp_path):
    rng = np.random.default_rng(0)
    params = BodyParams("anny", rng.uniform(0, 1, 6), Pose(rng.normal(size=(104, 3)), rng.normal(size=3)))
    save_body_params(tmp_path / "p.json", params, anny_body)
    back = load_body_params(tmp_path / "p.json", anny_body)
    np.testing.assert_allclose(back.shape, params.shape)
    np.testing.assert_allclose(back.pose.rotations, params.pose.rotations)
    np.testing.assert_allclose(back.pose.translation, params.pose.translation)


@pytest.mark.parametrize("suffix", [".npz", ".pkl"])
def test_smplx_parameter_files(smplx_body, tmp_path, suffix):
    rng = np.random.default_rng(1)
    betas = rng.normal(size=10)
    full = rng.normal(scale=0.2, size=(55, 3))
    params = BodyParams("smplx", betas, smplx_body.pose_from_smplx(betas, full, [0.1, 0.2, 0.3]))
    save_body_params(tmp_path / f"p{suffix}", params, smplx_body)
    back = load_body_params(tmp_path / f"p{suffix}", smplx_body)
    np.testing.assert_allclose(lbs.rotvec_to_matrix(back.pose.rotations), params.pose.matrices(), atol=1e-9)
    np.testing.assert_allclose(back.pose.translation, params.pose.translation, atol=1e-12)


def test_smplx_json_with_usual_keys_and_batch_dim(smplx_body, tmp_path):
    data = {"betas": [[0.5, -0.2]], "global_orient": [[0.0, 0.3, 0.0]], "body_pose": [[0.0] * 63],
            "transl": [[0.0, 1.0, 0.0]]}
    (tmp_path / "p.json").write_text(json.dumps(data))
    p = load_body_params(tmp_path / "p.json", smplx_body)
    assert p.shape[:2].tolist() == [0.5, -0.2] and len(p.shape) == 10
    np.testing.assert_allclose(p.pose.translation, [0.0, 0.0, 1.0])  # Y up -> Z up


def test_bad_parameter_files(anny_body, smplx_body, tmp_path):
    with pytest.raises(ParamsFileError, match="not found"):
        load_body_params(tmp_path / "missing.json", anny_body)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ParamsFileError, match="cannot read"):
        load_body_params(tmp_path / "bad.json", anny_body)
    (tmp_path / "x.txt").write_text("1")
    with pytest.raises(ParamsFileError, match="unsupported"):
        load_body_params(tmp_path / "x.txt", anny_body)
    np.savez(tmp_path / "pca.npz", left_hand_pose=np.zeros((1, 12)))
    with pytest.raises(ParamsFileError, match="PCA"):
        load_body_params(tmp_path / "pca.npz", smplx_body)
    with pytest.raises(ParamsFileError, match="select the SMPL-X"):
        load_body_params(tmp_path / "pca.npz", anny_body)
    (tmp_path / "other.json").write_text(json.dumps({"body_model": "smplx", "rotations": {}}))
    with pytest.raises(ParamsFileError, match="'smplx'"):
        load_body_params(tmp_path / "other.json", anny_body)

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    with open(tmp_path / "evil.pkl", "wb") as fh:
        pickle.dump({"betas": Evil()}, fh)
    with pytest.raises(ParamsFileError, match="refusing"):
        load_body_params(tmp_path / "evil.pkl", smplx_body)


def cube():
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


@pytest.mark.parametrize("scale,units", [(1.0, "m"), (100.0, "cm"), (1000.0, "mm")])
def test_units_detected(scale, units):
    v, f = cube()
    v = v * np.array([0.5, 0.3, 1.7]) * scale
    out, frame = normalize_scan(v, f)
    assert frame.units == units
    assert np.isclose(np.ptp(out[:, 2]), 1.7)


def test_y_up_detected_and_converted():
    v, f = cube()
    v = v * np.array([0.5, 1.7, 0.3])  # tall along Y
    out, frame = normalize_scan(v, f)
    assert frame.up == "Y" and any("Y up" in n for n in frame.notes)
    assert np.isclose(np.ptp(out[:, 2]), 1.7)
    np.testing.assert_allclose(frame.invert(out), v, atol=1e-12)
    assert detect_frame(v, up="Z").up == "Z"  # an explicit choice wins


def test_scan_refusals():
    v, f = cube()
    with pytest.raises(ScanError, match="no unit"):
        normalize_scan(v * 5.0, f)  # 5 units tall: not a person in m, cm or mm
    with pytest.raises(ScanError, match="no faces"):
        check_mesh(v, np.zeros((0, 3), int))
    with pytest.raises(ScanError, match="no vertices"):
        check_mesh(np.zeros((0, 3)), f)
    bad = v.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ScanError, match="NaN"):
        check_mesh(bad, f)
