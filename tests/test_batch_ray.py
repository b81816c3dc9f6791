"""``shert batch --ray``: a local Ray cluster (a head node and one worker node, 127.0.0.1,
1 CPU each) started and torn down by the test; 6 small scans: 5 on the shared path (one
broken, one fitted), then one through Ray's object store."""
import csv
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from test_batch import ROOT, batch_scans, shert  # noqa: F401 - the fixture is shared

pytest.importorskip("ray")
RAY = str(Path(sys.executable).with_name("ray"))


def free_ports(n: int) -> list[int]:
    socks = []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def start_node(args: list[str], log: Path, env: dict) -> subprocess.Popen:
    """``ray start ... --block`` in its own session: every Ray process it starts stays in its
    process group, which the teardown ends."""
    return subprocess.Popen([RAY, "start", "--block", "--node-ip-address", "127.0.0.1", "--num-cpus", "1",
                             "--memory", str(3 * 2**30), "--object-store-memory", str(200 * 2**20),
                             "--disable-usage-stats", *args], env=env, start_new_session=True,
                            stdout=log.open("w"), stderr=subprocess.STDOUT)


def stop_node(proc: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGTERM, 3), (signal.SIGKILL, 5)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(wait)
            time.sleep(0.5)
        except subprocess.TimeoutExpired:
            pass


def wait_started(proc: subprocess.Popen, log: Path, deadline: float) -> None:
    """Until ``ray start`` says the node runs (cheaper than polling ``ray status``)."""
    while "Ray runtime started" not in log.read_text():
        assert proc.poll() is None and time.time() < deadline, log.read_text()[-2000:]
        time.sleep(0.2)


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    logs = tmp_path_factory.mktemp("ray_logs")
    temp = tempfile.mkdtemp(prefix="shr", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    gcs, *p = free_ports(16)
    address = f"127.0.0.1:{gcs}"
    nodes = []
    try:
        nodes.append(start_node(["--head", "--port", str(gcs), "--include-dashboard=false", "--temp-dir", temp,
                                 "--node-manager-port", str(p[0]), "--object-manager-port", str(p[1]),
                                 "--runtime-env-agent-port", str(p[2]), "--dashboard-agent-listen-port", str(p[3]),
                                 "--dashboard-agent-grpc-port", str(p[4]), "--metrics-export-port", str(p[5]),
                                 "--min-worker-port", str(20000), "--max-worker-port", str(20100)],
                                logs / "head.log", env))
        deadline = time.time() + 90
        wait_started(nodes[0], logs / "head.log", deadline)
        nodes.append(start_node(["--address", address, "--node-manager-port", str(p[6]),
                                 "--object-manager-port", str(p[7]), "--runtime-env-agent-port", str(p[8]),
                                 "--dashboard-agent-listen-port", str(p[9]), "--dashboard-agent-grpc-port", str(p[10]),
                                 "--metrics-export-port", str(p[11]), "--min-worker-port", str(20101),
                                 "--max-worker-port", str(20200)], logs / "worker.log", env))
        wait_started(nodes[1], logs / "worker.log", deadline)
        yield address
    finally:
        for proc in reversed(nodes):
            stop_node(proc)
        subprocess.run(["rm", "-rf", temp])


def test_batch_on_a_local_ray_cluster(ray_cluster, batch_scans, tmp_path):
    d = batch_scans
    rows = ["scan,params,fit,keypoints,id"] + [f"{d}/p{3 + i % 2}.obj,{d}/p{3 + i % 2}.json,none,,s{i}"
                                              for i in range(3)]
    rows += [f"{d}/p4.obj,,auto,none,fitted", f"{d}/broken.obj,{d}/p3.json,none,,broken"]
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    proc = shert("batch", tmp_path / "m.csv", "--out", out, "--ray", ray_cluster, "--ray-cpus", "1",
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
    proc = shert("batch", tmp_path / "one.jsonl", "--out", tmp_path / "store", "--ray", ray_cluster,
                 "--ray-transfer", "object-store", "--texture", "64", "--format", "obj")
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads((tmp_path / "store" / "via_store" / "report.json").read_text())
    assert r["batch"]["key"] == reports["s0"]["batch"]["key"]  # same inputs, same key
    assert r["batch"]["inputs"]["scan"]["path"] == f"{d}/p3.obj" and (tmp_path / "store" / "via_store" / "result.obj").exists()
