"""`ray job submit` for real: a Ray head on 127.0.0.1 and a second node joining it, an `mlflow server`,
a smoke sweep submitted as a job with the cluster's token; everything started is stopped by PID."""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mlflow
import psutil
import pytest

from procs import flags, kill_all, node_ports, ray_start, with_marker

# slow: the two-node cluster and its server take ~40 s to start on 2 cores and the submitted sweep ~100 s,
# which the default suite's 20 minutes cannot spare
pytestmark = [pytest.mark.slow, pytest.mark.runtime]

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent



def wait_http(url: str, timeout: float) -> None:
    import urllib.error
    import urllib.request

    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except urllib.error.HTTPError:
            return  # it answers (the Ray dashboard says 401 without the token)
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(f"{url} did not answer within {timeout} s")


@pytest.fixture(scope="module")
def cluster():
    """A two-node Ray cluster and an MLflow server, all on 127.0.0.1, shared by this module's tests (each
    start costs ~50 s on 2 cores; none of the tests changes what the others see); torn down by PID."""
    tmp = Path(tempfile.mkdtemp(prefix="tmclj-", dir="/tmp"))  # short: Ray's socket paths have a limit
    ray_tmp = tmp / "ray"
    token = secrets.token_hex(32)
    env = {**os.environ, "RAY_AUTH_TOKEN": token, "PATH": f"{BIN}:{os.environ['PATH']}",
           "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    env.pop("MLFLOW_TRACKING_URI", None)
    # two nodes on one host: each node's agents need ports of their own; all chosen at once, none twice
    head, worker = node_ports(("--port", "--dashboard-port", "--ray-client-server-port", "mlflow"), ())
    gcs, dash, mlf = head["--port"], head["--dashboard-port"], head["mlflow"]
    mlflow_proc = None
    try:
        ray_start(["--node-ip-address", "127.0.0.1", "--disable-usage-stats", "--head", *flags(head),
                   "--dashboard-host", "127.0.0.1", "--num-cpus", "1", f"--temp-dir={ray_tmp}"], env)
        ray_start(["--node-ip-address", "127.0.0.1", "--disable-usage-stats", *flags(worker),
                   "--address", f"127.0.0.1:{gcs}", "--num-cpus", "2"], env)
        mlflow_proc = subprocess.Popen(
            [str(BIN / "mlflow"), "server", "--host", "127.0.0.1", "--port", str(mlf), "--workers", "1",
             "--backend-store-uri", f"sqlite:///{tmp / 'mlflow.db'}", "--artifacts-destination", str(tmp / "art")],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )
        wait_http(f"http://127.0.0.1:{mlf}/health", 180)  # loaded machines: minutes
        wait_http(f"http://127.0.0.1:{dash}/api/version", 180)
        yield {"tmp": tmp, "env": env, "dashboard": f"http://127.0.0.1:{dash}", "mlflow": f"http://127.0.0.1:{mlf}",
               "gcs": f"127.0.0.1:{gcs}"}
    finally:
        started = with_marker(str(ray_tmp))  # every process of this cluster names its temp dir
        if mlflow_proc is not None and mlflow_proc.poll() is None:
            server = psutil.Process(mlflow_proc.pid)
            started += [server, *server.children(recursive=True)]
        kill_all(started)
        shutil.rmtree(tmp, ignore_errors=True)


def test_smoke_sweep_submitted_as_a_job(cluster):
    # the README's command: the checked-in runtime environment (with the checkout's commit), from the root
    env_json = subprocess.run([sys.executable, "-m", "workers.infra.runtime_env"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout
    cmd = [str(BIN / "ray"), "job", "submit", "--address", cluster["dashboard"], "--runtime-env-json", env_json, "--",
           "tmcl", "sweep", "ablate-heads", "--env", "pendulum", "--preset", "smoke", "--seeds", "1",
           "--tracking-uri", cluster["mlflow"], "--storage-path", str(cluster["tmp"] / "results"),
           # three trials at a time, one on the head and two on the second node (by default a trial takes
           # two CPUs, which only the second node has: one trial at a time, 189 s on 2 cores against 103)
           "--max-concurrent", "3"]
    for _ in range(30):  # the job agent of a fresh head takes a few seconds to register
        out = subprocess.run(cmd, cwd=ROOT, env=cluster["env"], capture_output=True, text=True, timeout=900)
        if "No available agent to submit job" not in out.stdout + out.stderr:
            break
        time.sleep(2)
    text = out.stdout + out.stderr
    assert out.returncode == 0, "\n".join(line for line in text.splitlines() if "packaging.py" not in line)[-6000:]
    assert "succeeded" in text.lower()
    c = mlflow.MlflowClient(cluster["mlflow"])
    exp = c.get_experiment_by_name("sweep-ablate-heads")
    runs = c.search_runs([exp.experiment_id])
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(runs) == 6 and len(children) == 5
    assert all(r.info.status == "FINISHED" for r in runs)
    assert all(len(c.get_metric_history(r.info.run_id, "test/return")) == 2 for r in children)
    assert sorted(r.info.run_name for r in children) == [f"tmcl-H{h}-pendulum-s0" for h in (2, 3, 4, 5, 8)]
    # the code that ran is the code submitted: tmcl imported from Ray's upload, not from this checkout
    # (installed here in editable mode), and the commit of the submitted tree
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    for r in runs:
        tags = r.data.tags
        assert tags.get("mlflow.source.git.commit") == head, tags
        package = Path(tags["tmcl.package_dir"])
        assert package.name == "tmcl" and "runtime_resources" in package.parts and ROOT not in package.parents
        assert str(cluster["tmp"]) in tags["tmcl.package_dir"]  # under this cluster's temp dir
        assert tags["versions.torch"] and tags["versions.ray"] and tags["versions.mlflow"] and tags["versions.tmcl"]


def test_a_sqlite_store_is_refused_on_a_cluster_of_several_nodes(cluster, tmp_path):
    from runs import tmcl

    address = cluster["gcs"]
    out = tmcl("sweep", "ablate-heads", "--env", "pendulum", "--preset", "smoke", "--seeds", "1", cwd=tmp_path,
               timeout=120, env={**{k: v for k, v in cluster["env"].items() if k.startswith("RAY_AUTH")},
                                 "RAY_ADDRESS": address})
    assert out.returncode == 2, out.stderr[-3000:]
    assert "is a file on this machine, but this Ray cluster has 2 nodes" in out.stderr
    assert "--tracking-uri http://<host>:5000" in out.stderr and "Traceback" not in out.stderr
    assert not list(tmp_path.glob("results/sweeps/*"))


def test_submit_without_the_token_is_refused(cluster):
    env = {k: v for k, v in cluster["env"].items() if not k.startswith("RAY_AUTH")}
    env["HOME"] = str(cluster["tmp"])  # no ~/.ray/auth_token to fall back on
    submit = [str(BIN / "ray"), "job", "submit", "--address", cluster["dashboard"], "--", "true"]
    out = subprocess.run(submit, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert "AuthenticationError: Token authentication is enabled on this client, but it has no token" in out.stderr
    # a wrong token reaches the dashboard, which refuses it
    out = subprocess.run(submit, env={**env, "RAY_AUTH_TOKEN": secrets.token_hex(32)}, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode != 0
    assert "Authentication failed: Forbidden: Invalid authentication token" in out.stderr
    # and so does the job API itself, to a request with no token at all
    import urllib.error
    import urllib.request

    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"{cluster['dashboard']}/api/jobs/", timeout=30)
    assert e.value.code == 401


def test_ray_job_stop_ends_a_sweep_with_its_runs_killed(cluster, monkeypatch):
    """`ray job stop` on a sweep whose trial hangs after its first checkpoint: Ray's SIGTERM ends it as
    Ctrl-C does within the stop wait the runtime environment sets (Ray's own 3 s would SIGKILL it first),
    so the parent and the trial's run are KILLED, not left RUNNING, and none of the job's actors is left."""
    import json

    from ray.job_submission import JobStatus, JobSubmissionClient

    env = json.loads(subprocess.run([sys.executable, "-m", "workers.infra.runtime_env"], cwd=ROOT, capture_output=True,
                                    text=True, check=True).stdout)
    env["env_vars"].update({"TMCL_FAULT": "after_collect:1:hang"})
    experiment = "job-stop"
    for k, v in cluster["env"].items():
        if k.startswith("RAY_AUTH"):
            monkeypatch.setenv(k, v)
    client = JobSubmissionClient(cluster["dashboard"])
    job = client.submit_job(
        entrypoint=f"tmcl sweep ablate-heads --only tmcl-H2 --env pendulum --preset smoke --seeds 1 "
                   f"--set run.iterations=3 --experiment {experiment} --tracking-uri {cluster['mlflow']} "
                   f"--storage-path {cluster['tmp'] / 'results-stop'}",
        runtime_env=env)
    deadline = time.monotonic() + 600
    while "fault point after_collect:1: hang" not in client.get_job_logs(job):  # the trial hangs now
        assert client.get_job_status(job) in (JobStatus.PENDING, JobStatus.RUNNING), client.get_job_logs(job)[-4000:]
        assert time.monotonic() < deadline, client.get_job_logs(job)[-4000:]
        time.sleep(1)
    client.stop_job(job)
    while client.get_job_status(job) not in (JobStatus.STOPPED, JobStatus.FAILED, JobStatus.SUCCEEDED):
        time.sleep(1)
    logs = client.get_job_logs(job)
    assert client.get_job_status(job) == JobStatus.STOPPED
    assert "interrupted; continue it with `tmcl sweep --resume" in logs, logs[-4000:]
    c = mlflow.MlflowClient(cluster["mlflow"])
    runs = c.search_runs([c.get_experiment_by_name(experiment).experiment_id])
    parent = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(parent) == 1 and len(children) == 1
    assert parent[0].info.status == "KILLED" and parent[0].data.tags["interrupted"] == "SIGTERM"
    assert children[0].info.status == "KILLED"
    from ray.util.state import list_actors

    alive = list_actors(address=cluster["dashboard"], filters=[("state", "=", "ALIVE")], raise_on_missing_output=False)
    assert not [a for a in alive if a.ray_namespace != "SUPERVISOR_ACTOR_RAY_NAMESPACE"], alive
