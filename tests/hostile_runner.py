"""Runs command-line cases in one process for tests/test_hostile_input.py, each under a
watchdog (``faulthandler``: it ends the process even inside C code, so a hang shows up
as a missing result instead of a stuck suite).

``python tests/hostile_runner.py CASES.json RESULTS.json``: CASES is a list of
``{"name", "argv", "timeout"}`` (and optionally "cwd", the folder it runs in); RESULTS (rewritten after every case) maps each name to
``{"code", "stdout", "stderr", "seconds"}`` (code "uncaught" when ``cli.run`` raised)."""
from __future__ import annotations

import contextlib
import faulthandler
import io
import json
import os
import sys
import time
import traceback
from pathlib import Path


def main(cases_path: str, results_path: str) -> None:
    from shert_addon import cli

    results, home = {}, os.getcwd()
    for case in json.loads(Path(cases_path).read_text()):
        os.chdir(case.get("cwd") or home)
        out, err = io.StringIO(), io.StringIO()
        t = time.perf_counter()
        faulthandler.dump_traceback_later(case["timeout"], exit=True)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                code = cli.run(case["argv"])
        except BaseException:  # noqa: BLE001 - a bug to report, SystemExit included
            code = "uncaught"
            err.write(traceback.format_exc())
        finally:
            faulthandler.cancel_dump_traceback_later()
            os.chdir(home)
        results[case["name"]] = {"code": code, "stdout": out.getvalue(), "stderr": err.getvalue(),
                                 "seconds": round(time.perf_counter() - t, 2)}
        Path(results_path).write_text(json.dumps(results))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    main(sys.argv[1], sys.argv[2])
