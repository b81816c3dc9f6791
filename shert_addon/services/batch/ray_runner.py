"""The same batch tasks on a Ray cluster (``ray`` is optional: requirements-batch.txt).

Each task asks for ``cpus`` CPUs and ``memory_gb`` of memory (Ray's scheduler places it on
a node that has them). A task whose worker dies, or that fails unexpectedly
(``task.InternalError``), is retried by Ray up to ``retries`` times; bad input is not
retried (it is recorded with its one-line error). Inputs and outputs go either through a
shared path (``transfer="path"``: every node reads the manifest's paths and writes into
OUT) or through Ray's object store (``transfer="object-store"``: the driver sends the scan
and parameters files as bytes and writes the files each task returns; a scan whose
materials or textures are separate files should then be a single-file format, e.g. GLB or
PLY). Ray's worker processes are reused, so the body model loads once per worker."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

from ..errors import UsageError
from .pool import Interrupted
from .task import InternalError, run_item, run_item_bytes, store_files

INSTALL_HINT = "pip install -r requirements-batch.txt (or: bash scripts/setup.sh)"
TRANSFERS = ("path", "object-store")


def import_ray():
    """The ray module, or UsageError with the install line."""
    try:
        import ray
    except ImportError as exc:
        raise UsageError(f"--ray needs the optional ray package ({exc}): {INSTALL_HINT}") from None
    return ray


def _worker_name() -> str:
    import ray

    try:
        node = ray.get_runtime_context().get_node_id()[:8]
    except Exception:  # noqa: BLE001 - only a label
        node = "?"
    return f"ray-{node}-{os.getpid()}"


def ray_task_path(job: dict, out_root: str) -> dict:
    """The Ray task, shared path: register into ``out_root`` on the shared file system."""
    return run_item(job["item"], out_root, job["key"], job["digests"], _worker_name())


def ray_task_bytes(job: dict, payload: dict) -> dict:
    """The Ray task, object store: input files as bytes, output files returned as bytes."""
    return run_item_bytes(job["item"], job["key"], job["digests"], payload, _worker_name())


def _payload(job: dict) -> dict:
    item = job["item"]
    out = {}
    for name in ("scan", "params"):
        p = item.get(name)
        out[name] = None if not p or not Path(p).is_file() else (Path(p).name, Path(p).read_bytes())
    return out


def run_ray(jobs: list[dict], out_root: str, done: Callable[[int, dict], None], address: str, cpus: float = 1.0,
            memory_gb: float = 3.0, retries: int = 1, transfer: str = "path",
            say: Callable[[str], None] = lambda m: None, max_in_flight: int = 64) -> dict:
    """Run ``jobs`` on the Ray cluster at ``address`` ("auto", "HOST:PORT"); ``done(index,
    record)`` as each finishes. Ctrl+C cancels what has not finished and raises Interrupted.
    At most ``max_in_flight`` tasks are submitted at once (their payloads live in the object
    store only while they run). Returns the cluster's resources as Ray saw them."""
    if transfer not in TRANSFERS:
        raise UsageError(f"--ray-transfer {transfer}: use one of {', '.join(TRANSFERS)}")
    ray = import_ray()
    package_root = str(Path(__file__).resolve().parents[3])  # the folder that holds shert_addon/
    env = {"PYTHONPATH": os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")]))}
    if os.environ.get("SHERT_CACHE_DIR"):
        env["SHERT_CACHE_DIR"] = os.environ["SHERT_CACHE_DIR"]
    try:
        ray.init(address=address, runtime_env={"env_vars": env}, log_to_driver=False, logging_level="ERROR",
                 include_dashboard=False)
    except ConnectionError as exc:
        raise UsageError(f"--ray {address}: cannot connect to the Ray cluster ({' '.join(str(exc).split())[:160]})"
                         ) from None
    except ValueError as exc:
        raise UsageError(f"--ray {address}: {' '.join(str(exc).split())[:200]}") from None
    try:
        resources = {k: v for k, v in ray.cluster_resources().items() if k in ("CPU", "memory")}
        options = dict(num_cpus=cpus, memory=int(memory_gb * 2**30), max_retries=retries,
                       retry_exceptions=[InternalError])
        if transfer == "path":
            task = ray.remote(ray_task_path).options(**options)
            submit = lambda job: task.remote(job, out_root)  # noqa: E731
        else:
            task = ray.remote(ray_task_bytes).options(**options)
            submit = lambda job: task.remote(job, ray.put(_payload(job)))  # noqa: E731
        queue = list(range(len(jobs)))[::-1]
        running: dict = {}
        try:
            while queue or running:
                while queue and len(running) < max_in_flight:
                    i = queue.pop()
                    running[submit(jobs[i])] = i
                ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
                for ref in ready:
                    i = running.pop(ref)
                    item = jobs[i]["item"]
                    try:
                        value = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - retries spent: recorded, the batch goes on
                        cause = getattr(exc, "cause", None) or exc
                        text = " ".join(str(cause).split()).splitlines()[0][:300] if str(cause) else type(cause).__name__
                        done(i, {"id": item["id"], "status": "failed", "scan": item["scan"], "crashed": True,
                                 "error": f"{text} (after {retries + 1} tries on Ray)"})
                        continue
                    if transfer == "object-store":
                        store_files(Path(out_root) / item["id"], value["files"])
                        value = value["record"]
                    done(i, value)
        except KeyboardInterrupt:
            say(f"stopping: cancelling {len(running)} Ray task(s)")
            for ref in running:
                ray.cancel(ref, force=True)
            raise Interrupted() from None
        return resources
    finally:
        ray.shutdown()
