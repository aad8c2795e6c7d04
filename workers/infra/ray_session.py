"""Ray for one command: joining a cluster or starting a local one, the job's runtime env (what every
process of the job must see as the command does), and SIGTERM and SIGHUP ended as Ctrl-C is."""

from __future__ import annotations

import os
import signal
from collections.abc import Mapping

from tmcl import families
from workers.errors import ClusterError
from workers.infra import faults

# MLflow's client settings of how long a tracking request is retried (docs/cluster.md, the fault table)
MLFLOW_CLIENT_WAIT = ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR",
                      "MLFLOW_HTTP_REQUEST_BACKOFF_JITTER", "MLFLOW_HTTP_REQUEST_TIMEOUT")
# and how it verifies an HTTPS tracking server (the CA file, docs/cluster.md: the same path on every node)
MLFLOW_CLIENT_TLS = ("MLFLOW_TRACKING_SERVER_CERT_PATH", "MLFLOW_TRACKING_INSECURE_TLS")


# the signals that end a command as Ctrl-C does (its MLflow run marked KILLED): SIGTERM, and SIGHUP (the
# terminal or ssh connection it ran in closed)
END_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised wherever the command is, as Ctrl-C raises KeyboardInterrupt: every clean-up
    that ends a run KILLED on Ctrl-C (and stops what it started) does the same for these."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def end_on_signals() -> None:
    """SIGTERM and SIGHUP end the command as Ctrl-C does (``Terminated``), from its first line on (the CLI
    calls it first; ``init_ray`` again after Ray's start, which installs a SIGTERM handler of its own)."""
    if threading_is_main():
        for sig in END_SIGNALS:
            signal.signal(sig, _terminate)


def stop_started_processes(timeout: float = 2.0) -> None:
    """After an interruption: Ray shut down where it is up, then every process below this one still alive
    (what a local cluster interrupted during its own start leaves: its GCS, raylet, workers) terminated, and
    killed if it is still there after ``timeout`` / 2. Further SIGTERMs and SIGHUPs are ignored meanwhile."""
    import psutil

    if threading_is_main():
        for sig in END_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)
    try:
        from workers.infra import ray_api as ray

        if ray.is_initialized():
            ray.shutdown()
    except Exception:  # noqa: BLE001 - a Ray that cannot shut down cleanly is stopped below all the same
        pass
    children = psutil.Process().children(recursive=True)
    for child in children:
        try:
            child.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(children, timeout=timeout / 2)
    for child in alive:
        try:
            child.kill()
        except psutil.Error:
            pass
    psutil.wait_procs(alive, timeout=timeout / 2)


def init_ray(num_cpus: int | None = None) -> None:
    """Join the cluster at ``RAY_ADDRESS`` if it is set (refused with ClusterError when nothing answers
    there), else start a new local cluster of this process's own (``address="local"``: never a leftover
    one that an earlier ``ray start`` left behind, alive or dead). SIGTERM and SIGHUP end the command like
    Ctrl-C does, from before Ray starts, so its MLflow run is marked KILLED rather than left RUNNING."""
    from workers.infra import ray_api as ray

    if ray.is_initialized():
        return
    end_on_signals()
    faults.hit("before_ray", 0)
    address = os.environ.get("RAY_ADDRESS")
    passed = job_env_vars()
    job = {"runtime_env": {"env_vars": passed}} if passed else {}
    if address:
        check_ray_address(address)
    try:
        if address:
            ray.init(log_to_driver=True, logging_level=_ray_log_level(), **job)
        else:
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=True,
                     logging_level=_ray_log_level(), **job)
    except SystemExit as e:  # Ray's own SIGTERM handler, set for the length of its start, exits with 15
        if e.code == signal.SIGTERM:
            raise Terminated(signal.SIGTERM) from None
        raise
    end_on_signals()  # Ray installs its own SIGTERM handler on init


def job_env_vars(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The variables every process of this Ray job must see as this one does, on any cluster (the job's
    runtime env, so a sweep's Tune trials and their actors get them too): the plug-in families
    (``TMCL_FAMILIES``), how long MLflow's client waits for the tracking server (``MLFLOW_HTTP_REQUEST_*``:
    a trial on a joined cluster logs as the command was told to) and how it verifies an HTTPS one
    (``MLFLOW_TRACKING_SERVER_CERT_PATH``, ``MLFLOW_TRACKING_INSECURE_TLS``), and a developer test's fault variables;
    nothing when none is set. Under ``ray job submit`` the keys the submitted job's own runtime env already
    sets are left out: its processes have them, and Ray refuses a key set twice."""
    import json

    environ = os.environ if environ is None else environ
    passed = faults.env_vars(environ) | ({families.ENV: environ[families.ENV]} if environ.get(families.ENV) else {})
    passed |= {k: environ[k] for k in (*MLFLOW_CLIENT_WAIT, *MLFLOW_CLIENT_TLS) if environ.get(k)}
    injected = environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR")
    if injected and passed:
        submitted = (json.loads(injected).get("runtime_env") or {}).get("env_vars") or {}
        passed = {k: v for k, v in passed.items() if k not in submitted}
    return passed


def _ray_log_level() -> int:
    """Ray's start-up INFO lines only with ``tmcl --verbose`` (workers/infra/tracking.quiet)."""
    import logging

    from workers.infra.tracking import quiet

    return logging.WARNING if quiet() else logging.INFO


def check_ray_address(address: str, timeout: float = 10.0) -> None:
    """Fail within ``timeout`` when nothing answers at ``address``: a Ray GCS at ``host:port``, or the Ray
    client server of ``ray://host:port``; ``auto`` and ``local`` are left to Ray, another form is refused."""
    import socket
    import urllib.parse

    if address in ("auto", "local"):
        return
    if "://" in address:
        try:
            parts = urllib.parse.urlsplit(address)
            host, port = parts.hostname, parts.port
        except ValueError as e:
            raise ClusterError(f"RAY_ADDRESS={address}: not an address ({e}); use host:port, ray://host:port or "
                               "auto") from None
        if parts.scheme != "ray" or not host or port is None:
            raise ClusterError(f"RAY_ADDRESS={address}: use host:port (a cluster's GCS), ray://host:port (its Ray "
                               "client server) or auto")
        host, port = host, str(port)
    else:
        host, sep, port = address.rpartition(":")
        if not sep or not port.isdigit():
            raise ClusterError(f"RAY_ADDRESS={address}: use host:port (a cluster's GCS), ray://host:port (its Ray "
                               "client server) or auto")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            return
    except OSError as e:
        raise ClusterError(
            f"no Ray cluster answers at RAY_ADDRESS={address} ({e.strerror or e}): start it (`ray start --head`), "
            "fix RAY_ADDRESS, or unset it to run on a new local cluster"
        ) from None


def threading_is_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _terminate(signum, frame) -> None:
    raise Terminated(signum)
