"""One writer per store: the ``mlflow server`` that a sweep on one machine runs over its SQLite file.

Concurrent trials writing one SQLite file each through their own connection fail with "database is
locked" sooner or later; through one server process (one worker), they are serialized. ``serve(uri)``
starts ``mlflow server`` on 127.0.0.1 (a free port) over the SQLite file, with the artifact root that
the direct SQLite store uses (``./mlruns``, absolute), so runs logged either way look the same, and waits
until its REST API answers. The server runs under a small keeper process (``python -m
sweeps.tracking_server``) that stops it when the sweep ends, and also when the sweep's process dies
without cleaning up (SIGKILL): the keeper asks the kernel for a signal when its parent dies
(``PR_SET_PDEATHSIG``) and checks its parent every half second as well.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

from workers.infra.tracking import TrackingError

START_TIMEOUT_S = 120.0


def free_port() -> int:
    return free_ports(1)[0]


def free_ports(n: int) -> list[int]:
    """``n`` distinct ports free on 127.0.0.1 now, for servers that bind them a moment later.

    They are drawn from below the kernel's ephemeral range (``ip_local_port_range``, 32768-60999 on Linux
    by default) and above Ray's worker ports (10002-19999), so that no outgoing connection of another process
    (a Ray cluster's gRPC makes many) can take one in the moment between here and the bind. All ``n`` sockets
    are held until the last is bound, so one port is never handed out twice."""
    low, high = _UNCLAIMED_PORTS[0], _ephemeral_start()
    # the OS's randomness, not the random module's state: processes seeded alike must not draw alike
    candidates = random.SystemRandom().sample(range(low, high), high - low) if high > low else []
    with contextlib.ExitStack() as stack:
        ports: list[int] = []
        for port in candidates:
            s = socket.socket()
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                s.close()
                continue
            stack.enter_context(s)
            ports.append(port)
            if len(ports) == n:
                return ports
        while len(ports) < n:  # no room below the ephemeral range: let the OS choose, still all held at once
            s = stack.enter_context(socket.socket())
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
        return ports


_UNCLAIMED_PORTS = (20000, 32768)  # above Ray's default worker ports, below Linux's default ephemeral range


def _ephemeral_start() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return _UNCLAIMED_PORTS[1]


def api_answers(url: str, timeout: float = 5.0) -> bool:
    """The server's REST API answers (not only ``/health``, which MLflow exempts from its host check)."""
    req = urllib.request.Request(f"{url}/api/2.0/mlflow/experiments/search?max_results=1")
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            return resp.status == 200
    except (urllib.error.URLError, OSError):
        return False


@contextlib.contextmanager
def serve(sqlite_uri: str, artifact_root: str | os.PathLike) -> Iterator[str]:
    """An ``mlflow server`` over ``sqlite_uri`` for the duration of the block; yields its URL."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    # a private directory (mkdtemp: 0700, an unpredictable name) for its log: nobody else can read it or
    # plant a link there; removed with the server unless the server failed to start (its log says why)
    logdir = Path(tempfile.mkdtemp(prefix="tmcl-mlflow-server-"))
    log = logdir / "server.log"
    cmd = [sys.executable, "-m", "sweeps.tracking_server", "--parent", str(os.getpid()), "--port", str(port),
           "--backend-store-uri", sqlite_uri, "--default-artifact-root", str(Path(artifact_root).absolute()),
           "--log", str(log)]
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    keeper = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, start_new_session=True)
    started = False
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not api_answers(url):
            if keeper.poll() is not None:
                raise TrackingError(f"the sweep's mlflow server over {sqlite_uri} exited with code "
                                    f"{keeper.returncode} on start (its log: {log})")
            if time.monotonic() > deadline:
                raise TrackingError(f"the sweep's mlflow server over {sqlite_uri} did not answer within "
                                    f"{START_TIMEOUT_S:g} s (its log: {log})")
            time.sleep(0.25)
        started = True
        print(f"[tmcl] trials log through an mlflow server on {url} over {sqlite_uri} (one writer; its log, "
              f"while it runs: {log})", flush=True)
        yield url
    finally:
        stop(keeper)
        if started:
            shutil.rmtree(logdir, ignore_errors=True)


def stop(keeper: subprocess.Popen, timeout: float = 20.0) -> None:
    if keeper.poll() is None:
        keeper.terminate()
        try:
            keeper.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(keeper.pid, signal.SIGKILL)
            keeper.wait()


# ----- the keeper -----------------------------------------------------------------------------------
def _signal_on_parent_death(sig: int) -> None:
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, sig)  # PR_SET_PDEATHSIG


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="run `mlflow server` until the parent process ends")
    p.add_argument("--parent", type=int, required=True)
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--backend-store-uri", required=True)
    p.add_argument("--default-artifact-root", required=True)
    p.add_argument("--log", required=True, help="the server's output goes here")
    args = p.parse_args(argv)
    _signal_on_parent_death(signal.SIGTERM)
    out = open(args.log, "ab")  # noqa: SIM115 - the server's for its lifetime
    server = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(args.port),
         "--workers", "1", "--backend-store-uri", args.backend_store_uri,
         "--default-artifact-root", args.default_artifact_root, "--no-serve-artifacts"],
        stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
    )

    def end(*_args) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(server.pid, signal.SIGKILL)
        sys.exit(0)

    signal.signal(signal.SIGTERM, end)
    signal.signal(signal.SIGINT, end)
    while server.poll() is None:
        if os.getppid() != args.parent:  # the parent died before PR_SET_PDEATHSIG took effect
            end()
        time.sleep(0.5)
    return server.returncode


if __name__ == "__main__":
    sys.exit(main())
