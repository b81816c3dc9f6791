"""The command line as a user runs it: subprocesses, exit codes, one-line errors, outputs."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shert_addon.core.inputs.params import save_body_params
from shert_addon.devkit.subjects import make_subject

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
    from shert_addon.core.inputs.gltf_file import check_gltf_file, read_gltf
    from shert_addon.core.outputs.gltf_writer import GENERATOR

    check_gltf_file(out)  # written from the run's arrays by our writer, not Blender's exporter
    gltf, _ = read_gltf(out)
    assert gltf["asset"]["generator"] == GENERATOR and gltf["images"] and len(gltf["skins"]) == 1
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
    assert_one_line_error(shert("register", scan_files / "scan.obj", "--out", out, "--fit", "none"), "--fit none")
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


@pytest.fixture(scope="module")
def raw_scan(tmp_path_factory, anny_body):
    """A scan as a user might export it: millimetres, turned 120 degrees, moved off the origin."""
    from shert_addon.core.body.lbs import rotvec_to_matrix

    d = tmp_path_factory.mktemp("raw")
    subject = make_subject(anny_body, seed=21, scan_triangles=60_000)
    rot = rotvec_to_matrix(np.array([0.0, 0.0, np.radians(120.0)]))
    raw = (subject.scan.vertices @ rot.T + [0.4, -1.2, 0.0]) * 1000.0
    write_obj(d / "raw.obj", raw, subject.scan.faces)
    true_joints = anny_body.pose(subject.params.shape, subject.params.pose).joints
    return d, (true_joints @ rot.T + [0.4, -1.2, 0.0]) * 1000.0


def test_fit_command_writes_loadable_parameters(raw_scan, anny_body):
    from shert_addon.core.fitting.priors import joint_indices
    from shert_addon.core.inputs.params import load_body_params

    d, true_joints_mm = raw_scan
    proc = shert("fit", d / "raw.obj", "--out", d / "fit.json")
    assert proc.returncode == 0, proc.stderr
    assert "units mm" in proc.stderr
    params = load_body_params(d / "fit.json", anny_body)
    # the parameters live in the scan's normalised frame: metres, Z up (this scan is Z up)
    joints = anny_body.pose(params.shape, params.pose).joints
    ji = joint_indices(anny_body)
    err_cm = 100 * np.linalg.norm(joints[ji] - true_joints_mm[ji] / 1000.0, axis=1)
    assert np.median(err_cm) < 3.0 and err_cm.max() < 12.0


def test_register_fits_automatically_without_parameters(raw_scan):
    d, _ = raw_scan
    proc = shert("register", d / "raw.obj", "--out", d / "auto.glb", "--report", d / "auto.json")
    assert proc.returncode == 0, proc.stderr
    r = json.loads((d / "auto.json").read_text())
    assert r["fit"]["score"] < 2.0 and r["scan_frame"]["units"] == "mm"
    assert r["metrics"]["chamfer_cm_outside_holes"] < 0.5
    assert (d / "auto_params.json").exists()  # the fitted parameters are saved beside the result
    # after an automatic fit, the fit <-> SNS rounds ran (the saved parameters are the refined ones),
    # or were skipped because the first SNS already covered >= 90 % of the body, and the report says so
    rounds = r["refit"]
    if "skipped" in rounds[0]:
        assert len(rounds) == 1 and rounds[0]["coverage"] >= 0.9
        # the final follow step only adds sampled surface (vertices it put on the scan); the
        # shard repair before it may take some (a vertex it moves past REPAIRED_M is a hole)
        assert r["metrics"]["hole_fraction"] <= r["follow"]["hole_fraction_before"] + 1e-4
        assert r["follow"]["hole_fraction"] == round(r["metrics"]["hole_fraction"], 4)
    else:
        assert 1 <= len(rounds) <= 2 and all("hole_fraction" in x for x in rounds)


def test_refit_option_is_checked(scan_files, tmp_path):
    assert_one_line_error(shert("register", scan_files / "scan.obj", "--out", tmp_path / "r.blend", "--body-params",
                                scan_files / "params.json", "--refit", "9"), "--refit")


def test_fit_refuses_a_non_person(tmp_path):
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * 0.8
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    write_obj(tmp_path / "cube.obj", v, f)
    assert_one_line_error(shert("fit", tmp_path / "cube.obj", "--out", tmp_path / "p.json"), "")
    assert not (tmp_path / "p.json").exists()


def test_quick_exit_flushes_and_removes_blenders_temp_folder():
    """register / fit end by ``cli.quick_exit`` (no interpreter teardown): what was printed
    arrives, the exit code is kept, and Blender's session temp folder is gone."""
    code = ("import sys, bpy; from shert_addon.cli import quick_exit; "
            "print(bpy.app.tempdir); sys.stdout.write('tail-without-newline'); quick_exit(3)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 3, proc.stderr[-500:]
    tempdir, tail = proc.stdout.splitlines()
    assert tail == "tail-without-newline"
    assert Path(tempdir).name.startswith("blender_") and not Path(tempdir).exists()


def test_fit_under_cprofile_still_writes_the_profile(tmp_path):
    """No quick exit while a profiler watches: ``python -m cProfile -o prof.out -m
    shert_addon fit ...`` (the documented way to profile a command) gets its file."""
    code = ("import sys, cProfile; sys.argv = ['shert', 'fit']; from shert_addon import cli; "
            "cli.run = lambda argv: 0; cProfile.run('cli.main()', %r)" % str(tmp_path / "p.out"))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-500:]
    assert (tmp_path / "p.out").is_file()
