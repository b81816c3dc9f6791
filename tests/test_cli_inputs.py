"""Command-line inputs other than a scan mesh: an SDF grid file, a mesh registered as an SDF."""
import json

import numpy as np
import pytest

from shert_addon.core.inputs import sdf
from shert_addon.core.inputs.params import save_body_params
from shert_addon.devkit.subjects import make_subject
from test_cli import assert_one_line_error, shert, write_obj


@pytest.fixture(scope="module")
def sdf_files(tmp_path_factory, anny_body):
    d = tmp_path_factory.mktemp("cli_sdf")
    subject = make_subject(anny_body, seed=5, scan_triangles=60_000)
    write_obj(d / "scan.obj", subject.scan.vertices, subject.scan.faces)
    sdf.save_sdf_npz(d / "grid.npz", sdf.mesh_to_sdf(subject.scan.vertices, subject.scan.faces, 0.008))
    save_body_params(d / "params.json", subject.params, anny_body)
    return d, subject


def test_register_an_sdf_grid(sdf_files):
    """What ``register --sdf`` runs (in-process, small texture: the flags are checked below)."""
    from shert_addon.services.register_command import RegisterRequest, register_file

    d, _ = sdf_files
    out, report = d / "sdf.obj", d / "sdf.json"
    register_file(RegisterRequest(out, body_params=d / "params.json", report=report, sdf=d / "grid.npz",
                                  options={"texture": 256}), progress=lambda f, m: None)
    r = json.loads(report.read_text())
    assert r["target"] == "sdf_grid" and r["template_vertices"] == 194_075 and r["uv_source"] == "anny asset"
    assert out.stat().st_size > 1_000_000
    # against the grid's own zero level set (marching cubes)
    assert r["metrics"]["chamfer_cm_outside_holes"] < 0.5


def test_sdf_inputs_are_checked(sdf_files, tmp_path):
    d, _ = sdf_files
    out = tmp_path / "never.obj"
    assert_one_line_error(shert("register", d / "scan.obj", "--sdf", d / "grid.npz", "--out", out), "exactly one")
    np.savez(tmp_path / "bad.npz", values=np.ones((3, 3, 3)))
    assert_one_line_error(shert("register", "--sdf", tmp_path / "bad.npz", "--out", out,
                                "--body-params", d / "params.json"), "no sign change")
    # --sdf-mesh reads the mesh, then checks the grid spacing (the registration itself: test_sdf_targets)
    assert_one_line_error(shert("register", "--sdf-mesh", d / "scan.obj", "--sdf-voxel", "0.5", "--out", out,
                                "--body-params", d / "params.json"), "--sdf-voxel")
    assert not out.exists()


def test_swap_parts_command_checks_its_files(tmp_path):
    (tmp_path / "a.obj").write_text("")
    assert_one_line_error(shert("swap-parts", tmp_path / "a.obj", tmp_path / "b.blend", "--out", tmp_path / "o.blend"),
                          "result .blend")


def test_animate_command_checks_its_files(tmp_path):
    assert_one_line_error(shert("animate", tmp_path / "r.blend", tmp_path / "m.npz", "--out", tmp_path / "a.glb"),
                          "result .blend")


def test_learned_bench_json_may_not_replace_residual_weights(tmp_path):
    weights = tmp_path / "w.npz"
    weights.write_bytes(b"weights the user trained")
    proc = shert("learned-bench", "--scans", tmp_path, "--residual-weights", weights, "--json", weights)
    assert_one_line_error(proc, "--residual-weights")
    assert weights.read_bytes() == b"weights the user trained"
