"""Hostile input on the command line (issue 9): every case ends either with exit code 2 and
one ``shert: error:`` line (no traceback, no output file, no existing file changed) or
with exit code 0 and a correct result; none hangs. The inputs are generated here.

Cases run in batches through ``tests/hostile_runner.py`` (one process per batch, a
watchdog per case), so a hang fails its case instead of stalling the suite."""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shert_addon.core.inputs.params import save_body_params
from shert_addon.devkit.subjects import make_subject
from test_cli import ROOT, write_obj

REFUSAL_TIMEOUT_S = 60
WORK_TIMEOUT_S = 120


# --------------------------------------------------------------------------- generated inputs

@pytest.fixture(scope="module")
def subject(anny_body):
    return make_subject(anny_body, seed=7, scan_triangles=20_000)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, subject, anny_body):
    """A folder with a good small scan and its true parameters, and files that already exist
    (which no refused run may change)."""
    d = tmp_path_factory.mktemp("hostile")
    v, f = subject.scan.vertices, subject.scan.faces
    write_obj(d / "scan.obj", v, f)
    save_body_params(d / "params.json", subject.params, anny_body)
    (d / "folder.glb").mkdir()
    (d / "report_folder.json").mkdir()
    (d / "fit_folder.json").mkdir()
    (d / "existing.glb").write_bytes(b"an earlier result")
    (d / "existing_report.json").write_text('{"earlier": true}')
    (d / "fitted_params.json").write_text('{"earlier": true}')  # what register --out fitted.blend would write
    (d / "demo").mkdir()
    (d / "demo" / "report.json").write_text('{"earlier demo": true}')
    return d


def digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def run_batch(folder: Path, cases: list[dict], name: str) -> dict:
    """Run ``cases`` ({name, argv, timeout}) in one process; returns {name: result}."""
    cases_path, results_path = folder / f".{name}_cases.json", folder / f".{name}_results.json"
    cases_path.write_text(json.dumps(cases))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, str(ROOT / "tests" / "hostile_runner.py"), str(cases_path),
                           str(results_path)], capture_output=True, text=True, errors="replace", env=env, cwd=ROOT,
                          timeout=sum(c["timeout"] for c in cases) + 60)
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    cases_path.unlink()
    results_path.unlink(missing_ok=True)
    for case in cases:  # a case the watchdog ended, and every case after it
        results.setdefault(case["name"], {"code": "hung", "stdout": "", "stderr": proc.stderr[-3000:],
                                          "seconds": None})
    return results


def assert_refused(result: dict, pattern: str) -> None:
    assert result["code"] == 2, result
    lines = [line for line in result["stderr"].splitlines() if line.startswith("shert: error:")]
    assert len(lines) == 1, result["stderr"]
    assert "Traceback" not in result["stderr"], result["stderr"]
    assert "Errno" not in lines[0] and "reshape" not in lines[0], lines[0]
    assert pattern.lower() in lines[0].lower(), lines[0]


# --------------------------------------------------------------------------- refusals

REG = ["register", "{d}/scan.obj", "--out", "{d}/never.blend"]
PARAMS = ["--body-params", "{d}/params.json"]
# (name, argv, expected part of the error line, outputs that must not appear); the hostile files
# (scans, parameters, landmarks, ...) are the corpus of tests/test_hostile_corpus.py
REFUSALS = [
    *[(f"option{flag}={value}", REG + PARAMS + [flag, value], f"argument {flag}: expected", []) for flag, value in [
        ("--query-range", "0"), ("--query-range", "-0.05"), ("--query-range", "nan"), ("--query-range", "abc"),
        ("--query-range", "2"), ("--t-angle", "-1"), ("--t-area", "0.5"), ("--t-edge", "inf"),
        ("--t-connect", "-5"), ("--t-connect", "1.5"), ("--dilate", "-1")]],
    ("out_is_folder", ["register", "{d}/scan.obj", "--out", "{d}/folder.glb"] + PARAMS, "is a folder", []),
    ("out_folder_missing", ["register", "{d}/scan.obj", "--out", "{d}/nope/r.glb"] + PARAMS, "does not exist",
     ["nope"]),
    ("report_folder_missing", REG + PARAMS + ["--report", "{d}/nope/r.json"], "does not exist", ["nope"]),
    ("report_is_folder", REG + PARAMS + ["--report", "{d}/report_folder.json"], "is a folder", []),
    ("report_exists", REG + PARAMS + ["--report", "{d}/existing_report.json"], "--overwrite", []),
    ("report_is_out", REG + PARAMS + ["--report", "{d}/never.blend"], "its own file", []),
    ("out_exists", ["register", "{d}/scan.obj", "--out", "{d}/existing.glb"] + PARAMS, "--overwrite", []),
    ("fitted_params_exist", ["register", "{d}/scan.obj", "--out", "{d}/fitted.blend"], "--overwrite",
     ["fitted.blend"]),
    ("out_suffix", ["register", "{d}/scan.obj", "--out", "{d}/r.txt"] + PARAMS, ".txt", ["r.txt"]),
    ("fit_out_folder", ["fit", "{d}/scan.obj", "--out", "{d}/fit_folder.json"], "is a folder", []),
    ("demo_exists", ["demo", "--out", "{d}/demo", "--scan-triangles", "1000", "--no-fit"], "--overwrite",
     ["demo/result.blend"]),
    ("demo_out_file", ["demo", "--out", "{d}/scan.obj"], "is a file", []),
    ("demo_scan_triangles", ["demo", "--out", "{d}/demo2", "--scan-triangles", "0"], "--scan-triangles", ["demo2"]),
    ("missing_argument", ["register"], "required", []),
    ("unknown_option", REG + PARAMS + ["--frobnicate"], "unrecognized arguments", []),
]


@pytest.fixture(scope="module")
def refusals(inputs):
    before = digest(inputs)
    cases = [{"name": name, "argv": [a.format(d=inputs) for a in argv], "timeout": REFUSAL_TIMEOUT_S}
             for name, argv, _, _ in REFUSALS]
    results = run_batch(inputs, cases, "refusals")
    return results, before, digest(inputs)


@pytest.mark.parametrize("name,pattern,outputs", [(n, p, o) for n, _, p, o in REFUSALS], ids=[r[0] for r in REFUSALS])
def test_hostile_input_is_refused_cleanly(refusals, inputs, name, pattern, outputs):
    results, _, _ = refusals
    assert_refused(results[name], pattern)
    started = [w for w in ("finding landmarks", "trying start poses", "casting rays") if w in results[name]["stderr"]]
    assert not started, (started, results[name])  # refused before the work, not after it
    for rel in ["never.blend", *outputs]:
        assert not (inputs / rel).exists(), rel


def test_refusals_change_no_existing_file(refusals):
    _, before, after = refusals
    assert after == before  # nothing written, nothing replaced, nothing left behind


# --------------------------------------------------------------------------- repaired or worked

REPAIRABLE = ("duplicate", "degenerate", "flip")  # the scan is still usable
FATAL = ("nan", "offset", "spike")  # it must be refused


def corrupt(rng: np.random.Generator, v: np.ndarray, f: np.ndarray, kinds) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """A scan corrupted by ``kinds`` (of ``REPAIRABLE`` and ``FATAL``: NaN rows, duplicated and degenerate
    faces, a flipped half or random tenth of the faces, a huge offset of the whole scan or
    of a few vertices), at random places."""
    v, f, what = v.copy(), f.copy(), []
    for kind in kinds:
        if kind == "nan":
            v[rng.choice(len(v), 3, replace=False)] = np.nan
        elif kind == "duplicate":
            f = np.concatenate([f, f[rng.choice(len(f), len(f) // 20)]])
        elif kind == "degenerate":
            bad = f[rng.choice(len(f), len(f) // 50)]
            bad[:, 1] = bad[:, 0]
            f = np.concatenate([f, bad])
        elif kind == "flip":
            axis = v[f].mean(axis=1)[:, int(rng.integers(3))]
            sel = axis < np.nanmedian(axis) if rng.random() < 0.5 else rng.random(len(f)) < 0.1
            f[sel] = f[sel][:, ::-1]
        elif kind == "offset":
            v += rng.uniform(-1e3, 1e3, 3)
        else:
            v[rng.choice(len(v), 2, replace=False)] *= 1e4
        what.append(str(kind))
    return v, f, what




@pytest.fixture(scope="module")
def worked(inputs, subject):
    """Runs that must succeed (reversed windings) next to random corruptions."""
    v, f = subject.scan.vertices, subject.scan.faces
    write_obj(inputs / "reversed.obj", v, f[:, ::-1])
    half = f.copy()
    left = v[f].mean(axis=1)[:, 0] < 0.0
    half[left] = half[left][:, ::-1]
    write_obj(inputs / "half_reversed.obj", v, half)
    kinds = {}
    rng = np.random.default_rng(2026)
    mixes = [rng.choice(REPAIRABLE, 2, replace=False) for _ in range(2)] + \
        [(a, b) for a, b in zip(rng.permutation(FATAL), rng.permutation(REPAIRABLE))]
    for k, mix in enumerate(mixes):
        cv, cf, kinds[f"corrupt{k}"] = corrupt(rng, v, f, mix)
        write_obj(inputs / f"corrupt{k}.obj", cv, cf)
    names = ["reversed", "half_reversed"] + list(kinds)
    cases = [{"name": n, "argv": ["register", str(inputs / f"{n}.obj"), "--out", str(inputs / f"{n}_out.blend"),
                                  "--body-params", str(inputs / "params.json"), "--report",
                                  str(inputs / f"{n}_report.json")], "timeout": WORK_TIMEOUT_S} for n in names]
    return run_batch(inputs, cases, "worked"), kinds


def outcome(inputs: Path, name: str, result: dict) -> dict | None:
    """The report of a successful run (None after a clean refusal); asserts one or the other."""
    assert result["code"] in (0, 2), result
    assert "Traceback" not in result["stderr"], result["stderr"]
    out, report = inputs / f"{name}_out.blend", inputs / f"{name}_report.json"
    if result["code"] == 2:
        assert_refused(result, "")
        assert not out.exists() and not report.exists()
        return None
    assert out.exists() and report.exists()
    return json.loads(report.read_text())


@pytest.fixture(scope="module")
def baseline(inputs, tmp_path_factory) -> dict:
    """The good scan registered with ``--report -``: stdout must be the JSON report alone
    (Blender's own lines go to stderr)."""
    out = tmp_path_factory.mktemp("baseline") / "r.glb"
    proc = subprocess.run([sys.executable, "-m", "shert_addon", "register", str(inputs / "scan.obj"), "--out",
                           str(out), "--body-params", str(inputs / "params.json"), "--report", "-"],
                          capture_output=True, text=True, timeout=WORK_TIMEOUT_S, cwd=ROOT,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 0, proc.stderr
    # Blender's own line (its OBJ importer's) on stderr; the .glb is our writer's (no Blender output)
    assert "OBJ import" in proc.stderr and out.exists() and not (out.parent / "-").exists()
    return json.loads(proc.stdout)


@pytest.mark.slow
def test_report_dash_prints_the_json_alone(baseline):
    assert baseline["scan_repairs"] == []
    assert baseline["metrics"]["chamfer_cm_outside_holes"] < 0.5


@pytest.mark.slow
@pytest.mark.parametrize("name", ["reversed", "half_reversed"])
def test_inside_out_scans_are_repaired_and_said(worked, inputs, baseline, name):
    results, _ = worked
    r = outcome(inputs, name, results[name])
    assert r is not None, results[name]
    assert any("reversed the winding" in note for note in r["scan_repairs"]), r["scan_repairs"]
    assert "reversed the winding" in results[name]["stderr"]
    assert r["metrics"]["hole_fraction"] < baseline["metrics"]["hole_fraction"] + 0.01
    assert r["metrics"]["chamfer_cm_outside_holes"] < 0.5


@pytest.mark.slow
def test_random_corruptions_end_clearly(worked, inputs):
    results, kinds = worked
    outcomes = {}
    for name, what in kinds.items():
        r = outcome(inputs, name, results[name])
        if set(what) & set(FATAL):
            assert r is None, (what, r)
        if "nan" in what:
            assert "NaN" in results[name]["stderr"], (what, results[name])
        if r is not None:
            assert r["metrics"]["hole_fraction"] < 0.3 and r["metrics"]["chamfer_cm_outside_holes"] < 1.0, (what, r)
        outcomes[name] = (what, "refused" if r is None else "registered")
    assert {o for _, o in outcomes.values()} == {"refused", "registered"}, outcomes  # both kinds of outcome seen


# --------------------------------------------------------------------------- units behind the boundary

def test_rays_with_non_finite_origins_miss_instead_of_hanging():
    code = ("import numpy as np; from shert_addon.core.registration.targets import MeshTarget; "
            "t = MeshTarget(np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1.0]]), np.array([[0, 1, 2]])); "
            "o = np.array([[0.2, 0.2, 0], [np.nan, 0, 0], [0.2, np.inf, 0], [0.2, 0.2, 0]]); "
            "d = np.tile([0, 0, 1.0], (4, 1)); "
            "r = t.cast(o, d, max_dist=np.array([5, 5, 5, np.nan])); print(r[0].tolist(), r[1].tolist())")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split("]")[1].strip() == "[0, -1, -1, -1", proc.stdout


def test_winding_is_made_consistent_and_outward(subject):
    from shert_addon.core.inputs.scan_checks import orient_faces

    v, f = subject.scan.vertices, subject.scan.faces
    rng = np.random.default_rng(1)
    left = v[f].mean(axis=1)[:, 0] < 0.0
    for sel in (np.ones(len(f), bool), left, rng.random(len(f)) < 0.05):
        bad = f.copy()
        bad[sel] = bad[sel][:, ::-1]
        fixed, flipped, oriented, notes = orient_faces(v, bad)
        assert oriented and np.mean((fixed == f).all(axis=1)) > 0.999 and flipped.sum() >= 0.99 * sel.sum()
        assert notes and "reversed the winding" in notes[0]
    same, flipped, oriented, notes = orient_faces(v, f)
    assert (same == f).all() and not flipped.any() and oriented and notes == []
    # a tenth of the faces doubled: non-manifold edges everywhere, so the winding is not trusted
    _, _, oriented, notes = orient_faces(v, np.concatenate([f, f[rng.choice(len(f), len(f) // 10)]]))
    assert not oriented and "unoriented" in notes[-1]


def test_non_finite_parameters_are_refused_by_the_registrar(anny_subtemplate, anny_body, subject):
    from shert_addon.core.body import Pose
    from shert_addon.core.inputs.params import BodyParams
    from shert_addon.core.registration.pipeline import Registrar, RegistrationError
    from shert_addon.core.registration.targets import MeshTarget

    p = subject.params
    bad = BodyParams("anny", p.shape, Pose(p.pose.rotations, np.array([np.nan, 0.0, 0.0])))
    with pytest.raises(RegistrationError, match="translation"):
        Registrar(anny_subtemplate).register(MeshTarget(subject.scan.vertices, subject.scan.faces), bad)


def test_absurd_shape_values_are_clamped_and_said(tmp_path, anny_body, subject):
    from shert_addon.core.inputs.params import load_body_params

    save_body_params(tmp_path / "p.json", subject.params, anny_body)
    data = json.loads((tmp_path / "p.json").read_text())
    data["shape"]["height"] = 50
    (tmp_path / "p.json").write_text(json.dumps(data))
    params = load_body_params(tmp_path / "p.json", anny_body)
    assert params.shape[anny_body.shape_names.index("height")] == 1.0
    assert params.notes == ["shape height=50 is outside [0, 1]: clamped to 1"]


def test_unwritable_folder_is_noticed_before_the_work(tmp_path, monkeypatch):
    import tempfile

    from shert_addon.services.errors import UsageError
    from shert_addon.services.files import check_output_file

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)  # what a read-only folder does (even to root)
    with pytest.raises(UsageError, match="cannot write into .*: Permission denied$"):
        check_output_file(tmp_path / "r.glb", overwrite=False)


def test_outputs_are_written_all_or_none(tmp_path):
    from shert_addon.services.files import write_all

    def fail(path):
        raise ValueError("the exporter failed")

    params = tmp_path / "r_params.json"
    with pytest.raises(ValueError, match="exporter failed"):
        write_all((tmp_path / "r.glb", fail), [(params, lambda p: p.write_text("{}"))])
    assert list(tmp_path.iterdir()) == []  # the fitted parameters are not left behind either
    write_all((tmp_path / "r.glb", lambda p: p.write_text("glb")), [(params, lambda p: p.write_text("{}"))])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.glb", "r_params.json"]


def test_an_unexpected_failure_is_still_one_line(monkeypatch, capsys):
    from shert_addon import cli

    def boom(args):
        raise KeyError("something nobody validated")

    monkeypatch.setattr(cli, "_dispatch", boom)
    assert cli.run(["walkthrough"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["shert: error: internal error: KeyError: 'something nobody validated' (please report)"]


@pytest.mark.parametrize("cut,missing", [("knees", "the feet / lower legs are"), ("hips", "the legs are")])
def test_partial_scan_warning_names_what_is_missing(anny_body, subject, cut, missing):
    """A scan of the fitted body itself, cut below the knees or at the hips (taller than a
    partial upper-body scan): the warning says which part of the legs is missing."""
    from types import SimpleNamespace

    from shert_addon.core.fitting.quality import assess
    from shert_addon.core.metrics.measures import sample_surface

    p = subject.params
    posed = anny_body.pose(p.shape, p.pose).vertices
    points, _ = sample_surface(posed, anny_body.faces, 30_000, 0)
    hips = np.mean([anny_body.pose(p.shape, p.pose).joints[anny_body.bone_index(b)] for b in anny_body.hip_bones],
                   axis=0)[2]
    floor = posed[:, 2].min()
    z_cut = floor + 0.3 * (hips - floor) if cut == "knees" else hips + 0.02
    from scipy.spatial import cKDTree

    kept = points[points[:, 2] > z_cut]
    scan = SimpleNamespace(points=kept, partial=False, point_tree=cKDTree(kept), garment=None)
    start = SimpleNamespace(rotation=lambda: np.eye(3), energy=1.0)
    _, warnings, _ = assess(anny_body, p, scan, start, [start])
    assert f"partial scan: {missing} missing" in warnings, warnings
