"""Batch throughput: ``python -m shert_addon.devkit.batch_bench [--scans 8] [--triangles 30000]``.

Makes ``--scans`` synthetic scans of the embedded body with their true parameters (no
fitting: the figures are registration throughput), then runs ``shert batch`` on them as a
user would (a subprocess each, results as GLB with 1024 textures, the defaults) with 1 and
2 local workers and on a local Ray cluster (head + one worker node, 1 CPU each, 127.0.0.1),
each into a fresh folder. Prints one JSON line per run: scans per hour (the run's wall
time, worker start-up included), the mean time inside a scan's task, the peak memory of a
worker, and the overhead per scan: (wall time x parallel slots - time inside tasks) / scans,
i.e. what a slot spends outside registration (process start, body model load, scheduling,
transfers)."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from ..core.body import load_body_model
from ..core.inputs.params import save_body_params
from .ray_local import local_cluster
from .subjects import make_subject

ROOT = Path(__file__).resolve().parents[2]


def _write_obj(path: Path, vertices, faces) -> None:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices] + [f"f {a} {b} {c}" for a, b, c in faces + 1]
    path.write_text("\n".join(lines) + "\n")


def make_scans(folder: Path, n: int, triangles: int) -> Path:
    """``n`` scans (``n // 2`` subjects, each twice) and a manifest of them."""
    body = load_body_model("anny")
    rows = ["scan,params,fit,id"]
    for i in range(max(1, n // 2)):
        s = make_subject(body, seed=10 + i, scan_triangles=triangles)
        _write_obj(folder / f"subject{i}.obj", s.scan.vertices, s.scan.faces)
        save_body_params(folder / f"subject{i}.json", s.params, body)
    for k in range(n):
        i = k % max(1, n // 2)
        rows.append(f"subject{i}.obj,subject{i}.json,none,scan{k:03d}")
    (folder / "manifest.csv").write_text("\n".join(rows) + "\n")
    return folder / "manifest.csv"


def run(manifest: Path, out: Path, extra: list[str], slots: int, label: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    load_before = os.getloadavg()[0]
    proc = subprocess.run([sys.executable, "-m", "shert_addon", "batch", str(manifest), "--out", str(out), *extra],
                          capture_output=True, text=True, env=env, cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"{label}: {proc.stderr[-1500:]}")
    s = json.loads(proc.stdout)
    reports = [json.loads(p.read_text()) for p in sorted(out.glob("*/report.json"))]
    inside = [r["batch"]["seconds"] for r in reports]
    n = len(inside)
    return {"run": label, "scans": n, "failed": s["failed"], "wall_s": s["run_seconds"],
            "scans_per_hour": s["scans_per_hour"], "mean_task_s": round(sum(inside) / n, 2),
            "overhead_per_scan_s": round((s["run_seconds"] * slots - sum(inside)) / n, 2),
            "peak_rss_mb_per_worker": max(r["batch"]["worker_peak_rss_mb"] for r in reports),
            "workers_seen": len({r["batch"]["worker"] for r in reports}),
            "load_average_1min": [round(load_before, 1), round(os.getloadavg()[0], 1)]}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=8)
    ap.add_argument("--triangles", type=int, default=30_000)
    ap.add_argument("--runs", default="local1,local2,ray", help="comma-separated: local1, local2, ray")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="shert-batch-bench-") as tmp:
        tmp = Path(tmp)
        (tmp / "scans").mkdir()
        manifest = make_scans(tmp / "scans", args.scans, args.triangles)
        runs = args.runs.split(",")
        for label, workers in (("local1", 1), ("local2", 2)):
            if label in runs:
                rows.append(run(manifest, tmp / label, ["--workers", str(workers)], workers, f"local x{workers}"))
                print(json.dumps(rows[-1]), flush=True)
        if "ray" in runs:
            env = dict(os.environ, PYTHONPATH=str(ROOT))
            with local_cluster(tmp / "ray_logs", workers=1, cpus=1, env=env) as cluster:
                rows.append(run(manifest, tmp / "ray", ["--ray", cluster.address], 2, "ray (2 nodes x 1 CPU)"))
                print(json.dumps(rows[-1]), flush=True)
    return rows


if __name__ == "__main__":
    main()
