"""Finding the real processes a test started (Ray titles an actor's process by the method it runs)."""

from __future__ import annotations

import psutil

from sweeps.tracking_server import free_port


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


def node_ports() -> list[str]:
    """``ray start`` flags that give a node's agents and servers free ports of their own, so that two nodes
    (or two clusters: the session's and a test's own) can run on one host; Ray's defaults (e.g. 52365 for the
    dashboard agent, 10001 for the client server on a head) would clash."""
    return [arg for flag in ("--dashboard-agent-listen-port", "--dashboard-agent-grpc-port", "--metrics-export-port",
                             "--runtime-env-agent-port", "--node-manager-port", "--object-manager-port")
            for arg in (flag, str(free_port()))]


def kill_all(procs: list[psutil.Process], timeout: float = 30) -> None:
    """SIGKILL each of ``procs`` (those already gone are skipped) and wait until they are gone."""
    for p in procs:
        try:
            p.kill()
        except psutil.Error:
            pass
    psutil.wait_procs(procs, timeout=timeout)
