"""One batch scan: the task a local worker process or a Ray worker runs. Each process keeps
its body model and sub-template loaded (``services.bodies`` caches them), so only the
first scan of a process pays for them.

Per scan, in ``OUT/<id>/``: ``result.<format>``, ``result_params.json`` (when the body was
fitted), ``preview.png`` (scan, result, distance; ``core.preview``) and ``report.json`` last
(the mark that the scan is done: its ``batch`` entry holds the key of the inputs and
settings it was made from), or ``failed.json`` with the one-line error. Every file appears
complete or not at all (temporary name, then rename)."""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from pathlib import Path

from ...core.inputs.io_guard import check_destination
from ..errors import UsageError
from ..memory import peak_rss_mb
from ..registration import REPORT_VERSION
from .manifest import SETTING_PATHS, BatchItem

KEY_VERSION = 3  # bump when the outputs or the options' record change (2: preview.png, 3: the settings schema)
REPORT, FAILED, PREVIEW = "report.json", "failed.json", "preview.png"


class InternalError(RuntimeError):
    """An unexpected failure (a bug, a crash of a library): worth a retry on another worker."""


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``path`` under a temporary name in its folder, then rename it into place."""
    check_destination(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def file_digest(path: str, known: dict | None = None) -> dict:
    """{path, size, mtime_ns, sha256} of a file; the sha256 is taken from ``known`` (an
    earlier record) when its size and mtime are the same, else read (OSError if unreadable)."""
    st = os.stat(path)
    rec = {"path": path, "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if known and all(known.get(k) == rec[k] for k in rec) and known.get("sha256"):
        return {**rec, "sha256": known["sha256"]}
    with open(path, "rb") as fh:
        rec["sha256"] = hashlib.file_digest(fh, "sha256").hexdigest()
    return rec


def input_key(item: BatchItem, digests: dict) -> str:
    """Hash of what makes a scan's outputs: the inputs' contents and every option (not the
    paths or the manifest line: a moved, unchanged scan is still done)."""
    opts = {k: v for k, v in item.to_dict().items() if k not in ("id", "scan", "params", "line")}
    blob = json.dumps({"v": KEY_VERSION, "options": opts,
                       "files": {k: d["sha256"] for k, d in sorted(digests.items())}}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def item_inputs(item: BatchItem, folder: Path) -> tuple[str | None, dict]:
    """(key, digests) of a scan's inputs, reusing the digests its last report recorded when
    the files look unchanged; key None when an input cannot be read (the task says why)."""
    known = {}
    try:
        known = json.loads((folder / REPORT).read_text())["batch"]["inputs"]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    digests = {}
    try:
        for name in ("scan", "params", *SETTING_PATHS):  # the files the options name: models, weights
            p = getattr(item, name) if name in ("scan", "params") else item.options.get(name)
            if p and Path(p).is_file():
                digests[name] = file_digest(p, known.get(name))
    except OSError:
        return None, {}
    if "scan" not in digests:
        return None, {}
    return input_key(item, digests), digests


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def done_record(folder: Path, key: str | None, retry_failed: bool = False) -> dict | None:
    """The summary record of a scan already done with these inputs (its report's key is
    ``key``), or that failed on bad input with these inputs (its failed.json's key; unless
    ``retry_failed``: the same input fails the same way), else None."""
    if key is None:
        return None
    report = _read_json(folder / REPORT)
    version = report.get("version", 0)
    if isinstance(version, int) and version > REPORT_VERSION:
        raise UsageError(f"{folder / REPORT} was written by a newer SHERT (report version {version}; this one writes "
                         f"{REPORT_VERSION}): run that version on this folder, or give another --out")
    if report.get("batch", {}).get("key") == key:
        return summary_record(report, "skipped")
    failed = _read_json(folder / FAILED)
    if not retry_failed and failed.get("key") == key and failed.get("error"):
        return {"id": failed.get("id"), "status": "failed", "scan": failed.get("scan"), "worker": failed.get("worker"),
                "error": failed["error"], "earlier_run": True}
    return None


def record_failure(folder: Path, item: dict, key: str | None, error: str, worker: str = "",
                   crashed: bool = False) -> None:
    """``failed.json`` for a scan: its one-line error and input key (a rerun skips the scan
    while the key is the same, unless ``--retry-failed``). ``crashed``: the worker died on it
    (or Ray gave up on it); the earlier outputs of the scan, if any, are kept."""
    folder.mkdir(parents=True, exist_ok=True)
    record = {"id": item["id"], "scan": item["scan"], "error": error, "key": key, "worker": worker}
    if crashed:
        record["crashed"] = True
    write_atomic(folder / FAILED, json.dumps(record, indent=1))


def summary_record(report: dict, status: str) -> dict:
    """The figures of a scan the summary lists, from its report."""
    b, m = report.get("batch", {}), report.get("metrics", {})
    fit = report.get("fit") or {}
    return {"id": b.get("id"), "status": status, "scan": b.get("inputs", {}).get("scan", {}).get("path"),
            "result": b.get("result"), "seconds": b.get("seconds"),
            "scan_to_result_cm": m.get("p2s_cm"), "chamfer_cm": m.get("chamfer_cm"),
            "hole_fraction": m.get("hole_fraction"), "distortion": m.get("distortion"),
            "fit_score": fit.get("score"), "peak_rss_mb": b.get("worker_peak_rss_mb"),
            "preview": f"{b.get('id')}/{b['preview']}" if b.get("preview") else "", "worker": b.get("worker"),
            "error": ""}


def _clean_stale(folder: Path) -> None:
    """Remove temporary files a killed run left in a scan's folder."""
    for p in folder.glob(".*.tmp*"):
        p.unlink(missing_ok=True)


def _quiet(*_args) -> None:
    pass


def run_item(item: dict, out_root: str, key: str, digests: dict, worker: str = "") -> dict:
    """Register one scan (``item``: a BatchItem as a dict) into ``out_root/<id>/`` and
    return its summary record (status "ok" or "failed" with the one-line error). Bad input
    (a ValueError or OSError: a broken file, a scan that is not a person...) is recorded;
    anything else raises InternalError (a retry may help)."""
    from ..register_command import RegisterRequest, register_file

    it = BatchItem(**item)
    folder = Path(out_root) / it.id
    folder.mkdir(parents=True, exist_ok=True)
    _clean_stale(folder)
    t = time.perf_counter()
    result = folder / f"result.{it.format}"
    earlier = set(_read_json(folder / REPORT).get("batch", {}).get("files", []))
    before = _file_times(folder)
    try:
        if key is None:
            raise UsageError(f"cannot read scan {it.scan}" if not Path(it.scan).is_file() else
                             f"cannot read the inputs of {it.scan}")
        request = RegisterRequest(result, it.scan, body_params=it.params, preview=folder / PREVIEW, overwrite=True,
                                  options={k: tuple(v) if isinstance(v, list) else v for k, v in it.options.items()})
        report = register_file(request, progress=_quiet)
    except (ValueError, OSError) as exc:
        message = error_line(exc)
        record_failure(folder, item, key, message, worker)
        return {"id": it.id, "status": "failed", "scan": it.scan, "seconds": round(time.perf_counter() - t, 3),
                "worker": worker, "error": message}
    except Exception as exc:  # noqa: BLE001 - becomes a retryable error with one line
        raise InternalError(error_line(exc)) from None
    seconds = time.perf_counter() - t
    written = sorted(n for n, m in _file_times(folder).items() if before.get(n) != m and n != FAILED)
    report["batch"] = {"id": it.id, "key": key, "inputs": digests, "item": it.to_dict(), "result": result.name,
                       "preview": PREVIEW, "files": [*written, REPORT], "seconds": round(seconds, 3),
                       "worker": worker, "worker_peak_rss_mb": round(peak_rss_mb(), 1)}
    (folder / FAILED).unlink(missing_ok=True)
    write_atomic(folder / REPORT, json.dumps(report, indent=1))
    for stale in earlier - set(report["batch"]["files"]):  # an earlier run's outputs this one did not remake
        if "/" not in stale and not stale.startswith("."):
            (folder / stale).unlink(missing_ok=True)
    return summary_record(report, "ok")


def _file_times(folder: Path) -> dict[str, int]:
    """{name: mtime_ns} of the files in a scan's folder."""
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")}


def error_line(exc: BaseException) -> str:
    """One line for the summary (as the command line says it)."""
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror or type(exc).__name__}"
    text = " ".join(str(exc).split())[:300]
    if isinstance(exc, ValueError):
        return text or type(exc).__name__
    return f"internal error: {type(exc).__name__}: {text}"


def run_item_bytes(item: dict, key: str, digests: dict, payload: dict, worker: str = "") -> dict:
    """``run_item`` for a worker without the shared path: the scan (and parameters) come as
    bytes, ``payload`` = {"scan": (name, bytes), "params": (name, bytes) or None}; the outputs
    go back as bytes: {"record", "files": {name: bytes}} (written by the driver)."""
    with tempfile.TemporaryDirectory(prefix="shert-batch-") as tmp:
        tmp = Path(tmp)
        inputs = tmp / "in"
        inputs.mkdir()
        local = dict(item)
        for name in ("scan", "params"):
            if payload.get(name) is not None:
                fname, data = payload[name]
                (inputs / fname).write_bytes(data)
                local[name] = str(inputs / fname)
        record = run_item(local, str(tmp / "out"), key, digests, worker)
        folder = tmp / "out" / item["id"]
        out = {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file() and not p.name.startswith(".")}
        if record.get("scan") is not None:
            record["scan"] = item["scan"]
        if REPORT in out:  # the report names the inputs as the driver knows them
            report = json.loads(out[REPORT])
            report["batch"]["inputs"] = digests
            report["batch"]["item"] = item
            out[REPORT] = json.dumps(report, indent=1).encode()
        return {"record": record, "files": out}


def store_files(folder: Path, files: dict) -> None:
    """Write a worker's returned files into ``folder``: each atomically, the report last."""
    folder.mkdir(parents=True, exist_ok=True)
    earlier = set(_read_json(folder / REPORT).get("batch", {}).get("files", []))
    for name in sorted(files, key=lambda n: n in (REPORT, FAILED)):
        write_atomic(folder / name, files[name])
    if REPORT in files:
        (folder / FAILED).unlink(missing_ok=True)
        for stale in earlier - set(files):
            if "/" not in stale and not stale.startswith("."):
                (folder / stale).unlink(missing_ok=True)

