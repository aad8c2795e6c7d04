"""Sweeps and jobs on a cluster: the pieces that need no cluster (storage URIs, CPUs per concurrent
trial, the store a cluster can use, provenance), and the tracking check against a real mlflow server
that refuses this client's Host header. (Concurrent trials through the sweep's own server:
tests/test_sweeps.py; a two-node cluster and `ray job submit`: tests/test_job_submit.py; PostgreSQL:
test_concurrent_sweep_on_postgresql, slow.)"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sweeps import runner
from tmcl import config
from tmcl.sweeps import SWEEPS
from workers.infra import provenance
from workers.infra import resources as res
from workers.infra.tracking import TrackingError, check_reachable

from runs import tmcl

ROOT = Path(__file__).resolve().parents[1]


def test_storage_uris_pass_unchanged_and_local_paths_are_resolved(tmp_path, monkeypatch):
    assert runner.storage_root("s3://bucket/tmcl") == "s3://bucket/tmcl"
    assert runner.storage_root("gs://bucket/a/b/") == "gs://bucket/a/b"
    monkeypatch.chdir(tmp_path)
    assert runner.storage_root("results") == str(tmp_path / "results")
    assert runner.storage_root(None) == str(tmp_path / "results" / "sweeps")
    assert runner._join("s3://bucket/tmcl", "x") == "s3://bucket/tmcl/x"


def test_the_jobs_runtime_env_carries_families_and_faults_but_not_what_a_submitted_job_sets():
    """init_ray gives these to the job's runtime env, so a sweep's trials on a joined cluster see them;
    under `ray job submit` Ray refuses a key that the submitted runtime env already sets."""
    from tmcl import families
    from workers.infra import faults
    from workers.infra.ray_session import job_env_vars

    assert job_env_vars({"PATH": "/bin"}) == {}
    assert job_env_vars({families.ENV: "my_family", faults.ENV: "after_fit:1"}) == {
        families.ENV: "my_family", faults.ENV: "after_fit:1"}
    submitted = json.dumps({"runtime_env": {"env_vars": {families.ENV: "my_family", "OTHER": "1"}}})
    assert job_env_vars({families.ENV: "my_family", faults.ENV: "after_fit:1",
                         "RAY_JOB_CONFIG_JSON_ENV_VAR": submitted}) == {faults.ENV: "after_fit:1"}
    assert job_env_vars({"RAY_JOB_CONFIG_JSON_ENV_VAR": json.dumps({"runtime_env": None})}) == {}
    # how long MLflow's client waits for the tracking server: as the command was told, in every trial
    wait = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "12", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "4"}
    assert job_env_vars({**wait, "MLFLOW_TRACKING_PASSWORD": "secret"}) == wait  # never the credentials
    # and how it verifies an HTTPS server: the trials verify it as the command does
    tls = {"MLFLOW_TRACKING_SERVER_CERT_PATH": "/opt/tmcl/tls/ca.pem"}
    assert job_env_vars({**tls, "MLFLOW_TRACKING_USERNAME": "tmcl-job"}) == tls


def test_free_ports_are_distinct_bindable_and_outside_the_ephemeral_range():
    """Several servers of one cluster are given ports before any binds them: none may be given twice (a Ray
    head once got one port for two agents and failed to start), and none may be in the range the kernel
    hands to outgoing connections, which another process could take before the server binds it."""
    import socket

    from sweeps.tracking_server import _ephemeral_start, free_ports

    ports = free_ports(40)
    assert len(set(ports)) == 40
    assert all(20000 <= p < _ephemeral_start() for p in ports)
    for p in ports:
        with socket.socket() as s:
            s.bind(("127.0.0.1", p))


def test_sweep_state_round_trips_through_a_filesystem_uri(tmp_path):
    meta = {"sweep": "compare", "overrides": ["run.num_workers=2"]}
    runner.write_state(f"file://{tmp_path}/sweep", meta)  # pyarrow's filesystem, as for s3:// or gs://
    assert runner.read_state(f"file://{tmp_path}/sweep") == meta
    assert json.loads((tmp_path / "sweep" / runner.STATE_FILE).read_text()) == meta
    assert runner.read_state(f"file://{tmp_path}/nothing") is None


def smoke_run(*sets: str):
    return config.resolve("pendulum", "tmcl", "smoke", 0, list(sets)).run


def test_max_concurrent_splits_the_cpus_between_trials():
    two = res.Cluster(cpus=2, gpus=0, node_cpus=2, node_gpus=0)
    one_each = res.plan(smoke_run(), two, trial=True)
    assert one_each.bundles(1) == [{"CPU": 0.1}, {"CPU": 0.9}, {"CPU": 1.0}]  # one trial at a time
    r = res.plan(smoke_run(), two, trial=True, concurrent=2)
    assert r.bundles(1) == [{"CPU": 0.1}, {"CPU": 0.45}, {"CPU": 0.45}]
    assert 2 * sum(b["CPU"] for b in r.bundles(1)) <= 2
    big = res.Cluster(cpus=64, gpus=0, node_cpus=32, node_gpus=0)
    assert res.plan(smoke_run(), big, trial=True, concurrent=4) == res.plan(smoke_run(), big, trial=True)
    with pytest.raises(res.ResourceError, match="--max-concurrent 40: the cluster's 2 CPUs cannot hold 40 trials"):
        res.plan(smoke_run(), two, trial=True, concurrent=40)


def test_a_file_store_is_refused_on_several_nodes_only():
    one = res.Cluster(cpus=2, gpus=0, node_cpus=2, node_gpus=0, nodes=1)
    three = res.Cluster(cpus=6, gpus=0, node_cpus=2, node_gpus=0, nodes=3)
    runner.check_store("sqlite:////x/mlflow.db", one)
    runner.check_store("http://mlflow:5000", three)
    runner.check_store("postgresql://u:p@db/mlflow", three)
    for uri in ("sqlite:////x/mlflow.db", "file:///x/mlruns"):
        with pytest.raises(TrackingError, match="this Ray cluster has 3 nodes"):
            runner.check_store(uri, three)


def test_tune_sees_the_swept_keys_and_the_seed():
    space = runner.param_space(SWEEPS["ablate-heads"], ["pendulum"], 2)
    assert space["env"] == {"grid_search": ["pendulum"]} and space["seed"] == {"grid_search": [0, 1]}
    assert space["variant"]["grid_search"][1] == {"method": "tmcl", "model.num_heads": 3}
    trials = runner.plan_trials(SWEEPS["ablate-heads"], ["pendulum"], "smoke", 2, [])
    keys = {runner.trial_key(e, v, s) for e in ["pendulum"] for v in space["variant"]["grid_search"] for s in (0, 1)}
    assert keys == {t["key"] for t in trials}  # the grid's product is exactly the plan
    assert sorted(t["name"] for t in trials)[:2] == ["tmcl-H2-pendulum-s0", "tmcl-H2-pendulum-s1"]
    compare = runner.plan_trials(SWEEPS["compare"], ["pendulum"], "smoke", 1, [])
    assert "pets-pendulum-s0" in {t["name"] for t in compare}


def test_provenance_reads_the_commit_without_git(tmp_path):
    repo = tmp_path / "repo"
    (repo / ".git" / "refs" / "heads").mkdir(parents=True)
    sha = "a" * 40
    (repo / ".git" / "HEAD").write_text("ref: refs/heads/main\n")
    (repo / ".git" / "refs" / "heads" / "main").write_text(sha + "\n")
    assert provenance.read_commit(repo) == sha
    (repo / ".git" / "refs" / "heads" / "main").unlink()
    (repo / ".git" / "packed-refs").write_text(f"# pack-refs with: peeled\n{'b' * 40} refs/heads/main\n")
    assert provenance.read_commit(repo) == "b" * 40
    (repo / ".git" / "HEAD").write_text("c" * 40)  # detached
    assert provenance.read_commit(repo) == "c" * 40
    assert provenance.read_commit(tmp_path) is None


def test_every_run_records_its_code():
    tags = provenance.tags()
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # a checkout (CI's clean clone is one)
        assert tags[provenance.COMMIT_TAG] == head.stdout.strip()
    assert tags["tmcl.package_dir"] == str(ROOT / "platform" / "tmcl")
    for lib in ("tmcl", "torch", "ray", "mlflow", "gymnasium", "mujoco"):
        assert tags[f"versions.{lib}"] not in ("", "not installed"), lib


def test_runtime_env_uploads_the_packages_and_names_the_commit():
    out = subprocess.run([sys.executable, "-m", "workers.infra.runtime_env"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    env = json.loads(out.stdout)
    assert "working_dir" not in env  # the packages only: no tests, docs, stores or secrets of the checkout
    # the CLI too: the entrypoint's `tmcl` imports the submitted tmcl_cli, not the image's
    assert [Path(m).relative_to(ROOT).as_posix() for m in env["py_modules"]] == [
        "platform/tmcl", "tmcl_cli", "workers", "sweeps", "dashboards"]
    assert {".git", ".env", ".env.*", "*.env", "*.pem", "*.key", "mlflow.db", "results"} <= set(env["excludes"])
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:
        assert env["env_vars"]["TMCL_GIT_COMMIT"] == head.stdout.strip()
        assert env["env_vars"]["TMCL_GIT_DIRTY"] in ("true", "false")


def test_the_dirty_flag_counts_only_what_the_job_uploads(tmp_path):
    """A change to a file the job does not upload (bench/RESULTS.md, which `make gpu-check` appends to; a
    doc) leaves the runs clean; a change in an uploaded package makes them dirty."""
    import shutil

    from workers.infra import runtime_env

    repo = tmp_path / "repo"
    for part in ("platform/tmcl", "tmcl_cli", "workers", "sweeps", "dashboards"):
        (repo / part).mkdir(parents=True)
        (repo / part / "__init__.py").write_text("")
    (repo / "bench").mkdir()
    (repo / "bench" / "RESULTS.md").write_text("results\n")
    git = lambda *a: subprocess.run(["git", "-C", str(repo), *a], capture_output=True, text=True, check=True)  # noqa: E731
    git("init", "-q")
    git("-c", "user.email=t@t", "-c", "user.name=t", "add", ".")
    git("-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "x")
    assert runtime_env.runtime_env(repo)["env_vars"]["TMCL_GIT_DIRTY"] == "false"
    (repo / "bench" / "RESULTS.md").write_text("results\nmore\n")
    assert runtime_env.runtime_env(repo)["env_vars"]["TMCL_GIT_DIRTY"] == "false"
    (repo / "workers" / "__init__.py").write_text("changed = True\n")
    assert runtime_env.runtime_env(repo)["env_vars"]["TMCL_GIT_DIRTY"] == "true"
    shutil.rmtree(repo)


@pytest.fixture
def strict_server(tmp_path):
    """An mlflow server on 127.0.0.1 that accepts only the Host header ``mlflow.invalid``."""
    from sweeps.tracking_server import api_answers

    from procs import mlflow_server

    with mlflow_server(tmp_path / "srv.db", "--allowed-hosts", "mlflow.invalid") as url:
        assert not api_answers(url)
        yield url


@pytest.mark.runtime
def test_a_server_refusing_our_host_header_is_refused_before_ray_starts(strict_server, tmp_path):
    with pytest.raises(TrackingError, match="refused this client \\(403"):
        check_reachable(strict_server)
    out = tmcl("train", "--env", "pendulum", "--preset", "smoke", "--tracking-uri", strict_server, "--run-dir", "run",
               cwd=tmp_path, timeout=60)
    assert out.returncode == 2, out.stderr[-3000:]
    assert "--allowed-hosts naming the host in this URI as clients send it, port included (127.0.0.1:" in out.stderr
    assert "TMCL_MLFLOW_ALLOWED_HOSTS in docker/.env" in out.stderr
    assert "Ray" not in out.stdout + out.stderr and not (tmp_path / "run").exists()


# ----- a real database: PostgreSQL behind an mlflow server, the layout of docker/compose.yaml ------------
def _pg_bin(name: str) -> str:
    import glob
    import shutil

    found = shutil.which(name) or next(iter(sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))[-1:]), None)
    assert found, f"{name} not found: `make test-slow` installs Debian's postgresql package where it is missing"
    return found


@pytest.fixture
def postgres_mlflow():
    """PostgreSQL on 127.0.0.1 (a private cluster in a temp dir, password auth) and an mlflow server on it
    with 2 workers and an artifact directory; everything stopped and removed after."""
    import os
    import secrets
    import shutil
    import signal
    import tempfile
    import time
    import urllib.request

    from sweeps.tracking_server import free_ports

    root = Path(tempfile.mkdtemp(prefix="tmclpg-", dir="/tmp"))
    password = secrets.token_hex(16)
    run_as: list[str] = []
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root: as its own user (Debian's package makes it)
        import pwd

        user = pwd.getpwnam("postgres")
        os.chown(root, user.pw_uid, user.pw_gid)
        run_as = ["runuser", "-u", "postgres", "--"]
    (root / "pw").write_text(password)
    if run_as:
        os.chown(root / "pw", pwd.getpwnam("postgres").pw_uid, -1)
    port, mlflow_port = free_ports(2)
    data = root / "data"
    server = None
    try:
        subprocess.run([*run_as, _pg_bin("initdb"), "-D", str(data), "-U", "mlflow", f"--pwfile={root / 'pw'}",
                        "--auth=scram-sha-256"], check=True, capture_output=True, timeout=120)
        subprocess.run([*run_as, _pg_bin("pg_ctl"), "-D", str(data), "-l", str(root / "pg.log"), "-w", "-o",
                        f"-p {port} -h 127.0.0.1 -k {root}", "start"], check=True, capture_output=True, timeout=120)
        env = {**os.environ, "PGPASSWORD": password}
        subprocess.run([_pg_bin("createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "mlflow", "mlflow"],
                       env=env, check=True, capture_output=True, timeout=60)
        server = subprocess.Popen(
            [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(mlflow_port),
             "--workers", "2", "--backend-store-uri", f"postgresql://mlflow:{password}@127.0.0.1:{port}/mlflow",
             "--artifacts-destination", str(root / "artifacts")],
            stdout=open(root / "mlflow.log", "wb"), stderr=subprocess.STDOUT, start_new_session=True,  # noqa: SIM115
        )
        url = f"http://127.0.0.1:{mlflow_port}"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and server.poll() is None:  # until the server is up
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2):
                    break
            except OSError:
                time.sleep(0.5)
        assert server.poll() is None, (root / "mlflow.log").read_text()[-3000:]
        yield url
    finally:
        if server is not None and server.poll() is None:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
        if data.exists():
            subprocess.run([*run_as, _pg_bin("pg_ctl"), "-D", str(data), "-m", "immediate", "stop"],
                           capture_output=True, timeout=60)
        shutil.rmtree(root, ignore_errors=True)


@pytest.mark.runtime
@pytest.mark.slow
def test_concurrent_sweep_on_postgresql(postgres_mlflow, tmp_path):
    import mlflow

    out = tmcl("sweep", "ablate-heads", "--env", "pendulum", "--preset", "smoke", "--seeds", "1",
               "--max-concurrent", "2", "--tracking-uri", postgres_mlflow, "--storage-path", "results", "--no-report",
               cwd=tmp_path, timeout=900)
    assert out.returncode == 0, (out.stdout + out.stderr)[-4000:]
    assert "trials log through an mlflow server" not in out.stdout  # a server already: used as it is
    c = mlflow.MlflowClient(postgres_mlflow)
    runs = c.search_runs([c.get_experiment_by_name("sweep-ablate-heads").experiment_id])
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(runs) == 6 and len(children) == 5
    assert all(r.info.status == "FINISHED" for r in runs)
    spans = sorted((r.info.start_time, r.info.end_time) for r in children)
    assert any(b[0] < a[1] for a, b in zip(spans, spans[1:], strict=False)), "no two trials ran at once"
    for r in children:
        for key in ("train/return", "test/return", "test/group0/return", "test/group1/return", "model/loss",
                    "model/assignment_nmi", "plan/ms_per_action", "time/iteration_s", "iteration"):
            assert sorted(m.step for m in c.get_metric_history(r.info.run_id, key)) == [40, 80], key
        arts = {a.path for a in c.list_artifacts(r.info.run_id)}
        assert {"config.yaml", "returns.csv", "assignment", "checkpoints", "model", "video"} <= arts
        assert {a.path for a in c.list_artifacts(r.info.run_id, "assignment")} >= {
            "assignment/iter_000.csv", "assignment/iter_001.csv", "assignment/iter_001.png"}
    parent = next(r for r in runs if "mlflow.parentRunId" not in r.data.tags)
    assert {a.path for a in c.list_artifacts(parent.info.run_id)} >= {"summary.csv", "trials.csv"}
    # --no-report: no report in the parent run or in the sweep's directory, and the line to make it later
    assert not c.list_artifacts(parent.info.run_id, "report") and "its report: " not in out.stdout
    assert not list((tmp_path / "results").glob("*/report")) and "report: tmcl report --sweep" in out.stdout
