"""The tracking server of a sweep on a cluster lost mid-trial, for real: a sweep joined to the session's
Ray cluster (``ray start``: the trials run in processes the cluster starts, which do not inherit the sweep
command's environment) logs to a real `mlflow server`, which is SIGKILLed (connections refused) as the
trial is about to log its second iteration, and started again on the same port and store.

- Down for a minute: the trial waits it out (MLflow's client retries for about 4 minutes) and the sweep
  ends as the same sweep without an outage, nothing lost, nothing RUNNING.
- Down for longer than the client retries (told to retry once): the trial fails, Tune's retries fail too,
  the sweep stops with one line naming the server and `tmcl sweep --resume`; with the server back, the
  resume completes it, nothing lost, nothing RUNNING.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest
from mlflow import MlflowClient

from workers.infra import faults

from runs import end_session, start, tmcl
from test_faults import BRIEF_RETRIES, FIT_REL, VARIES, Server, of_fit

pytestmark = [pytest.mark.extended, pytest.mark.runtime]  # three sweeps and a minute of outage: `make test-extended`

SWEEP = ["ablate-heads", "--env", "pendulum", "--preset", "smoke", "--seeds", "1", "--only", "tmcl-H3",
         "--set", "run.iterations=3", "--storage-path", "results"]


def logged(url: str, experiment: str) -> dict:
    """What a sweep left in MLflow: every run's status, the trial's metric histories and artifact files,
    the parent's summary."""
    c = MlflowClient(url)
    runs = c.search_runs([c.get_experiment_by_name(experiment).experiment_id])
    (trial,) = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    (parent,) = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    root = Path(trial.info.artifact_uri)
    return {
        "status": sorted(r.info.status for r in runs),
        "metrics": {k: sorted((m.step, m.value) for m in c.get_metric_history(trial.info.run_id, k))
                    for k in trial.data.metrics if not k.startswith("system/")},
        "artifacts": {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()},
        "parent_artifacts": {a.path for a in c.list_artifacts(parent.info.run_id)},
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory, ray_cluster) -> dict:
    """The same sweep on the same cluster, its server never stopped."""
    d = tmp_path_factory.mktemp("reference")
    server = Server(d)
    server.serve()
    try:
        out = tmcl("sweep", *SWEEP, "--tracking-uri", server.url, cwd=d, env=ray_cluster, timeout=900)
        assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
        return logged(server.url, "sweep-ablate-heads")
    finally:
        server.stop()


def assert_same_sweep(ref: dict, got: dict) -> None:
    assert got["status"] == ref["status"] == ["FINISHED", "FINISHED"]  # nothing left RUNNING
    assert set(got["metrics"]) == set(ref["metrics"])
    for key, ha in ref["metrics"].items():
        hb = got["metrics"][key]
        assert [s for s, _ in hb] == [s for s, _ in ha], key  # once per step, none missing
        if of_fit(key):
            assert [v for _, v in hb] == pytest.approx([v for _, v in ha], rel=FIT_REL), key
        elif not key.startswith(VARIES) and not key.endswith("_seconds"):
            assert hb == ha, key
    assert got["artifacts"] == ref["artifacts"] and {"model/model.pt", "returns.csv"} <= got["artifacts"]
    assert {"summary.csv", "trials.csv"} <= got["parent_artifacts"]


def paused_sweep(tmp_path: Path, server: Server, env: dict):
    """The sweep against ``server``, its trial paused once iteration 1 is checkpointed and nothing of it
    logged (the fault variables reach the trial through the job's runtime env): the process and the flag."""
    flag = tmp_path / "paused"
    proc = start("sweep", *SWEEP, "--tracking-uri", server.url, cwd=tmp_path,
                 env={**env, faults.ENV: "after_checkpoint:1:pause", faults.PAUSE_ENV: str(flag),
                      faults.ONCE_ENV: str(tmp_path / "fired")})
    deadline = time.monotonic() + 600
    while not flag.exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()[-3000:]
        time.sleep(0.2)
    return proc, flag


def test_a_sweeps_tracking_server_down_for_a_minute_loses_nothing(tmp_path, reference, ray_cluster):
    server = Server(tmp_path)
    server.serve()
    proc, flag = paused_sweep(tmp_path, server, ray_cluster)
    try:
        server.down_under(proc, flag, seconds=60)  # the sweep waits, it does not give up
        out, _ = proc.communicate(timeout=900)
        assert proc.returncode == 0, out[-4000:]
        assert_same_sweep(reference, logged(server.url, "sweep-ablate-heads"))
    finally:
        end_session(proc.pid)
        server.stop()


def test_a_sweeps_tracking_outage_past_the_clients_retries_stops_it_and_resume_completes_it(
        tmp_path, reference, ray_cluster):
    """MLflow's client told to retry once, in the sweep command's environment only: the trial on the
    cluster must wait as briefly (the job's runtime env carries the setting), fail, and be retried by Tune
    into the same outage; the sweep then stops with one line, exit 2, no traceback."""
    server = Server(tmp_path)
    server.serve()
    proc, flag = paused_sweep(tmp_path, server, {**ray_cluster, **BRIEF_RETRIES})
    try:
        server.down_under(proc, flag)
        out, _ = proc.communicate(timeout=900)
    finally:
        end_session(proc.pid)
    assert proc.returncode == 2, out[-4000:]
    assert f"the tracking server {server.url} did not answer" in out, out[-4000:]
    # the sweep's own end: one line (Tune's log above it shows the trial's failed attempts, as it does any)
    assert "tmcl sweep: error:" in out and "Traceback" not in out.split("tmcl sweep: error:")[-1], out[-4000:]
    resume = re.search(r"`tmcl sweep --resume (\S+)` completes it", out)
    assert resume, out[-4000:]
    try:
        server.serve()
        again = tmcl("sweep", "--resume", resume.group(1), cwd=tmp_path, env=ray_cluster, timeout=900)
        assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
        assert_same_sweep(reference, logged(server.url, "sweep-ablate-heads"))
    finally:
        server.stop()
