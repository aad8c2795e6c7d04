"""Named fault points: a process kills itself, hangs or diverges at a chosen moment (for developers'
tests of the runtime's recovery; off unless ``TMCL_FAULT`` is set).

``TMCL_FAULT="<point>:<iteration>[:<action>]"``, e.g. ``after_fit:1`` or ``worker_mid_chunk:1:hang``; several,
comma separated, each fire at their own point (``after_checkpoint:1:pause,after_outage:0:pause``).
Actions: ``kill`` (SIGKILL, the default: nothing is cleaned up, as after a power cut or the OOM killer),
``hang`` (sleep until killed; a signal still ends it), ``diverge`` (``learner_fit`` only: the fit of that
iteration runs with a learning rate of 1e12 and diverges for real), ``fill`` (fill the filesystem that holds
``TMCL_FAULT_FILL=<path>`` with that file, to the last byte, and go on: the next write there meets a full
disk for real), ``pause`` (create ``TMCL_FAULT_PAUSE=<path>`` holding this process's PID, and wait until it
is removed: a test does something at that moment, e.g. stops the tracking server or loses this process's
node, then lets the run go on).
``TMCL_FAULT_ONCE=<path>``: fire only in the first process that creates ``<path>``, so a restarted actor
or a retried trial runs normally afterwards (without it, every process that reaches the point fires).
``TMCL_FAULT_WHERE=<key>=<value>``: the driver points fire only in an experiment whose config has that
value (e.g. ``model.num_heads=3``: one trial of a sweep; the others run through).

The points, in the order of one iteration (docs/developing.md lists them with what each exercises):
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Mapping
from dataclasses import dataclass

from workers.errors import FaultSpecError

ENV, ONCE_ENV, WHERE_ENV, FILL_ENV, PAUSE_ENV = (
    "TMCL_FAULT", "TMCL_FAULT_ONCE", "TMCL_FAULT_WHERE", "TMCL_FAULT_FILL", "TMCL_FAULT_PAUSE")
_config: dict = {}  # the flat config of the experiment this process drives (set_config), for TMCL_FAULT_WHERE

POINTS = {
    "before_mlflow_run": "driver (train): run.json is written, its MLflow run not yet created (iteration 0)",
    "after_mlflow_run": "driver (train): the MLflow run exists, run.json does not yet name it (iteration 0)",
    "before_ray": "driver (train, resume, sweep): the command's checks are done, Ray not started (iteration 0)",
    "after_collect": "driver: the iteration's training episodes are in the learner's store, not fitted",
    "after_fit": "driver: the model is fitted, nothing evaluated or saved",
    "mid_checkpoint": "driver: the checkpoint's temp file is written and synced, not renamed",
    "after_checkpoint": "driver: latest.pt is the new iteration, no metric of it logged",
    "after_metrics": "driver: the iteration's metrics are logged, not its artifacts",
    "after_artifacts": "driver: the iteration is logged completely (the next one not started)",
    "worker_mid_chunk": "rollout worker: halfway through a chunk of the iteration's training episodes",
    "learner_fit": "learner: in the fit of the iteration (action diverge)",
    "sweep_after_trial": "sweep driver: the trial numbered <iteration> (from 0, in completion order) has ended",
    "after_outage": "driver: a tracking outage stopped the run, its process about to exit (iteration 0 always)",
}
# the points of one experiment's iteration (the resume matrix kills at each)
ITERATION_POINTS = ("after_collect", "after_fit", "mid_checkpoint", "after_checkpoint", "after_metrics",
                    "after_artifacts", "worker_mid_chunk")
ACTIONS = ("kill", "hang", "diverge", "fill", "pause")




@dataclass(frozen=True)
class Fault:
    point: str
    iteration: int
    action: str = "kill"


def parse(text: str) -> Fault:
    parts = text.split(":")
    if len(parts) not in (2, 3) or parts[0] not in POINTS or not parts[1].isdigit():
        raise FaultSpecError(
            f"{ENV}={text!r}: expected <point>:<iteration>[:<action>], point one of {', '.join(POINTS)}"
        )
    action = parts[2] if len(parts) == 3 else "kill"
    if action not in ACTIONS or (action == "diverge") != (parts[0] == "learner_fit"):
        raise FaultSpecError(f"{ENV}={text!r}: action {action!r} does not apply to {parts[0]} "
                             f"(kill, hang, fill or pause; diverge only at learner_fit)")
    if action == "fill" and not os.environ.get(FILL_ENV):
        raise FaultSpecError(f"{ENV}={text!r}: the fill action needs {FILL_ENV}=<a file on the disk to fill>")
    if action == "pause" and not os.environ.get(PAUSE_ENV):
        raise FaultSpecError(f"{ENV}={text!r}: the pause action needs {PAUSE_ENV}=<a file to create and wait on>")
    return Fault(parts[0], int(parts[1]), action)


def active() -> Fault | None:
    """The first fault ``TMCL_FAULT`` names (several, comma separated, fire each at its own point), or None."""
    found = all_active()
    return found[0] if found else None


def all_active() -> tuple[Fault, ...]:
    text = os.environ.get(ENV)
    return tuple(parse(part) for part in text.split(",")) if text else ()


def env_vars(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The fault variables of this process (or of ``environ``), for the actors it starts (empty when off)."""
    environ = os.environ if environ is None else environ
    return {k: environ[k] for k in (ENV, ONCE_ENV, WHERE_ENV, FILL_ENV, PAUSE_ENV) if environ.get(k)}


def set_config(flat: dict) -> None:
    """The flat config of the experiment this process drives now (``TMCL_FAULT_WHERE``)."""
    global _config
    _config = dict(flat)


def due(point: str, iteration: int) -> Fault | None:
    """The fault to act on at ``point`` of ``iteration`` (claiming ``TMCL_FAULT_ONCE``), or None."""
    fault = next((f for f in all_active() if f.point == point and f.iteration == iteration), None)
    if fault is None:
        return None
    where = os.environ.get(WHERE_ENV)
    if where:
        key, _, value = where.partition("=")
        if key not in _config or str(_config[key]) != value:
            return None
    once = os.environ.get(ONCE_ENV)
    if once:
        try:
            os.close(os.open(once, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return None
    return fault


def hit(point: str, iteration: int) -> None:
    """Kill or hang this process here if ``TMCL_FAULT`` names this point and iteration."""
    fault = due(point, iteration)
    if fault is None:
        return
    print(f"[tmcl] fault point {point}:{iteration}: {fault.action} (TMCL_FAULT)", flush=True)
    if fault.action == "fill":
        fill(os.environ[FILL_ENV])
        return
    if fault.action == "pause":
        flag = os.environ[PAUSE_ENV]
        with open(flag, "w") as f:  # its PID: a test can find this process (and the node it runs on)
            f.write(str(os.getpid()))
        while os.path.exists(flag):
            time.sleep(0.05)
        return
    if fault.action == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    while True:  # hang; a signal handler (SIGTERM, Ctrl-C) still ends the process
        time.sleep(0.2)


def fill(path: str) -> None:
    """Write ``path`` until its filesystem has no byte left (ENOSPC or EDQUOT), in ever smaller blocks."""
    import errno

    with open(path, "ab", buffering=0) as f:
        for block in (1 << 20, 1 << 14, 1 << 8, 1):
            data = bytes(block)
            try:
                while True:
                    f.write(data)
            except OSError as e:
                if e.errno not in (errno.ENOSPC, errno.EDQUOT):
                    raise
        try:
            os.fsync(f.fileno())
        except OSError:
            pass


__doc__ += "".join(f"\n- ``{k}``: {v}" for k, v in POINTS.items()) + "\n"
