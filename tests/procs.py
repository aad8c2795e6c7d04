"""The real processes the tests start: Ray nodes and MLflow servers with ports of their own, and finding and killing them (Ray
titles an actor's process by the method it runs)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import psutil

from sweeps.tracking_server import free_port, free_ports


def descendants(pid: int, title: str) -> list[psutil.Process]:
    """Processes below ``pid`` whose command line contains ``title`` (e.g. ``RolloutWorker.sample``)."""
    try:
        children = psutil.Process(pid).children(recursive=True)
    except psutil.Error:
        return []
    return [p for p in children if _has(p, title)]


def with_marker(marker: str) -> list[psutil.Process]:
    """Every process on the machine whose command line contains ``marker`` (e.g. a unique temp dir)."""
    return [p for p in psutil.process_iter() if _has(p, marker)]


def _has(p: psutil.Process, text: str) -> bool:
    try:
        return any(text in part for part in p.cmdline())
    except psutil.Error:
        return False


NODE_FLAGS = ("--dashboard-agent-listen-port", "--dashboard-agent-grpc-port", "--metrics-export-port",
              "--runtime-env-agent-port", "--node-manager-port", "--object-manager-port")


def node_ports(*nodes: tuple[str, ...]) -> list[dict[str, int]]:
    """For each node, a port of its own for each of Ray's per-node agents and servers (Ray's defaults, e.g.
    52365 for the dashboard agent, would clash between two nodes or two clusters on one host) and for each
    of that node's extra names: ``("--port", "--ray-client-server-port")`` for a head, or a name that is not
    a flag (``"mlflow"``) for a server started beside it. All are chosen in one go, so no port is given
    twice (one at a time, a port just closed could come back)."""
    names = [(*NODE_FLAGS, *more) for more in nodes]
    ports = iter(free_ports(sum(map(len, names))))
    return [{name: next(ports) for name in node} for node in names]


def flags(ports: dict[str, int]) -> list[str]:
    """The ``ray start`` arguments for the flags among ``ports`` (names that start with ``--``)."""
    return [arg for name, port in ports.items() if name.startswith("--") for arg in (name, str(port))]


def ray_start(args: list[str], env: dict[str, str]) -> None:
    """``ray start`` with ``args``; a failure raises with what Ray printed (``check=True`` alone shows only
    the command)."""
    proc = subprocess.run([str(Path(sys.executable).parent / "ray"), "start", *args], env=env,
                          capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(f"ray start {' '.join(args)} exited {proc.returncode}:\n"
                           f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")


def kill_all(procs: list[psutil.Process], timeout: float = 30) -> None:
    """SIGKILL each of ``procs`` (those already gone are skipped) and wait until they are gone."""
    for p in procs:
        try:
            p.kill()
        except psutil.Error:
            pass
    psutil.wait_procs(procs, timeout=timeout)


@contextlib.contextmanager
def mlflow_server(backend_db: Path, *args: str, timeout: float = 90.0):
    """``mlflow server`` on 127.0.0.1 (a free port, one worker) over the SQLite file ``backend_db`` with
    ``args`` added, in a session of its own; yields its URL once ``/health`` answers, SIGKILLs it after."""
    import time
    import urllib.request

    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
         "--backend-store-uri", f"sqlite:///{backend_db}", *args],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:  # /health is exempt from MLflow's host check
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2):
                    break
            except OSError:
                time.sleep(0.3)
        yield url
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()

