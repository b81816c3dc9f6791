"""The built extension in a Blender with nothing else installed (scripts/check_extension_clean.sh):
a venv holding only bpy 5.0.1 and NumPy, the linux zip installed into a throw-away home, then
Fit Body to Scan (with the keypoint detector), Register and Register with the learned completion
and a refinement pass, through the operators. Blender 4.2 runs the same script before a stop
(``BLENDERS=4.2``); both together take about a minute more than this."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_fit_and_register_in_a_clean_blender(tmp_path):
    env = {**os.environ, "BLENDERS": "5.0"}
    env.pop("PYTHONPATH", None)
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "check_extension_clean.sh")], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    run = summary["runs"][0]
    print("\n" + json.dumps(run))
    assert summary["ok"] and run["blender"].startswith("5.0")
    assert run["keypoints_method"] == "mediapipe" and run["landmarks"] >= 10
    assert run["fit_score"] < 2.0 and run["result_vertices"] > 100_000
    assert run["learned_completion"] == "learned" and run["refine_iterations"] == 1
    assert run["zip_mb"] < 100
