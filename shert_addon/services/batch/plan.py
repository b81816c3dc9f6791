"""What a batch reads and writes (``core.io_guard``): the manifest and every row's scan (with
its sidecars), parameters and SMPL-X model; the summary files and every row's outputs. Checked
before any work: no output may replace an input, whatever ``--force`` says."""
from __future__ import annotations

from pathlib import Path

from ...core.inputs.io_guard import FilePlan
from ...core.inputs.scan_sidecars import read_scan_inputs
from .manifest import BatchItem
from .task import FAILED, REPORT

SUMMARY_FILES = ("summary.csv", "summary.png", "summary.json")
ROW_FILES = ("result_params.json", "result_landmarks.json", REPORT, FAILED)


def batch_plan(manifest, out, items: list[BatchItem]) -> FilePlan:
    out = Path(out)
    plan = FilePlan().read("manifest", manifest)
    for it in items:
        read_scan_inputs(plan, it.scan, f"scan of row {it.id!r}")
        plan.read(f"params of row {it.id!r}", it.params).read(f"SMPL-X model of row {it.id!r}", it.smplx_model)
    plan.write("summary", *(out / name for name in SUMMARY_FILES))
    for it in items:
        folder = out / it.id
        plan.write(f"output of row {it.id!r}", folder / f"result.{it.format}", *(folder / n for n in ROW_FILES))
        if it.format in ("obj", "gltf"):
            plan.write(f"output of row {it.id!r}", folder / ("result.mtl" if it.format == "obj" else "result.bin"))
    return plan
