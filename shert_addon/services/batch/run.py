"""``shert batch``: register every scan of a manifest into OUT, resumably, on local worker
processes or a Ray cluster, then write the summary (``summary.csv``, ``summary.png``,
``summary.json``)."""
from __future__ import annotations

import json
import time
from pathlib import Path

from ..errors import UsageError
from . import summary
from .manifest import read_manifest
from .pool import Interrupted, run_local
from .progress import ProgressBar
from .plan import batch_plan
from .task import done_record, item_inputs, record_failure, write_atomic


def _out_folder(out) -> Path:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file: give a folder")
    if not out.parent.is_dir():
        raise UsageError(f"output folder {out.parent} does not exist: create it first")
    out.mkdir(exist_ok=True)
    return out


def run_batch(manifest, out, workers: int = 1, ray_address: str | None = None, defaults: dict | None = None,
              force: bool = False, retries: int = 1, retry_failed: bool = False, ray_cpus: float = 1.0, ray_memory_gb: float = 3.0,
              ray_transfer: str = "path", stream=None) -> dict:
    """Register the manifest's scans into ``out/<id>/`` and summarise. Scans whose report
    holds the same input key are skipped (``force``: redone), and so are scans that failed on
    bad input with the same key (``retry_failed``: tried again); a failing scan is recorded
    and the rest go on. Returns the batch summary (also ``out/summary.json``). Ctrl+C: the
    summary of what finished is written, then UsageError("interrupted ...")."""
    t0 = time.perf_counter()
    items = read_manifest(manifest, defaults)
    if ray_address is None and workers < 1:
        raise UsageError(f"--workers {workers}: use 1 or more")
    if ray_address is not None:
        from .ray_runner import TRANSFERS, import_ray

        if ray_transfer not in TRANSFERS:
            raise UsageError(f"--ray-transfer {ray_transfer}: use one of {', '.join(TRANSFERS)}")
        import_ray()  # before any work: a missing package is one line
    batch_plan(manifest, out, items).check()  # no row's output may be the manifest or any row's input
    out = _out_folder(out)
    records, jobs = pending_jobs(items, out, force, retry_failed)
    bar = ProgressBar(len(items), len(records), stream)

    def done(index: int, record: dict) -> None:
        job = jobs[index]
        if record.get("crashed"):  # not retried on the next run while its inputs are the same
            record_failure(out / job["item"]["id"], job["item"], job["key"], record["error"], crashed=True)
        records[job["item"]["id"]] = record
        bar.update(record)

    interrupted, cluster = False, None
    t_run = time.perf_counter()
    try:
        if jobs and ray_address is not None:
            from .ray_runner import run_ray

            cluster = run_ray(jobs, str(out), done, ray_address, ray_cpus, ray_memory_gb, retries, ray_transfer,
                              say=bar.say)
        elif jobs:
            run_local(jobs, str(out), workers, done, out / "logs", retries, say=bar.say)
    except (Interrupted, KeyboardInterrupt):
        interrupted = True
    finally:
        bar.close()
    runner = "ray" if ray_address is not None else f"local x{workers}"
    result = write_summary(manifest, out, items, records, runner, time.perf_counter() - t_run, t0, cluster)
    if interrupted:
        raise UsageError(f"interrupted: {result['ok'] + result['skipped'] + result['failed']} of {len(items)} scans "
                         "done (summary written); run the same command again to continue")
    return result


def pending_jobs(items, out: Path, force: bool, retry_failed: bool) -> tuple[dict, list]:
    """({id: record} of the scans already done (or failed on the same bad input), the jobs
    still to run, the longest first: scans to fit take several times longer)."""
    records: dict[str, dict] = {}
    jobs = []
    try:
        for it in items:
            folder = out / it.id
            key, digests = item_inputs(it, folder)  # --force redoes it; its outputs are replaced once remade
            rec = None if force else done_record(folder, key, retry_failed)
            if rec is not None:
                records[it.id] = rec
            else:
                jobs.append({"item": it.to_dict(), "key": key, "digests": digests})
    except KeyboardInterrupt:
        raise UsageError("interrupted while checking which scans are done (nothing was run)") from None
    jobs.sort(key=lambda j: not (j["item"]["params"] is None and j["item"]["options"].get("fit", "auto") == "auto"))
    return records, jobs


def write_summary(manifest, out: Path, items, records: dict, runner: str, run_s: float, t0: float,
                  cluster=None) -> dict:
    """summary.csv, summary.png and summary.json of the scans done so far; returns the summary."""
    ordered = [records[it.id] for it in items if it.id in records]
    ran = [r for r in ordered if r["status"] != "skipped"]
    result = {
        "manifest": str(manifest), "out": str(out), "scans": len(items),
        "ok": sum(r["status"] == "ok" for r in ordered), "skipped": sum(r["status"] == "skipped" for r in ordered),
        "failed": sum(r["status"] == "failed" for r in ordered), "not_run": len(items) - len(ordered),
        "runner": runner, "run_seconds": round(run_s, 2), "total_seconds": round(time.perf_counter() - t0, 2),
        "scans_per_hour": round(3600 * len(ran) / run_s, 1) if ran and run_s > 0 else None,
        "peak_rss_mb_per_worker": max((r.get("peak_rss_mb") or 0 for r in ran), default=None) or None,
        "summary_csv": str(out / "summary.csv"), "summary_png": str(out / "summary.png"),
        "failures": {r["id"]: r.get("error") for r in ordered if r["status"] == "failed"},
    }
    if cluster is not None:
        result["ray_cluster"] = cluster
    summary.write_csv(out / "summary.csv", ordered)
    note = summary.write_png(out / "summary.png", ordered,
                             f"SHERT batch: {result['ok'] + result['skipped']} registered, {result['failed']} failed, "
                             f"{result['not_run']} not run, of {len(items)}")
    if note:
        result["summary_png"] = None
        result["notes"] = [note]
    write_atomic(out / "summary.json", json.dumps(result, indent=1))
    return result
