"""``shert batch --ray``: a local Ray cluster (a head node and one worker node, 127.0.0.1,
1 CPU each) started and torn down by the test; 6 small scans: 5 on the shared path (one
broken, one fitted), then one through Ray's object store."""
import csv
import json
import os

import pytest

from shert_addon.devkit.ray_local import local_cluster
from test_batch import ROOT, batch_scans, shert  # noqa: F401 - the fixture is shared

pytest.importorskip("ray")


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with local_cluster(tmp_path_factory.mktemp("ray_logs"), workers=1, cpus=1, memory_gb=3.0, env=env) as cluster:
        yield cluster


@pytest.mark.slow
def test_batch_on_a_local_ray_cluster(ray_cluster, batch_scans, tmp_path):
    d = batch_scans
    rows = ["scan,params,fit,keypoints,id"] + [f"{d}/p{3 + i % 2}.obj,{d}/p{3 + i % 2}.json,none,,s{i}"
                                              for i in range(3)]
    rows += [f"{d}/p4.obj,,auto,none,fitted", f"{d}/broken.obj,{d}/p3.json,none,,broken"]
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    proc = shert("batch", tmp_path / "m.csv", "--out", out, "--ray", ray_cluster.address, "--ray-cpus", "1",
                 "--ray-memory-gb", "1.5", "--texture", "64", "--format", "obj")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    assert result["runner"] == "ray" and result["ok"] == 4 and result["failed"] == 1, result
    assert result["ray_cluster"]["CPU"] == 2.0
    assert "nan" in result["failures"]["broken"].lower()
    reports = {n: json.loads((out / n / "report.json").read_text()) for n in ("s0", "s1", "s2", "fitted")}
    assert len({r["batch"]["worker"].split("-")[1] for r in reports.values()}) == 2  # both nodes worked
    assert all(r["metrics"]["chamfer_cm_outside_holes"] < 0.5 for r in reports.values())
    assert reports["fitted"]["fit"]["score"] < 1.5 and (out / "fitted" / "result_params.json").exists()
    rows = {r["id"]: r for r in csv.DictReader((out / "summary.csv").open())}
    assert rows["fitted"]["fit_score"] and rows["broken"]["status"] == "failed"
    # the same scan through the object store, into another folder (no shared path needed)
    (tmp_path / "one.jsonl").write_text(json.dumps({"scan": f"{d}/p3.obj", "params": f"{d}/p3.json",
                                                    "fit": "none", "id": "via_store"}) + "\n")
    proc = shert("batch", tmp_path / "one.jsonl", "--out", tmp_path / "store", "--ray", ray_cluster.address,
                 "--ray-transfer", "object-store", "--texture", "64", "--format", "obj")
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads((tmp_path / "store" / "via_store" / "report.json").read_text())
    assert r["batch"]["key"] == reports["s0"]["batch"]["key"]  # same inputs, same key
    assert r["batch"]["inputs"]["scan"]["path"] == f"{d}/p3.obj" and (tmp_path / "store" / "via_store" / "result.obj").exists()


@pytest.mark.slow
def test_ray_retries_a_task_whose_worker_died(ray_cluster, batch_scans, tmp_path):
    """The worker process running the task is killed (as by the OOM killer): Ray runs the task
    again (--retries 1) and the scan is registered."""
    import signal
    import subprocess
    import threading
    import time

    d = batch_scans
    (tmp_path / "m.csv").write_text(f"scan,params,fit\n{d}/p3.obj,{d}/p3.json,none\n")
    killed, seen = [], set()

    def kill_running_task():
        deadline = time.time() + 120
        while not killed and time.time() < deadline:
            ps = subprocess.run(["ps", "-eo", "pid=,args="], capture_output=True, text=True).stdout
            ours = ray_cluster.processes()
            for line in ps.splitlines():
                pid, _, args = line.strip().partition(" ")
                if args.startswith("ray::"):
                    seen.add(args[:40])
                if args.startswith("ray::ray_task_path") and int(pid) in ours:
                    time.sleep(1.0)  # inside the scan
                    os.kill(int(pid), signal.SIGKILL)
                    killed.append(int(pid))
                    break
            time.sleep(0.1)

    killer = threading.Thread(target=kill_running_task, daemon=True)
    killer.start()
    proc = shert("batch", tmp_path / "m.csv", "--out", tmp_path / "out", "--ray", ray_cluster.address,
                 "--retries", "1", "--texture", "64", "--format", "obj")
    killer.join(5)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert killed, f"no running task was found to kill among {sorted(seen)}"
    result = json.loads(proc.stdout)
    assert result["ok"] == 1 and result["failed"] == 0, result
    report = json.loads((tmp_path / "out" / "p3" / "report.json").read_text())
    assert str(killed[0]) not in report["batch"]["worker"]  # finished by another worker process
