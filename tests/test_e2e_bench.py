"""The end-to-end bench's stage table (``bench --end-to-end``): every second of the wall
time is in one row, the texture (made beside the objects) in none."""
import sys

import pytest

from shert_addon.devkit.e2e_bench import _timed_run, stage_table

REPORT = {"fit": {"timings": {"prepare": 0.1, "landmarks": 1.0, "fine": 1.5, "total": 2.7}},
          "timings": {"total_s": 2.0, "round1_refit_s": 0.4, "round1_total_s": 1.6, "follow_s": 1.0,
                      "texture_s": 1.7, "metrics_s": 1.2, "artefacts_s": 0.3},
          "stages_s": {"setup_s": 0.2, "scan_import_s": 0.05, "target_s": 3.0, "register_s": 5.5,
                       "objects_s": 1.8, "report_s": 1.7, "write_s": 3.0}}


def test_stage_table_accounts_for_the_wall_time():
    table = stage_table(REPORT, wall_s=20.0, start_s=1.0, exit_s=0.1)
    assert table["scan checks and the fit's set-up"] == pytest.approx(3.0 - 0.05 - 2.7)
    assert table["registration's set-up (BVH, skirt band, texture start)"] == pytest.approx(5.5 - 2.0 - 2.0 - 1.0)
    assert table["report.json, the rest"] == pytest.approx(1.7 - 1.5)
    assert table["files written"] == 3.0 and table["process exit"] == 0.1
    told = sum(v for k, v in table.items() if k not in ("texture (beside the objects)", "what no stage times"))
    assert table["what no stage times"] == pytest.approx(20.0 - told, abs=2e-3)
    # a report of an older run (no stage totals): those rows are 0, the rest unchanged
    old = stage_table({**REPORT, "stages_s": {"objects_s": 1.8}}, wall_s=20.0, start_s=1.0)
    assert old["scan checks and the fit's set-up"] == 0.0 and old["Blender objects"] == 1.8


def test_timed_run_measures_the_exit_after_the_last_line():
    code = ("import sys, time; print('{\"a\": 1}'); print('shert: x done in 0.0 s', file=sys.stderr, flush=True); "
            "time.sleep(0.4)")
    wall, exit_s, stdout = _timed_run([sys.executable, "-c", code])
    assert stdout.strip() == '{"a": 1}'
    assert 0.0 < exit_s <= wall  # (no bound on the seconds themselves: the machine may be busy)
