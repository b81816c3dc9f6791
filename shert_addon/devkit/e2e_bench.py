"""The whole command as a user waits for it: ``python -m shert_addon bench --end-to-end``.

For clothed subjects of the realistic family at about 10k and 300k scan vertices, written as
PLY files: ``register SCAN --out r.glb --report r.json`` run as a fresh process (fit with the
keypoint detector, registration, rounds, texture, Blender objects, metrics, the file),
``runs`` times each; the process's start and imports measured alone (``python -c "import bpy,
shert_addon.cli"``); and Blender's Shrinkwrap of the template posed by the true parameters onto
the same scan, in this process, the same number of times. Reported per size: the median wall
time of the command, its ratio to Shrinkwrap's median, and a per-stage table from the median
run's report (the files' write time included), the exit (from the last stderr line to the
process's end) and the remainder, "what no stage times": the wall time minus the rest.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..core.body import load_body_model
from ..core.inputs.params import save_body_params
from ..core.registration.subtemplate import build_subtemplate
from .realistic import make_realistic_subject
from .synthetic import write_ply

ROOT = Path(__file__).resolve().parents[2]
SIZES = {"capture_10k": 20_000, "capture_300k": 600_000}  # scan triangles (about twice the vertices)


def _timed(cmd: list[str]) -> float:
    return _timed_run(cmd)[0]


def _timed_run(cmd: list[str]) -> tuple[float, float, str]:
    """(wall s, s from the command's last stderr line, "... done in", to its exit, stdout)."""
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    done, err, out = [t], [], []
    reader = threading.Thread(target=_read_stdout, args=(proc, out), daemon=True)
    reader.start()
    for line in proc.stderr:  # progress lines; "shert: X done in" is printed last of all
        err.append(line)
        if " done in " in line:
            done[0] = time.perf_counter()
    proc.wait()
    seconds = time.perf_counter() - t
    reader.join()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])} ... failed: {''.join(err)[-1500:]}")
    return seconds, (seconds - (done[0] - t)) if done[0] > t else 0.0, "".join(out)


def _read_stdout(proc, out: list) -> None:
    out.append(proc.stdout.read())


def stage_table(report: dict, wall_s: float, start_s: float, exit_s: float = 0.0) -> dict:
    """Seconds per stage of one run (from its report: the one printed on stdout, which has
    the files' write time), the process start and imports, the exit (after the last line),
    and what is left of the wall time."""
    fit = report.get("fit", {}).get("timings", {})
    stages = report.get("stages_s", {})
    timings = report.get("timings", {})
    rounds = sum(v for k, v in timings.items() if k.startswith("round") and k.endswith(("refit_s", "total_s")))
    registration = {"registration (first pass)": timings.get("total_s", 0.0), "fit <-> SNS rounds": rounds,
                    "follow step": timings.get("follow_s", 0.0), "garment kept": timings.get("garment_s", 0.0)}
    metrics = timings.get("metrics_s", 0.0) + timings.get("artefacts_s", 0.0)
    rest = lambda key, *parts: max(stages[key] - sum(parts), 0.0) if key in stages else 0.0  # noqa: E731
    table = {"process start and imports": start_s,
             "set-up: body, sub-template, checks": stages.get("setup_s", 0.0),
             "scan import": stages.get("scan_import_s", 0.0),
             "scan checks and the fit's set-up": rest("target_s", stages.get("scan_import_s", 0.0),
                                                      fit.get("total", 0.0)),
             **{f"fit: {k}": v for k, v in fit.items() if k != "total"},
             **registration,
             "registration's set-up (BVH, skirt band, texture start)": rest("register_s", *registration.values()),
             "texture (beside the objects)": timings.get("texture_s", 0.0),
             "Blender objects": stages.get("objects_s", 0.0),
             "metrics against the scan": metrics,
             "report.json, the rest": rest("report_s", metrics),
             "files written": stages.get("write_s", 0.0),
             "process exit": exit_s}
    told = sum(v for k, v in table.items() if k != "texture (beside the objects)")
    table["what no stage times"] = max(wall_s - told, 0.0)
    return {k: round(float(v), 3) for k, v in table.items()}


def end_to_end_bench(json_path: str | Path | None = None, runs: int = 3, seed: int = 3001,
                     sizes: dict[str, int] | None = None, progress=lambda f, m: None) -> dict:
    """The figures above, per size (see the module docstring)."""
    from ..blender.shrinkwrap import time_shrinkwrap

    body = load_body_model("anny")
    st = build_subtemplate(body)
    python = sys.executable
    start_runs = [_timed([python, "-c", "import bpy, shert_addon.cli"]) for _ in range(runs)]
    start_s = float(np.median(start_runs))
    out = {"runs": runs, "process_start_and_imports_s": round(start_s, 3), "sizes": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name, triangles in (sizes or SIZES).items():
            progress(0.1, f"{name}: a realistic subject scanned at {triangles} triangles")
            subject = make_realistic_subject(body, seed=seed, scan_triangles=triangles)
            scan = Path(tmp) / f"{name}.ply"
            write_ply(scan, subject.scan.vertices, subject.scan.faces, subject.scan.colors)
            save_body_params(Path(tmp) / f"{name}_params.json", subject.params, body)
            posed = st.pose(subject.params.shape, subject.params.pose).vertices
            walls, exits, shrinks, reports = [], [], [], []
            for k in range(runs):  # alternating: the command, then Shrinkwrap
                report = Path(tmp) / f"{name}_{k}.json"
                cmd = [python, "-m", "shert_addon", "register", str(scan), "--out", str(Path(tmp) / f"{name}.glb"),
                       "--report", str(report), "--overwrite"]
                wall, exit_s, stdout = _timed_run(cmd)
                walls.append(wall)
                exits.append(exit_s)
                reports.append(json.loads(stdout))  # report.json less the files' write time
                shrinks.append(time_shrinkwrap(posed, st.faces, subject.scan.vertices, subject.scan.faces))
            median = int(np.argsort(walls)[len(walls) // 2])
            wall, shrink = walls[median], float(np.median(shrinks))
            out["sizes"][name] = {
                "scan_vertices": int(len(subject.scan.vertices)), "scan_faces": int(len(subject.scan.faces)),
                "wall_s": round(wall, 3), "wall_runs_s": [round(w, 3) for w in walls],
                "shrinkwrap_s": round(shrink, 4), "shrinkwrap_runs_s": [round(s, 4) for s in shrinks],
                "over_shrinkwrap": round(wall / shrink, 1),
                "stages_s": stage_table(reports[median], wall, start_s, exits[median]),
                "keypoints": reports[median].get("fit", {}).get("landmarks", {}).get("method"),
                "fit_score": reports[median].get("fit", {}).get("score")}
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=1))
    return out


__all__ = ["end_to_end_bench", "stage_table"]
