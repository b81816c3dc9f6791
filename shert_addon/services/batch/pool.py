"""Local worker processes for a batch: ``n`` spawned processes (a fresh interpreter each,
so each imports bpy itself), each loading the body model and sub-template once and then
registering scan after scan. A worker that dies (a crash, the OOM killer) is replaced and
its scan retried, like an internal error, up to ``retries`` times."""
from __future__ import annotations

import multiprocessing as mp
import os
import re
import signal
import sys
from multiprocessing.connection import wait
from pathlib import Path
from typing import Callable

from .task import InternalError, run_item


class Interrupted(Exception):
    """Ctrl+C: the batch stopped (finished scans are kept; rerunning continues)."""


THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
_BLENDER_SCRIPTS = re.compile(r"[\\/]bpy[\\/][^\\/]+[\\/]scripts([\\/]|$)")


def without_blender_script_paths(paths: list[str]) -> list[str]:
    """``paths`` without the script folders that ``import bpy`` adds to sys.path
    (``.../bpy/<version>/scripts/modules`` and the like). A spawned worker inherits its
    parent's sys.path, and once the parent has imported bpy, the ``bpy`` package in those
    folders would shadow the bpy module itself (``No module named '_bpy'``)."""
    return [p for p in paths if not _BLENDER_SCRIPTS.search(p)]


def _worker_main(conn, log_path: str, out_root: str, warm: list[tuple[str, str]], threads: int = 0) -> None:
    """A worker process: jobs in (index, job) over ``conn``, (index, "ok", record) or
    (index, "internal", message) back; None ends it. Ctrl+C is the parent's to handle.
    ``threads``: the OpenMP / BLAS threads of this worker (its share of the cores, as Ray
    gives its tasks), set before numpy loads unless the user set them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for name in THREAD_VARIABLES if threads else ():
        os.environ.setdefault(name, str(threads))
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)  # Blender's importer / exporter lines and warnings go to the worker's log
    os.dup2(fd, 2)
    sys.path[:] = without_blender_script_paths(sys.path)  # bpy adds them again when it loads
    try:
        from ...blender import scene_query  # noqa: F401 - loads the bpy module into this fresh interpreter
    except ImportError:
        missing = ("worker processes need the bpy module: run `python -m shert_addon batch` with the bpy package "
                   f"installed ({sys.executable} cannot import bpy)")
        while (msg := conn.recv()) is not None:
            conn.send((msg[0], "ok", {"id": msg[1]["item"]["id"], "status": "failed", "scan": msg[1]["item"]["scan"],
                                      "error": missing}))
        return
    from .. import bodies

    for kind, smplx in warm:  # the body model and sub-template, once per process
        try:
            bodies.get_subtemplate(bodies.get_body(kind, smplx))
        except Exception:  # noqa: BLE001 - the first scan that needs it reports the error
            pass
    name = f"local-{os.getpid()}"
    while True:
        msg = conn.recv()
        if msg is None:
            return
        index, job = msg
        try:
            record = run_item(job["item"], out_root, job["key"], job["digests"], name)
            conn.send((index, "ok", record))
        except InternalError as exc:
            conn.send((index, "internal", str(exc)))


class _Worker:
    def __init__(self, ctx, log_path: Path, out_root: str, warm, threads: int):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, str(log_path), out_root, warm, threads),
                                daemon=True)
        self.proc.start()
        child.close()
        self.index: int | None = None

    def stop(self, force: bool) -> None:
        if not force and self.proc.is_alive():
            try:
                self.conn.send(None)
            except OSError:
                pass
            self.proc.join(10)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()


def run_local(jobs: list[dict], out_root: str, workers: int, done: Callable[[int, dict], None], log_dir: Path,
              retries: int = 1, say: Callable[[str], None] = lambda m: None) -> None:
    """Run ``jobs`` ({"item", "key", "digests"}) on ``workers`` processes; ``done(index,
    record)`` as each finishes. Ctrl+C once: no new scans, the running ones finish; twice:
    they are stopped too (their half-written files are temporary names, removed on the next
    run). Either way Interrupted is raised after the workers are gone."""
    ctx = mp.get_context("spawn")
    warm = sorted({(j["item"]["options"].get("body") or "anny", j["item"]["options"].get("smplx_model") or "")
                   for j in jobs})
    queue = list(range(len(jobs)))[::-1]
    tries = [0] * len(jobs)
    log_dir.mkdir(parents=True, exist_ok=True)
    threads = max(1, (os.cpu_count() or 1) // workers)
    pool = [_Worker(ctx, log_dir / f"worker-{n}.log", out_root, warm, threads)
            for n in range(min(workers, len(jobs)))]
    stopping, force = False, False
    try:
        while True:
            try:
                for n, w in enumerate(pool):
                    if w.index is None and queue and not stopping:
                        w.index = queue.pop()
                        tries[w.index] += 1
                        w.conn.send((w.index, jobs[w.index]))
                busy = [w for w in pool if w.index is not None]
                if not busy:
                    break
                ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=1.0)
                for n, w in enumerate(pool):
                    if w.index is None or (w.conn not in ready and w.proc.sentinel not in ready):
                        continue
                    index, w.index = w.index, None
                    try:
                        _, status, value = w.conn.recv()
                    except (EOFError, OSError):
                        status, value = "died", f"worker process died (exit code {w.proc.exitcode})"
                        w.stop(force=True)
                        pool[n] = _Worker(ctx, log_dir / f"worker-{n}.log", out_root, warm, threads)
                    if status == "ok":
                        done(index, value)
                    elif tries[index] <= retries:
                        say(f"{jobs[index]['item']['id']}: {value}: retrying")
                        queue.append(index)
                    else:
                        done(index, {"id": jobs[index]["item"]["id"], "status": "failed", "crashed": True,
                                     "scan": jobs[index]["item"]["scan"], "error": f"{value} (after {tries[index]} tries)"})
            except KeyboardInterrupt:
                if stopping:
                    force = True
                    break
                stopping = True
                running = sum(w.index is not None for w in pool)
                say(f"stopping: {running} running scan(s) finish first (Ctrl+C again to stop them now)")
    finally:
        for w in pool:
            try:
                w.stop(force or stopping and w.index is not None)
            except KeyboardInterrupt:
                w.stop(True)
    if stopping:
        raise Interrupted()
