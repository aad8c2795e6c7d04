"""Whether the cluster's head should end itself now: no Ray job running and no worker node up, for
``TMCL_IDLE_STOP_MINUTES`` minutes in a row (the cluster file sets 60; 0 turns the stop off).

The head's host asks this every minute from cron (docker/aws/idle-stop.sh, installed by the head's first
boot) inside Ray's container:

    python -m workers.infra.idle_stop --state /tmp/tmcl-idle-since

It prints one line and exits 0 when the head should stop now (the host then runs ``shutdown -h now``,
which the cluster file's ``InstanceInitiatedShutdownBehavior: terminate`` makes a termination), 1 when
not (in use, idle for less than the limit, or the stop is off), 2 when Ray does not answer (never a
stop: the host script counts those). The state file holds when the cluster was first seen idle; any use
clears it. ``idle(jobs, nodes)`` and ``decide(...)`` are plain functions of what Ray reports, tested
without a cluster (tests/test_idle_stop.py).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ENV = "TMCL_IDLE_STOP_MINUTES"
DEFAULT_MINUTES = 60.0
# Ray's job states (ray.job_submission.JobStatus): a job in one of these is using the cluster
ACTIVE_JOBS = ("PENDING", "RUNNING")


@dataclass(frozen=True)
class Decision:
    stop: bool
    idle_since: float | None  # what the state file holds next (None: cleared)
    line: str


def busy(jobs: list[dict], nodes: list[dict]) -> str | None:
    """What keeps the cluster in use, or None when idle. ``jobs``: Ray's submitted jobs (``status``,
    ``submission_id`` or ``job_id``); ``nodes``: its nodes (``state``, ``is_head_node``), as
    ``ray.util.state.list_nodes`` gives them."""
    running = [j for j in jobs if str(j.get("status", "")).upper() in ACTIVE_JOBS]
    if running:
        names = ", ".join(str(j.get("submission_id") or j.get("job_id") or "?") for j in running[:3])
        return f"{len(running)} job(s) running ({names})"
    workers = [n for n in nodes if str(n.get("state", "ALIVE")).upper() == "ALIVE" and not n.get("is_head_node")]
    if workers:
        return f"{len(workers)} worker node(s) up"
    return None


def minutes_from_env(environ: dict | None = None) -> float:
    """``TMCL_IDLE_STOP_MINUTES`` (default 60; 0 or ``off``: never). A value that is not a number of minutes
    raises ValueError naming it."""
    raw = (os.environ if environ is None else environ).get(ENV, "").strip()
    if not raw:
        return DEFAULT_MINUTES
    if raw.lower() in ("off", "no", "false", "never"):
        return 0.0
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not 0 <= value <= 7 * 24 * 60:
        raise ValueError(f"{ENV}={raw!r}: give minutes between 0 (never stop) and 10080 (a week)")
    return value


def decide(reason: str | None, now: float, idle_since: float | None, minutes: float) -> Decision:
    """``reason``: what ``busy`` found (None: idle); ``idle_since``: when the cluster was first seen idle
    (the state file), or None."""
    if minutes <= 0:
        return Decision(False, None, f"idle stop off ({ENV}=0)")
    if reason is not None:
        return Decision(False, None, f"in use: {reason}")
    since = now if idle_since is None or idle_since > now else idle_since
    idle_min = (now - since) / 60
    if idle_min >= minutes:
        return Decision(True, since, f"idle for {idle_min:.0f} min (no job running, no worker up; limit "
                                     f"{minutes:g} min): stopping the head")
    return Decision(False, since, f"idle for {idle_min:.0f} min of {minutes:g}")


def read_since(path: Path) -> float | None:
    try:
        return float(path.read_text().strip())
    except (OSError, ValueError):
        return None


def write_since(path: Path, since: float | None) -> None:
    if since is None:
        path.unlink(missing_ok=True)
    else:
        path.write_text(f"{since:.0f}\n")


def ray_state(address: str) -> tuple[list[dict], list[dict]]:
    """The submitted jobs and the alive nodes of the Ray cluster whose dashboard is at ``address``."""
    from workers.infra import ray_api

    submitted, alive = ray_api.jobs_and_alive_nodes(address)
    jobs = [{"status": str(getattr(j.status, "value", j.status)), "submission_id": j.submission_id,
             "job_id": j.job_id} for j in submitted]
    nodes = [{"state": n.state, "is_head_node": n.is_head_node, "node_ip": n.node_ip} for n in alive]
    return jobs, nodes


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m workers.infra.idle_stop", description=__doc__.split("\n\n")[0])
    p.add_argument("--state", type=Path, default=Path("/tmp/tmcl-idle-since"),
                   help="where the time the cluster was first seen idle is kept")
    p.add_argument("--address", default="http://127.0.0.1:8265", help="Ray's dashboard on the head")
    p.add_argument("--minutes", type=float, default=None, help=f"overrides {ENV}")
    args = p.parse_args(argv)
    try:
        minutes = args.minutes if args.minutes is not None else minutes_from_env()
    except ValueError as e:
        print(f"idle stop: {e}", flush=True)
        return 1
    if minutes <= 0:
        print(decide(None, time.time(), None, 0).line, flush=True)
        return 1
    try:
        jobs, nodes = ray_state(args.address)
    except Exception as e:  # noqa: BLE001 - Ray not up yet, or restarting: never a reason to stop
        print(f"idle stop: Ray does not answer at {args.address} ({type(e).__name__}: {str(e)[:160]})", flush=True)
        return 2
    d = decide(busy(jobs, nodes), time.time(), read_since(args.state), minutes)
    write_since(args.state, d.idle_since)
    print(f"idle stop: {d.line}", flush=True)
    return 0 if d.stop else 1


if __name__ == "__main__":
    sys.exit(main())
