"""A throwaway local Ray cluster for tests and benchmarks: a head node and worker nodes on
127.0.0.1 (``ray start --block``, each in its own process group, so that ending the group
ends every Ray process it started), torn down on exit even after a failure. The nodes stay
in the caller's session: with the kernel's autogroup scheduling (a fair CPU share per
session), nodes in sessions of their own would get more of a shared machine's CPU than
local workers do, and benchmarks would compare shares rather than runners."""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

NODE_PORTS = ("--node-manager-port", "--object-manager-port", "--runtime-env-agent-port",
              "--dashboard-agent-listen-port", "--dashboard-agent-grpc-port", "--metrics-export-port")


def ray_executable() -> str:
    return str(Path(sys.executable).with_name("ray"))


def free_ports(n: int) -> list[int]:
    """``n`` ports free on 127.0.0.1 now."""
    socks = []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _start(args: list[str], log: Path, env: dict, cpus: int, memory_gb: float) -> subprocess.Popen:
    return subprocess.Popen([ray_executable(), "start", "--block", "--node-ip-address", "127.0.0.1",
                             "--num-cpus", str(cpus), "--memory", str(int(memory_gb * 2**30)),
                             "--object-store-memory", str(200 * 2**20), "--disable-usage-stats", *args],
                            env=env, process_group=0, stdout=log.open("w"), stderr=subprocess.STDOUT)


def _wait_started(proc: subprocess.Popen, log: Path, deadline: float) -> None:
    """Until ``ray start`` says the node runs (cheaper than polling ``ray status``)."""
    while "Ray runtime started" not in log.read_text(errors="replace"):
        if proc.poll() is not None or time.time() > deadline:
            raise RuntimeError(f"ray start failed: {log.read_text(errors='replace')[-1500:]}")
        time.sleep(0.2)


def _stop(proc: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGTERM, 3), (signal.SIGKILL, 5)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(wait)
            time.sleep(0.3)
        except subprocess.TimeoutExpired:
            pass


def _processes() -> dict[int, tuple[int, int]]:
    """pid -> (parent pid, process group) of every process (from /proc)."""
    out = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(stat.parent.name)] = (int(fields[1]), int(fields[2]))
    return out


@dataclass
class LocalCluster:
    """``address``: the head's "127.0.0.1:PORT"; ``groups``: the process group of each node
    (its daemons: GCS, raylet, agents). Ray's worker processes get process groups of their
    own, as children of a raylet: ``processes()`` finds both."""

    address: str
    groups: list[int]

    def processes(self) -> set[int]:
        """The pids of this cluster's processes now: the nodes' groups and their children."""
        procs = _processes()
        mine = {pid for pid, (_, group) in procs.items() if group in self.groups}
        return mine | {pid for pid, (parent, _) in procs.items() if parent in mine}


@contextlib.contextmanager
def local_cluster(log_dir: Path, workers: int = 1, cpus: int = 1, memory_gb: float = 3.0, env: dict | None = None,
                  timeout: float = 120.0):
    """Yields a LocalCluster: a cluster with one head and ``workers``
    worker nodes, ``cpus`` CPUs and ``memory_gb`` of schedulable memory each. ``env``: the
    nodes' environment (their worker processes inherit it: PYTHONPATH, SHERT_CACHE_DIR)."""
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    temp = tempfile.mkdtemp(prefix="shr", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    env = dict(env or os.environ, RAY_USAGE_STATS_ENABLED="0")
    ports = free_ports(1 + len(NODE_PORTS) * (workers + 1))
    gcs, rest = ports[0], ports[1:]
    address = f"127.0.0.1:{gcs}"
    nodes = []

    def node_ports(n: int) -> list[str]:
        own = rest[n * len(NODE_PORTS):(n + 1) * len(NODE_PORTS)]
        return [x for pair in zip(NODE_PORTS, map(str, own)) for x in pair]

    deadline = time.time() + timeout
    try:
        nodes.append(_start(["--head", "--port", str(gcs), "--include-dashboard=false", "--temp-dir", temp,
                             *node_ports(0)], log_dir / "head.log", env, cpus, memory_gb))
        _wait_started(nodes[0], log_dir / "head.log", deadline)
        for n in range(1, workers + 1):
            nodes.append(_start(["--address", address, *node_ports(n)], log_dir / f"worker{n}.log", env, cpus,
                                memory_gb))
        for n in range(1, workers + 1):
            _wait_started(nodes[n], log_dir / f"worker{n}.log", deadline)
        yield LocalCluster(address, [p.pid for p in nodes])
    finally:
        workers = LocalCluster(address, [p.pid for p in nodes]).processes()
        for proc in reversed(nodes):
            _stop(proc)
        for pid in workers:  # Ray's workers (own process groups) that outlived their raylet
            with contextlib.suppress(ProcessLookupError, PermissionError):
                if pid in _processes():
                    os.kill(pid, signal.SIGKILL)
        shutil.rmtree(temp, ignore_errors=True)
