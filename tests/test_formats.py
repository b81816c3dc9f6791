"""Versioned file formats: every file core reads and writes names its format and version, the
loader checks both and says what to do; unnamed files of before are still read (except the
embedded body asset, which must name itself)."""
import importlib.util
import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from shert_addon.core.body import BodyModelError
from shert_addon.core.body.anny import ASSET, AnnyBody
from shert_addon.core.inputs import formats, sdf
from shert_addon.core.inputs.params import ParamsFileError, load_body_params, save_body_params
from shert_addon.core.texture.photo import CameraError, read_cameras_json

ROOT = Path(__file__).resolve().parents[1]
CAMERA = {"width": 64, "height": 64, "fx": 80.0, "fy": 80.0, "cx": 32.0, "cy": 32.0,
          "world_to_camera": np.eye(4).tolist()}


def test_a_format_reads_its_versions_and_refuses_the_rest():
    f = formats.FileFormat("shert-thing", 2, "SHERT thing", "make it with `shert thing`")
    assert f.check_json({"format": "shert-thing", "version": 2}, "a.json") == 2
    assert f.check_json({"version": 1}, "a.json") == 1  # named before formats had names
    assert f.check_json({}, "a.json") == 1
    for data, words in (({"format": "shert-other", "version": 1}, ["'shert-other'", "not a SHERT thing", "shert thing"]),
                        ({"format": "shert-thing", "version": 3}, ["version 3 is newer", "(version 2)", "update SHERT"]),
                        ({"format": "shert-thing"}, ["without a version"]),
                        ({"format": "shert-thing", "version": True}, ["integer >= 1"]),
                        ({"format": "shert-thing", "version": 0}, ["integer >= 1"]),
                        ({"format": 7, "version": 1}, ["format must be a string"])):
        with pytest.raises(formats.FormatError) as err:
            f.check_json(data, "a.json")
        assert all(w in str(err.value) for w in ["a.json", *words]), str(err.value)
    required = formats.FileFormat("shert-asset", 1, "asset", "rebuild it", required=True)
    with pytest.raises(ValueError, match="no format name.*rebuild it"):
        required.check_npz({}, "x.npz", ValueError)
    assert required.check_npz(required.npz_header(), "x.npz") == 1


def _asset_copy(tmp_path, header: dict | None, drop: tuple = ()) -> Path:
    """The shipped asset rewritten with ``header`` arrays instead of its own (None: none) and
    without the arrays ``drop``."""
    out = tmp_path / "anny_body.npz"
    with zipfile.ZipFile(ASSET) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for name in src.namelist():
            if name not in ("format.npy", "format_version.npy") and name[:-4] not in drop:
                dst.writestr(name, src.read(name))
        for key, value in (header or {}).items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(value))
            dst.writestr(f"{key}.npy", buf.getvalue())
    return out


def test_the_shipped_body_asset_names_its_format():
    with np.load(ASSET) as z:
        assert str(z["format"]) == "shert-anny-body" and int(z["format_version"]) == formats.ANNY_BODY.version


@pytest.mark.parametrize("header, drop, words", [
    (None, (), ["no format name", "python tools/export_anny_asset.py"]),
    ({"format": "shert-sdf-grid", "format_version": 1}, (), ["'shert-sdf-grid'", "python tools/export_anny_asset.py"]),
    ({"format": "shert-anny-body", "format_version": 2}, (), ["version 2 is newer", "update SHERT"]),
    (formats.ANNY_BODY.npz_header(), ("skin_weights", "bone_parents"),
     ["lacks skin_weights, bone_parents", "python tools/export_anny_asset.py"]),
])
def test_a_changed_body_asset_says_how_to_rebuild_it(tmp_path, header, drop, words):
    with pytest.raises(BodyModelError) as err:
        AnnyBody(_asset_copy(tmp_path, header, drop))
    assert all(w in str(err.value) for w in words), str(err.value)


def test_stamping_an_unnamed_asset_keeps_its_arrays_byte_for_byte(tmp_path):
    spec = importlib.util.spec_from_file_location("export_anny_asset", ROOT / "tools" / "export_anny_asset.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    path = _asset_copy(tmp_path, None)
    before = {n: zipfile.ZipFile(path).read(n) for n in zipfile.ZipFile(path).namelist()}
    tool.stamp(path)
    with zipfile.ZipFile(path) as z:
        assert all(z.read(n) == data for n, data in before.items())
    body = AnnyBody(path)
    assert body.n_vertices == 12164


def _grid() -> sdf.SDFGrid:
    g = np.linspace(-1, 1, 9)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    return sdf.SDFGrid(np.sqrt(x ** 2 + y ** 2 + z ** 2) - 0.5, (-1, -1, -1), 0.25)


def test_sdf_grids_are_written_named_and_read_with_or_without_a_name(tmp_path):
    sdf.save_sdf_npz(tmp_path / "g.npz", _grid())
    with np.load(tmp_path / "g.npz") as z:
        assert str(z["format"]) == "shert-sdf-grid" and int(z["format_version"]) == 1
    np.testing.assert_array_equal(sdf.load_sdf_npz(tmp_path / "g.npz").values, _grid().values)
    np.savez(tmp_path / "other_tool.npz", values=_grid().values, origin=np.full(3, -1.0), voxel_size=0.25)
    np.testing.assert_array_equal(sdf.load_sdf_npz(tmp_path / "other_tool.npz").values, _grid().values)
    for name, header, words in (("future.npz", {"format": "shert-sdf-grid", "format_version": 2},
                                 ["version 2 is newer", "update SHERT"]),
                                ("foreign.npz", {"format": "shert-anny-body", "format_version": 1},
                                 ["'shert-anny-body'", "not a SHERT SDF grid", "--sdf-mesh"])):
        np.savez(tmp_path / name, values=_grid().values, origin=np.full(3, -1.0), voxel_size=0.25, **header)
        with pytest.raises(sdf.SDFError) as err:
            sdf.load_sdf_npz(tmp_path / name)
        assert all(w in str(err.value) for w in [name, *words]), str(err.value)


def test_cameras_json_names_its_format(tmp_path):
    for i, data in enumerate(({**formats.CAMERAS.header(), "cameras": [CAMERA]}, {"cameras": [CAMERA]}, [CAMERA])):
        (tmp_path / f"c{i}.json").write_text(json.dumps(data))
        assert len(read_cameras_json(tmp_path / f"c{i}.json")) == 1
    (tmp_path / "p.json").write_text(json.dumps({"format": "shert-body-params", "version": 1, "cameras": [CAMERA]}))
    with pytest.raises(CameraError, match="'shert-body-params' file, not a SHERT cameras file"):
        read_cameras_json(tmp_path / "p.json")


def test_body_parameters_name_their_format(anny_body, tmp_path):
    from shert_addon.devkit.subjects import random_params

    save_body_params(tmp_path / "p.json", random_params(anny_body, seed=1), anny_body)
    data = json.loads((tmp_path / "p.json").read_text())
    assert (data["format"], data["version"]) == ("shert-body-params", formats.PARAMS.version)
    load_body_params(tmp_path / "p.json", anny_body)
    data.pop("format")  # as written before the name
    (tmp_path / "old.json").write_text(json.dumps(data))
    load_body_params(tmp_path / "old.json", anny_body)
    (tmp_path / "cams.json").write_text(json.dumps({**data, "format": "shert-cameras"}))
    with pytest.raises(ParamsFileError, match="'shert-cameras' file, not a SHERT body parameters file"):
        load_body_params(tmp_path / "cams.json", anny_body)


def test_landmark_records_name_their_format_and_read_back(tmp_path):
    from types import SimpleNamespace

    from shert_addon.services.landmark_files import load_landmarks
    from shert_addon.services.fitting import landmarks_record

    fit = SimpleNamespace(details={"landmarks": {"points": {"head": [0.0, 0.1, 1.6]}, "confidence": {"head": 0.9}}},
                          frame=SimpleNamespace(invert=lambda p: p))
    record = landmarks_record(fit, {"head": "head"})
    assert (record["format"], record["version"]) == ("shert-landmarks", formats.LANDMARKS.version)
    (tmp_path / "l.json").write_text(json.dumps(record))
    np.testing.assert_allclose(load_landmarks(tmp_path / "l.json")["head"], [0.0, 0.1, 1.6])
