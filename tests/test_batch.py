"""``shert batch``: the manifest, the resume key, the summary (in-process, fast), and one
run as a user makes it: interrupted with Ctrl+C, rerun on 2 worker processes, a broken
scan recorded while the others go on."""
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from shert_addon.core.inputs.params import save_body_params
from shert_addon.devkit.subjects import make_subject
from shert_addon.services.batch import manifest as mf
from shert_addon.services.batch import summary, task
from shert_addon.services.batch.progress import ProgressBar
from shert_addon.services.errors import UsageError

ROOT = Path(__file__).resolve().parents[1]


def write_obj(path, vertices, faces):
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices] + [f"f {a} {b} {c}" for a, b, c in faces + 1]
    Path(path).write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="session")
def batch_scans(tmp_path_factory, anny_body):
    """Small scans of two subjects with their true parameters, and a broken scan (NaN)."""
    d = tmp_path_factory.mktemp("batch_scans")
    for seed in (3, 4):
        s = make_subject(anny_body, seed=seed, scan_triangles=15_000)
        write_obj(d / f"p{seed}.obj", s.scan.vertices, s.scan.faces)
        save_body_params(d / f"p{seed}.json", s.params, anny_body)
    text = (d / "p3.obj").read_text().splitlines()
    text[5] = "v nan 0.1 0.2"
    (d / "broken.obj").write_text("\n".join(text) + "\n")
    return d


def test_manifest_csv_and_jsonl(tmp_path):
    (tmp_path / "scans").mkdir()
    (tmp_path / "m.csv").write_text("scan,params,units,t_angle,no_replace,id\n"
                                    "scans/a.obj,scans/a.json,cm,1.5,yes,\n"
                                    "scans/a.obj,,,,,\n"
                                    "other/a.ply,,,,,custom\n")
    items = mf.read_manifest(tmp_path / "m.csv", {"format": "obj", "units": "mm"})
    assert [i.id for i in items] == ["a", "a-3", "custom"]
    a = items[0]
    assert a.scan == str(tmp_path / "scans" / "a.obj") and a.params == str(tmp_path / "scans" / "a.json")
    assert a.options == {"units": "cm", "t_angle": 1.5, "replace": []}  # no_replace: the older replace=none
    assert items[1].options == {"units": "mm"} and a.format == "obj"
    (tmp_path / "m.jsonl").write_text('{"scan": "x.glb", "t_connect": 10, "fit": "none"}\n\n'
                                      '{"scan": "y.glb", "body": "smplx"}\n')
    j = mf.read_manifest(tmp_path / "m.jsonl")
    assert [(i.id, i.body, i.options) for i in j] == [("x", "anny", {"t_connect": 10, "fit": "none"}),
                                                     ("y", "smplx", {"body": "smplx"})]


@pytest.mark.parametrize("text,pattern", [
    ("path_to_scan\nx.obj\n", "unknown column 'path_to_scan'"),
    ("scan,t_angle\nx.obj,9\n", "line 2: t_angle: expected a number > 0 and <= 3.14159"),
    ("scan,units\nx.obj,inch\n", "units: expected one of auto, m, cm, mm"),
    ("scan,dilate\nx.obj,1.5\n", "dilate: expected an integer"),
    ("scan,id\nx.obj,a\ny.obj,a\n", "id 'a' is used on line 2 too"),
    ("scan,id\nx.obj,../up\n", "id '../up'"),
    ("scan,params\n,p.json\n", "line 2: no scan path"),
    ("scan\n", "no rows"),
    ("scan,facing\nx.obj,sideways\n", "line 2: facing: expected one of auto"),
    ("scan,params,facing\nx.obj,p.json,-Y\n", "facing is a fitting option"),
])
def test_manifest_errors_name_the_line_and_column(tmp_path, text, pattern):
    (tmp_path / "m.csv").write_text(text)
    with pytest.raises(UsageError, match=pattern.replace("(", r"\(").replace(".", r"\.")):
        mf.read_manifest(tmp_path / "m.csv")


def test_a_repeated_row_is_refused_but_other_options_are_another_scan(tmp_path):
    (tmp_path / "m.csv").write_text("scan,units\na.obj,m\na.obj,cm\n")
    assert [i.id for i in mf.read_manifest(tmp_path / "m.csv")] == ["a", "a-3"]
    (tmp_path / "m.csv").write_text("scan,units\na.obj,m\nb.obj,\na.obj,m\n")
    with pytest.raises(UsageError, match="line 4: repeats line 2"):
        mf.read_manifest(tmp_path / "m.csv")


def test_a_crashed_scan_is_recorded_and_not_crashed_again(tmp_path, monkeypatch):
    """The pool gives up on a scan whose worker died on every try: the scan gets a failed.json
    with its input key, and the next run skips it (``--retry-failed`` tries again)."""
    from shert_addon.services.batch import run as batch_run

    (tmp_path / "a.obj").write_text("v 0 0 0\n")
    (tmp_path / "m.csv").write_text("scan\na.obj\n")
    started = []

    def crash(jobs, out_root, workers, done, log_dir, retries=1, say=None):
        started.extend(j["item"]["id"] for j in jobs)
        for n, job in enumerate(jobs):
            done(n, {"id": job["item"]["id"], "status": "failed", "scan": job["item"]["scan"], "crashed": True,
                     "error": "worker process died (exit code -11) (after 2 tries)"})

    monkeypatch.setattr(batch_run, "run_local", crash)
    first = batch_run.run_batch(tmp_path / "m.csv", tmp_path / "out")
    failed = json.loads((tmp_path / "out" / "a" / "failed.json").read_text())
    assert first["failed"] == 1 and failed["crashed"] and failed["key"] and "died" in failed["error"]
    again = batch_run.run_batch(tmp_path / "m.csv", tmp_path / "out")
    assert started == ["a"] and again["failed"] == 1 and again["skipped"] == 0  # not crashed again
    batch_run.run_batch(tmp_path / "m.csv", tmp_path / "out", retry_failed=True)
    assert started == ["a", "a"]


def test_force_never_deletes_before_it_has_the_new_result(tmp_path, monkeypatch):
    """``--force`` with a run that is stopped or fails: the earlier outputs stay."""
    from shert_addon.services.batch import run as batch_run

    (tmp_path / "a.obj").write_text("v 0 0 0\n")
    (tmp_path / "m.csv").write_text("scan\na.obj\n")
    folder = tmp_path / "out" / "a"
    folder.mkdir(parents=True)
    for name in ("result.glb", "report.json", "result_params.json"):
        (folder / name).write_text(f"earlier {name}")

    def stopped(jobs, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(batch_run, "run_local", stopped)
    with pytest.raises(UsageError, match="interrupted"):
        batch_run.run_batch(tmp_path / "m.csv", tmp_path / "out", force=True)
    assert all((folder / n).read_text() == f"earlier {n}" for n in ("result.glb", "report.json", "result_params.json"))


def test_bad_jsonl_and_missing_manifest(tmp_path):
    (tmp_path / "m.jsonl").write_text('{"scan": "a.obj"}\n{"scan": \n')
    with pytest.raises(UsageError, match="line 2: not valid JSON"):
        mf.read_manifest(tmp_path / "m.jsonl")
    with pytest.raises(UsageError, match="does not exist"):
        mf.read_manifest(tmp_path / "none.csv")


def test_resume_key_follows_contents_and_settings(tmp_path):
    scan = tmp_path / "a.obj"
    scan.write_text("v 0 0 0\n")
    item = mf.BatchItem(id="a", scan=str(scan))
    key, digests = task.item_inputs(item, tmp_path / "out")
    assert key and digests["scan"]["sha256"]
    moved = tmp_path / "b.obj"
    moved.write_text("v 0 0 0\n")
    assert task.item_inputs(mf.BatchItem(id="b", scan=str(moved)), tmp_path)[0] == key  # same content
    assert task.item_inputs(mf.BatchItem(id="a", scan=str(scan), options={"t_angle": 1.0}), tmp_path)[0] != key
    assert task.item_inputs(mf.BatchItem(id="a", scan=str(scan), options={"texture": 512}), tmp_path)[0] != key
    # a report with this key marks the scan done; edited contents (same size) do not match it any more
    folder = tmp_path / "out" / "a"
    folder.mkdir(parents=True)
    task.write_atomic(folder / "report.json", json.dumps({"batch": {"id": "a", "key": key, "inputs": digests},
                                                         "metrics": {"p2s_cm": 0.2}}))
    assert task.done_record(folder, task.item_inputs(item, folder)[0])["status"] == "skipped"
    scan.write_text("v 0 0 1\n")
    assert task.done_record(folder, task.item_inputs(item, folder)[0]) is None
    assert task.item_inputs(mf.BatchItem(id="m", scan=str(tmp_path / "missing.obj")), tmp_path)[0] is None
    assert not list(folder.glob(".*tmp*"))


def test_summary_csv_and_png(tmp_path):
    records = [{"id": f"s{i}", "status": "ok", "scan_to_result_cm": 0.1 * i, "hole_fraction": 0.05,
                "seconds": 3.0 + i, "fit_score": 0.5 if i % 2 else None} for i in range(5)]
    records.append({"id": "bad", "status": "failed", "error": "scan x.obj line 6: NaN coordinates"})
    summary.write_csv(tmp_path / "s.csv", records)
    rows = list(csv.DictReader((tmp_path / "s.csv").open()))
    assert [r["id"] for r in rows][:3] == ["bad", "s4", "s3"] and rows[0]["error"].startswith("scan x.obj")
    assert [r["id"] for r in summary.worst(records, 2)] == ["s4", "s3"]
    assert summary.write_png(tmp_path / "s.png", records, "t") is None
    assert (tmp_path / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_progress_bar_gives_an_eta():
    class Out(list):
        write = list.append

        def flush(self):
            pass

    out = Out()
    bar = ProgressBar(4, 1, out)
    bar.update({"status": "ok"})
    bar.update({"status": "failed", "id": "x", "error": "boom"})
    text = "".join(out)
    assert "3/4 (ok 1, failed 1, skipped 1)" in text and "ETA 0:00:0" in text and "x: failed: boom" in text


def test_ray_missing_is_one_clear_line(monkeypatch):
    from shert_addon.services.batch import ray_runner

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(UsageError, match="requirements-batch.txt"):
        ray_runner.import_ray()


def shert(*args, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "shert_addon", *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=400, **kw)


def one_error_line(proc) -> str:
    lines = [l for l in proc.stderr.splitlines() if l.startswith("shert: error:")]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def test_batch_cli_errors_write_nothing(tmp_path):
    (tmp_path / "m.csv").write_text("scan,t_area\nx.obj,0.5\n")
    proc = shert("batch", tmp_path / "m.csv", "--out", tmp_path / "out")
    assert proc.returncode == 2 and "t_area" in one_error_line(proc)
    proc = shert("batch", tmp_path / "m.csv", "--out", tmp_path / "out", "--ray", "auto", "--workers", "2")
    assert proc.returncode == 2 and "not both" in one_error_line(proc)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_batch_interrupt_resume_and_a_broken_scan(batch_scans, tmp_path):
    d = batch_scans
    rows = ["scan,params,id", f"{d}/p3.obj,{d}/p3.json,first", f"{d}/p4.obj,{d}/p4.json,second",
            f"{d}/broken.obj,{d}/p3.json,broken"]
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    args = ["batch", tmp_path / "m.csv", "--out", out, "--fit", "none", "--texture", "64", "--format", "obj"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    # 1. one worker; Ctrl+C once the first scan is done: the running scan finishes, the rest waits
    # Ctrl+C as at a terminal: a test run started in the background (``cmd &`` in a script)
    # ignores SIGINT, and a child would inherit that (Python then installs no handler)
    proc = subprocess.Popen([sys.executable, "-m", "shert_addon", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + 240
        while not (out / "first" / "report.json").exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.1)
        running_when_signalled = proc.poll() is None
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert running_when_signalled, f"the batch ended before the first scan's report was seen: {err}"
    assert proc.returncode == 2, err
    assert "interrupted" in one_error_line(subprocess.CompletedProcess([], 2, "", err))
    first = json.loads((out / "first" / "report.json").read_text())
    assert first["batch"]["key"] and first["metrics"]["p2s_cm"] < 1.0
    assert not (out / "broken" / "failed.json").exists()  # never started
    assert not list(out.rglob(".*.tmp*"))  # nothing half-written
    assert (out / "summary.csv").exists()
    mtime = (out / "first" / "result.obj").stat().st_mtime_ns
    # 2. rerun on two workers: the finished scan is skipped, the broken one recorded, the rest done
    proc = shert(*args, "--workers", "2")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["scans"] == 3 and result["failed"] == 1 and result["ok"] + result["skipped"] == 2
    assert result["skipped"] >= 1 and (out / "first" / "result.obj").stat().st_mtime_ns == mtime
    assert "nan" in result["failures"]["broken"].lower() and "line 6" in result["failures"]["broken"]
    assert json.loads((out / "broken" / "failed.json").read_text())["error"] == result["failures"]["broken"]
    r = json.loads((out / "second" / "report.json").read_text())
    assert r["metrics"]["chamfer_cm_outside_holes"] < 0.5 and (out / "second" / "result.obj").exists()
    assert r["batch"]["worker_peak_rss_mb"] > 100
    rows = {r["id"]: r for r in csv.DictReader((out / "summary.csv").open())}
    assert set(rows) == {"first", "broken", "second"} and rows["broken"]["status"] == "failed"
    assert rows["second"]["preview"] == "second/preview.png" and not rows["broken"]["preview"]
    assert (out / "second" / "preview.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "summary.png").read_bytes()[:4] == b"\x89PNG"
    # 3. nothing changed: nothing runs (the broken scan fails the same way: not retried)
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and "logs" not in p.parts
              and not p.name.startswith("summary")}
    again = shert(*args, "--workers", "2")
    summary3 = json.loads(again.stdout)
    assert summary3["skipped"] == 2 and summary3["failed"] == 1
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # no scan's file was touched: nothing ran


@pytest.mark.slow
def test_force_replaces_outputs_only_with_new_ones(batch_scans, tmp_path):
    """``--force`` remakes a scan: the new result replaces the old one (an earlier format's file
    goes once the new one is written); a forced run that fails keeps the earlier result."""
    d = batch_scans
    out = tmp_path / "out"
    (tmp_path / "m.csv").write_text(f"scan,params,id\n{d}/p3.obj,{d}/p3.json,a\n")
    base = ["batch", tmp_path / "m.csv", "--out", out, "--fit", "none", "--texture", "64"]
    assert shert(*base, "--format", "obj").returncode == 0
    assert (out / "a" / "result.obj").exists() and (out / "a" / "result.mtl").exists()
    proc = shert(*base, "--format", "glb", "--force")
    assert proc.returncode == 0, proc.stderr
    assert (out / "a" / "result.glb").exists() and not (out / "a" / "result.obj").exists()
    assert not (out / "a" / "result.mtl").exists()
    kept = {p.name: p.read_bytes() for p in (out / "a").iterdir() if p.is_file()}
    (tmp_path / "m.csv").write_text(f"scan,params,id\n{d}/broken.obj,{d}/p3.json,a\n")
    proc = shert(*base, "--format", "glb", "--force")
    assert proc.returncode == 0 and json.loads(proc.stdout)["failed"] == 1, proc.stderr
    now = {p.name: p.read_bytes() for p in (out / "a").iterdir() if p.is_file()}
    assert {k: v for k, v in now.items() if k != "failed.json"} == kept and "failed.json" in now


def test_a_worker_that_dies_is_replaced_and_its_scan_recorded(tmp_path, batch_scans):
    """A worker killed mid-scan (as by the OOM killer): its scan is retried up to --retries,
    then recorded as failed; the pool goes on with a new worker."""
    import multiprocessing
    import threading

    from shert_addon.services.batch.pool import run_local

    d = batch_scans
    item = mf.BatchItem(id="a", scan=str(d / "p3.obj"), params=str(d / "p3.json"), options={"fit": "none", "texture": 64},
                        format="obj")
    key, digests = task.item_inputs(item, tmp_path / "a")
    jobs = [{"item": item.to_dict(), "key": key, "digests": digests}]
    killed = []

    def kill_workers():  # every worker, as soon as it is up (before it can finish)
        deadline, tried = time.time() + 60, set()
        while time.time() < deadline and len(killed) < 2:
            for child in multiprocessing.active_children():
                if child.pid in tried or child.name in seen_before:
                    continue
                tried.add(child.pid)
                time.sleep(0.5)
                try:
                    os.kill(child.pid, signal.SIGKILL)
                    killed.append(child.pid)
                except ProcessLookupError:  # gone already
                    pass
            time.sleep(0.05)

    seen_before = {c.name for c in multiprocessing.active_children()}  # not ours

    killer = threading.Thread(target=kill_workers, daemon=True)
    killer.start()
    records, said = {}, []
    run_local(jobs, str(tmp_path), 1, lambda i, r: records.setdefault(i, r), tmp_path / "logs", retries=1,
              say=said.append)
    killer.join(5)
    assert len(killed) == 2 and "retrying" in said[0]
    assert records[0]["status"] == "failed" and "worker process died" in records[0]["error"] and records[0]["crashed"]
    assert "after 2 tries" in records[0]["error"] and not (tmp_path / "a" / "report.json").exists()


def test_workers_spawned_after_bpy_was_imported_find_the_bpy_module():
    """``import bpy`` puts Blender's script folders (with a ``bpy`` package of their own) on
    sys.path; a spawned worker inherits sys.path, so they must go, or the worker's own
    ``import bpy`` finds that package instead of the module."""
    import bpy  # noqa: F401 - the parent has bpy loaded, as in the full test run

    from shert_addon.services.batch.pool import without_blender_script_paths

    added = [p for p in sys.path if "scripts" in p and "bpy" in p]
    assert added, "bpy did not add its script folders (the case this guards against)"
    kept = without_blender_script_paths(sys.path)
    assert not any(p in kept for p in added) and all(p in kept for p in sys.path if p not in added)


def test_manifest_format_header_is_optional_and_checked(tmp_path):
    """A manifest may open with its format and version (CSV: a '# shert-manifest 1' line;
    JSONL: {"format": "shert-manifest", "version": 1}); another format or a future version is
    refused with what to do; the line numbers stay the file's."""
    (tmp_path / "m.csv").write_text("# shert-manifest 1\nscan,t_angle\nx.obj,1.5\ny.obj,9\n")
    with pytest.raises(ValueError, match="line 4: t_angle"):
        mf.read_manifest(tmp_path / "m.csv")
    (tmp_path / "m.csv").write_text("# shert-manifest 1\nscan\nx.obj\n")
    assert [i.line for i in mf.read_manifest(tmp_path / "m.csv")] == [3]
    (tmp_path / "m.jsonl").write_text('{"format": "shert-manifest", "version": 1}\n{"scan": "x.obj"}\n')
    assert [i.id for i in mf.read_manifest(tmp_path / "m.jsonl")] == ["x"]
    (tmp_path / "m.jsonl").write_text('{"format": "shert-manifest", "version": 3}\n{"scan": "x.obj"}\n')
    with pytest.raises(ValueError, match="version 3 is newer than this SHERT reads .1.: update SHERT"):
        mf.read_manifest(tmp_path / "m.jsonl")
    (tmp_path / "m.csv").write_text("# other-format 1\nscan\nx.obj\n")
    with pytest.raises(ValueError, match="not a SHERT manifest"):
        mf.read_manifest(tmp_path / "m.csv")


def test_a_report_from_a_newer_shert_is_not_taken_for_done(tmp_path):
    """report.json carries its format and version; one from a future version stops the resume
    with what to do instead of being read as done or overwritten."""
    (tmp_path / "report.json").write_text(json.dumps({"format": "shert-report", "version": 99, "batch": {"key": "k"}}))
    with pytest.raises(ValueError, match="newer SHERT .report version 99"):
        task.done_record(tmp_path, "k")
    (tmp_path / "report.json").write_text(json.dumps({"format": "shert-report", "version": 1, "batch": {"key": "k"}}))
    assert task.done_record(tmp_path, "k")["status"] == "skipped"
