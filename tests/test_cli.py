"""The command line as a user runs it: subprocesses, exit codes, one-line errors, outputs."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shert_addon.core.params import save_body_params
from shert_addon.core.subjects import make_subject

ROOT = Path(__file__).resolve().parents[1]


def shert(*args, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "shert_addon", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=ROOT)


def write_obj(path, vertices, faces):
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices] + [f"f {a} {b} {c}" for a, b, c in faces + 1]
    Path(path).write_text("\n".join(lines) + "\n")


def assert_one_line_error(proc, pattern):
    assert proc.returncode != 0, proc.stdout
    err = [line for line in proc.stderr.splitlines() if line.startswith("shert: error:")]
    assert len(err) == 1, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert pattern.lower() in err[0].lower(), err[0]


@pytest.fixture(scope="module")
def scan_files(tmp_path_factory, anny_body):
    d = tmp_path_factory.mktemp("cli")
    subject = make_subject(anny_body, seed=5, scan_triangles=60_000)
    v, f = subject.scan.vertices, subject.scan.faces
    write_obj(d / "scan.obj", v, f)
    write_obj(d / "scan_mm.obj", v * 1000.0, f)
    y_up = v @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float).T  # Z up -> Y up
    write_obj(d / "scan_yup.obj", y_up, f)
    save_body_params(d / "params.json", subject.params, anny_body)
    return d


def test_register_writes_result_and_report(scan_files):
    out, report = scan_files / "result.glb", scan_files / "report.json"
    proc = shert("register", scan_files / "scan.obj", "--out", out, "--body-params", scan_files / "params.json",
                 "--report", report)
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 1_000_000
    r = json.loads(report.read_text())
    for key in ("body_model", "template_vertices", "scan_faces", "timings", "metrics"):
        assert key in r
    assert r["body_model"] == "anny" and r["template_vertices"] == 194_075
    assert set(r["timings"]) >= {"sns_s", "completion_s", "total_s"}
    assert set(r["metrics"]) >= {"p2s_cm", "chamfer_cm", "g_avg", "theta_lt30_pct", "hole_fraction"}
    assert r["metrics"]["chamfer_cm_outside_holes"] < 0.5
    # an existing output is never overwritten without --overwrite
    again = shert("register", scan_files / "scan.obj", "--out", out, "--body-params", scan_files / "params.json")
    assert_one_line_error(again, "--overwrite")


@pytest.mark.parametrize("name,note", [("scan_mm.obj", "units mm"), ("scan_yup.obj", "Y up")])
def test_units_and_up_axis_are_detected_and_said(scan_files, name, note):
    out = scan_files / f"{name}.obj"
    proc = shert("register", scan_files / name, "--out", out, "--body-params", scan_files / "params.json",
                 "--report", scan_files / f"{name}.json")
    assert proc.returncode == 0, proc.stderr
    assert note in proc.stderr
    r = json.loads((scan_files / f"{name}.json").read_text())
    assert r["metrics"]["chamfer_cm_outside_holes"] < 0.5


def test_bad_inputs_fail_cleanly(scan_files, tmp_path):
    params = scan_files / "params.json"
    out = tmp_path / "never.blend"
    assert_one_line_error(shert("register", tmp_path / "missing.obj", "--out", out, "--body-params", params),
                          "not found")
    (tmp_path / "notes.txt").write_text("hello")
    assert_one_line_error(shert("register", tmp_path / "notes.txt", "--out", out, "--body-params", params), ".txt")
    (tmp_path / "empty.obj").write_text("")
    assert_one_line_error(shert("register", tmp_path / "empty.obj", "--out", out, "--body-params", params), "")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    assert_one_line_error(shert("register", tmp_path / "points.obj", "--out", out, "--body-params", params), "")
    assert_one_line_error(shert("register", scan_files / "scan.obj", "--out", out), "automatic body fitting")
    assert_one_line_error(shert("register", scan_files / "scan.obj", "--out", out, "--body", "smplx",
                                "--body-params", params), "smplx-model")
    assert_one_line_error(shert("register", scan_files / "scan.obj", "--out", out, "--body", "smplx",
                                "--smplx-model", tmp_path, "--body-params", params), "not found")
    assert not out.exists()


def test_barely_overlapping_scan_is_refused(scan_files, tmp_path, anny_body):
    # the scan moved 0.6 m sideways: the body parameters no longer match it
    lines = (scan_files / "scan.obj").read_text().splitlines()
    v = np.array([l.split()[1:] for l in lines if l.startswith("v ")], float) + [0.6, 0.0, 0.0]
    f = np.array([l.split()[1:] for l in lines if l.startswith("f ")], int) - 1
    write_obj(tmp_path / "moved.obj", v, f)
    proc = shert("register", tmp_path / "moved.obj", "--out", tmp_path / "r.blend", "--body-params",
                 scan_files / "params.json")
    assert_one_line_error(proc, "covers only")
    assert not (tmp_path / "r.blend").exists()


def test_blender_script_entry_takes_the_same_arguments(scan_files, tmp_path):
    """``blender -b -P shert_addon/cli.py -- register ...`` is emulated by running cli.py as a script."""
    out = tmp_path / "script.obj"
    proc = subprocess.run([sys.executable, str(ROOT / "shert_addon" / "cli.py"), "--", "register",
                           str(scan_files / "scan.obj"), "--out", str(out), "--body-params",
                           str(scan_files / "params.json")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert out.exists() and out.stat().st_size > 1_000_000
