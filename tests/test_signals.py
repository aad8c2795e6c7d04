"""One way to end on a signal (issue 48, item 4): SIGTERM and SIGHUP at every phase of a command (before Ray,
during Ray's own start, in a step, in the report) end it as Ctrl-C does: one line, exit 128 + signal, the
MLflow run KILLED where one exists, nothing it started alive 2 s later. Real signals to real `tmcl` processes;
each waits for an observable moment (a fault point's pause file, Ray's first process, a printed line)."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import psutil
import pytest

from workers.infra import faults

from runs import end_session, only_run, start

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ("--env", "pendulum", "--method", "tmcl", "--preset", "smoke", "--no-progress")
SIGNALS = [pytest.param(signal.SIGTERM, id="SIGTERM"), pytest.param(signal.SIGHUP, id="SIGHUP")]


def _ended(proc, sig: int, timeout: float = 120) -> str:
    """Send ``sig``, wait for the command to exit, check its exit and that its session is empty within 2 s."""
    proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=timeout)
        _, alive = psutil.wait_procs(_session(proc.pid), timeout=2)
        assert not alive, [p.cmdline() for p in alive]
    finally:
        end_session(proc.pid)
    assert proc.returncode == 128 + sig, out[-3000:]
    lines = out.strip().splitlines()
    assert "Traceback" not in out and "KeyboardInterrupt" not in out, out[-3000:]
    assert f"interrupted by {signal.Signals(sig).name}" in lines[-1], out[-3000:]
    return out


def _session(sid: int) -> list[psutil.Process]:
    from runs import session_processes

    return [p for p in session_processes(sid) if p.pid != sid]


def _wait_for(predicate, what: str, timeout: float = 120):
    """Poll an observable condition (not a fixed sleep) until it holds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        found = predicate()
        if found:
            return found
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.slow  # each case starts a command of its own (and Ray's own start): ~1 min apiece on 2 cores
@pytest.mark.runtime
@pytest.mark.parametrize("sig", SIGNALS)
def test_a_signal_before_ray_ends_train_with_one_line_and_leaves_no_run_dir(tmp_path, sig):
    flag = tmp_path / "paused"
    proc = start("train", *SMOKE, "--run-dir", "run", cwd=tmp_path,
                 env={faults.ENV: "before_ray:0:pause", faults.PAUSE_ENV: str(flag)})
    _wait_for(flag.exists, "the before_ray pause")
    _ended(proc, sig)
    assert not (tmp_path / "run").exists() and not (tmp_path / "mlflow.db").exists()


@pytest.mark.slow
@pytest.mark.runtime
@pytest.mark.parametrize("sig", SIGNALS)
def test_a_signal_during_rays_start_stops_every_ray_process(tmp_path, sig):
    proc = start("train", *SMOKE, "--run-dir", "run", cwd=tmp_path)

    def ray_started():
        try:
            return [p for p in psutil.Process(proc.pid).children(recursive=True)
                    if "gcs_server" in " ".join(p.cmdline()) or "raylet" in " ".join(p.cmdline())]
        except psutil.Error:
            return []

    _wait_for(ray_started, "Ray's first processes")
    _ended(proc, sig)
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
@pytest.mark.runtime
@pytest.mark.parametrize("sig", SIGNALS)
def test_a_signal_in_a_step_ends_the_run_killed(tmp_path, sig):
    flag = tmp_path / "paused"
    proc = start("train", *SMOKE, "--run-dir", "run", cwd=tmp_path,
                 env={faults.ENV: "after_fit:0:pause", faults.PAUSE_ENV: str(flag)})
    _wait_for(flag.exists, "the after_fit pause")
    out = _ended(proc, sig)
    assert "continue it with `tmcl resume RUN_DIR`" in out.strip().splitlines()[-1]
    _, run = only_run(tmp_path)
    assert run.info.status == "KILLED"



@pytest.mark.slow
@pytest.mark.runtime
@pytest.mark.parametrize("sig", SIGNALS)
def test_a_signal_in_the_report_ends_it_alike_and_leaves_no_report(tmp_path, sig):
    # a real report, rebuilt from a committed study's CSV files (no store needed)
    out_dir = tmp_path / "report"
    proc = start("report", "--from-csv", str(ROOT / "docs" / "results" / "cpu-study"), "--out", str(out_dir),
                 cwd=tmp_path)
    for line in proc.stdout:
        if "[report] 1/6" in line:
            break
    _ended(proc, sig)
    assert not (out_dir / "report.html").exists()


def test_ctrl_c_keeps_its_own_line_and_exit():
    # a unit of the CLI's handling: Terminated is a KeyboardInterrupt with its signal
    from workers.infra.ray_session import Terminated

    e = Terminated(signal.SIGHUP)
    assert isinstance(e, KeyboardInterrupt) and e.signum == signal.SIGHUP and str(e) == "SIGHUP"
