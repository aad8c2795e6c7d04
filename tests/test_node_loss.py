"""A node lost in the middle of a run, for real: a Ray head on 127.0.0.1 and worker nodes on 127.0.0.2 and
127.0.0.3 (loopback addresses of one host, so that each node's processes can be told apart by the address
on their command lines), one node SIGKILLed with everything Ray runs on it while a rollout worker there is
halfway through a chunk, and a fresh node joining afterwards, as an autoscaler replaces a lost instance.
The run goes on, its lost chunks collected again on the new node, and ends as the uninterrupted run of the
same seed did (``test_faults.assert_same_run``). A sweep that loses the node of one of its trials retries
that trial from its checkpoint on a node still there."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import pandas as pd
import psutil
import pytest
from mlflow import MlflowClient

from workers.infra import faults

from procs import flags, kill_all, mlflow_server, node_ports, ray_start, with_marker
from runs import end_session, only_run, start, tmcl
from test_faults import FIT_REL, RUN, VARIES, assert_same_run, of_fit, reference  # noqa: F401 - the fixture

pytestmark = [pytest.mark.extended, pytest.mark.runtime]  # a head and two worker nodes on 2 cores, past CI's time: `make test-extended`


class Cluster:
    """A head on 127.0.0.1 (1 CPU) and worker nodes added and lost on other loopback addresses."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
        self.env.pop("RAY_ADDRESS", None)
        (self.head,) = node_ports(("--port", "--ray-client-server-port"))
        ray_start(["--head", "--node-ip-address", "127.0.0.1", *flags(self.head), "--num-cpus", "1",
                   "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={tmp}"], self.env)
        self.address = f"127.0.0.1:{self.head['--port']}"

    def add(self, ip: str, cpus: int) -> None:
        (ports,) = node_ports(())
        ray_start(["--address", self.address, "--node-ip-address", ip, *flags(ports), "--num-cpus", str(cpus),
                   "--disable-usage-stats"], self.env)

    def processes(self, ip: str) -> list[psutil.Process]:
        """Every process of the node at ``ip``: those naming its address (its raylet, its agents, its log
        monitor) and everything below them (the workers Ray starts, which it retitles ``ray::<Class>``)."""
        own = [p for p in psutil.process_iter() if _names(p, ip)]
        below = [c for p in own for c in _children(p)]
        return list({p.pid: p for p in own + below}.values())

    def lose(self, ip: str) -> None:
        """The node at ``ip`` gone at once, as a machine that loses power: SIGKILL to all its processes."""
        procs = self.processes(ip)
        assert any(_names(p, "raylet") for p in procs), f"no raylet of {ip} found"
        kill_all(procs)

    def stop(self) -> None:
        kill_all(with_marker(str(self.tmp)) + self.processes("127.0.0.2") + self.processes("127.0.0.3"))


def _names(p: psutil.Process, text: str) -> bool:
    try:
        return any(text in part for part in p.cmdline())
    except psutil.Error:
        return False


def _children(p: psutil.Process) -> list[psutil.Process]:
    try:
        return p.children(recursive=True)
    except psutil.Error:
        return []


@pytest.fixture
def cluster():
    tmp = Path(tempfile.mkdtemp(prefix="tmcln-", dir="/tmp"))  # short: Ray's socket paths have a limit
    c = None
    try:
        c = Cluster(tmp)
        yield c
    finally:
        if c is not None:
            c.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def wait_for(path: Path, proc, timeout: float = 300) -> str:
    """The text of ``path`` once the run creates it (the pause fault point has been reached)."""
    deadline = time.monotonic() + timeout
    while not path.exists() or not path.read_text():
        assert proc.poll() is None, proc.stdout.read()[-3000:]
        assert time.monotonic() < deadline, f"{path} not created within {timeout} s"
        time.sleep(0.1)
    return path.read_text()


def lose_the_paused_node(cluster: Cluster, proc, pause: Path, ips: list[str], then=lambda: None) -> str:
    """Once the run ``proc`` pauses (fault action ``pause``), lose the node among ``ips`` that its paused
    process runs on, call ``then`` (e.g. a new node joins), and let the run go on to its end; returns what it
    printed. Whatever it started in its session is ended afterwards."""
    try:
        paused = int(wait_for(pause, proc))
        lost = next((ip for ip in ips if paused in {p.pid for p in cluster.processes(ip)}), None)
        assert lost is not None, f"the paused process {paused} is on none of the nodes {ips}"
        cluster.lose(lost)
        assert not psutil.pid_exists(paused)
        then()
        pause.unlink(missing_ok=True)
        out, _ = proc.communicate(timeout=900)
    finally:
        end_session(proc.pid)
    return out


def test_a_lost_node_is_survived_when_a_new_one_joins(tmp_path, reference, cluster):  # noqa: F811
    # the learner (1 CPU) on the head, which has 1; both rollout workers (1 CPU each) on the 2-CPU node .2
    cluster.add("127.0.0.2", 2)
    pause = tmp_path / "paused"
    env = {"RAY_ADDRESS": cluster.address, "TMCL_RESOURCE_WAIT_S": "0", faults.ENV: "worker_mid_chunk:1:pause",
           faults.ONCE_ENV: str(tmp_path / "fired"), faults.PAUSE_ENV: str(pause)}
    proc = start("train", *RUN, "--set", "run.num_workers=2", "--set", "run.learner_cpus=1",
                 "--set", "run.worker_cpus=1", cwd=tmp_path, env=env)
    # both workers and their chunks gone with node .2; the head alone has no CPU for them; the replacement
    # node .3 joins, and Ray restarts the workers there
    out = lose_the_paused_node(cluster, proc, pause, ["127.0.0.2"], then=lambda: cluster.add("127.0.0.3", 2))
    assert proc.returncode == 0, out[-3000:]
    assert "fault point worker_mid_chunk:1: pause" in out
    assert "collecting its chunk again" in out
    assert_same_run(reference, tmp_path)
    c, run = only_run(tmp_path)
    assert max(m.value for m in c.get_metric_history(run.info.run_id, "worker/restarts")) >= 1


SWEEP = ["ablate-heads", "--env", "pendulum", "--preset", "smoke", "--seeds", "1", "--set", "run.iterations=4",
         "--set", "run.episode_len=60", "--set", "plan.candidates=32", "--storage-path", "results"]


def test_a_node_lost_mid_sweep_retries_its_trial_on_a_node_still_there(tmp_path, cluster):
    """Two trials at a time, one on each of two worker nodes (a trial packs its learner and workers on one
    node: 2 CPUs each, the head has none); the node of trial H=3 is lost while that trial is paused after
    its second fit. Tune retries the trial from its last checkpoint on the node still there, in its own
    MLflow run, which ends as the same trial run alone without a fault; H=2 is undisturbed; the parent's
    summary is complete and nothing is left RUNNING."""
    pause = tmp_path / "paused"
    cluster.add("127.0.0.2", 2)
    cluster.add("127.0.0.3", 2)
    # the fault variables only in the sweep command's environment: the job's runtime env takes them to the
    # trials on the nodes (workers.infra.ray_session.job_env_vars); only trial H=3 pauses, once
    env = {"RAY_ADDRESS": cluster.address, faults.ENV: "after_fit:1:pause", faults.WHERE_ENV: "model.num_heads=3",
           faults.ONCE_ENV: str(tmp_path / "fired"), faults.PAUSE_ENV: str(pause)}
    assert not any(k.startswith("TMCL_FAULT") for k in cluster.env)  # the nodes start without them
    with mlflow_server(tmp_path / "mlflow.db", "--artifacts-destination", str(tmp_path / "artifacts")) as url:
        proc = start("sweep", *SWEEP, "--only", "tmcl-H2,tmcl-H3", "--max-concurrent", "2", "--tracking-uri", url,
                     cwd=tmp_path, env=env)
        # the trial's process goes with its node: only a retry can finish trial H=3
        out = lose_the_paused_node(cluster, proc, pause, ["127.0.0.2", "127.0.0.3"])
        assert proc.returncode == 0, out[-4000:]
        assert "fault point after_fit:1: pause" in out
        # the reference: trial H=3 alone, uninterrupted, on the same cluster (its node still there)
        ref = tmcl("sweep", *SWEEP, "--only", "tmcl-H3", "--experiment", "reference", "--tracking-uri", url,
                   cwd=tmp_path, env={"RAY_ADDRESS": cluster.address}, timeout=900)
        assert ref.returncode == 0, ref.stderr[-4000:]
        c = MlflowClient(url)
        runs = c.search_runs([c.get_experiment_by_name("sweep-ablate-heads").experiment_id])
        parent = next(r for r in runs if "mlflow.parentRunId" not in r.data.tags)
        children = {r.data.params["swept.model.num_heads"]: r for r in runs if "mlflow.parentRunId" in r.data.tags}
        assert sorted(children) == ["2", "3"] and len(runs) == 3  # the retried trial continued its own run
        assert all(r.info.status == "FINISHED" for r in runs), [(r.info.run_name, r.info.status) for r in runs]
        trials = pd.read_csv(c.download_artifacts(parent.info.run_id, "trials.csv", str(tmp_path)))
        assert sorted(trials["variant"]) == ["tmcl model.num_heads=2", "tmcl model.num_heads=3"]
        assert (trials["iterations"] == 4).all()
        assert trials["error"].isna().all()  # the sweep's summary is whole: both trials, every iteration
        (reference,) = [r for r in c.search_runs([c.get_experiment_by_name("reference").experiment_id])
                        if "mlflow.parentRunId" in r.data.tags]
        cut = children["3"]
        def compared(k: str) -> bool:  # not wall-clock times (the reference's own, e.g. ref/*_seconds)
            return not k.startswith(VARIES) and not k.endswith("_seconds")

        keys = {k for k in reference.data.metrics if compared(k)}
        assert {k for k in cut.data.metrics if compared(k)} == keys
        for key in keys:
            ha = sorted((m.step, m.value) for m in c.get_metric_history(reference.info.run_id, key))
            hb = sorted((m.step, m.value) for m in c.get_metric_history(cut.info.run_id, key))
            assert [s for s, _ in hb] == [s for s, _ in ha], key  # once per step, none missing
            if of_fit(key):
                assert [v for _, v in hb] == pytest.approx([v for _, v in ha], rel=FIT_REL), key
            else:
                assert hb == ha, key
