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
    with local_cluster(tmp_path_factory.mktemp("ray_logs"), workers=1, cpus=1, memory_gb=3.0, env=env) as address:
        yield address


@pytest.mark.slow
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
