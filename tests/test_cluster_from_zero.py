"""A cloud reproduction from zero, checked without a cloud: the cluster-launcher file through Ray's own schema
and the platform's planner on its declared node types (at submission and once its workers have joined), a
sweep that waits for the nodes of a fresh cluster instead of refusing it (a real local cluster whose head
has no CPU, a worker node joining it), and the job upload: what Ray packages, and a run tagged dirty when
that holds files git does not track."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml

from sweeps import cluster_file
from tmcl import config
from tmcl.config import ConfigError
from workers.infra import resources as res
from workers.infra import runtime_env

from procs import flags, kill_all, mlflow_server, node_ports, ray_start, with_marker
from runs import start, tmcl

ROOT = Path(__file__).resolve().parents[1]
CLUSTER_YAML = ROOT / "docker" / "cluster.yaml"
FILLED = {"REPLACE_ME_REGISTRY": "123456789012.dkr.ecr.us-west-2.amazonaws.com",
          "REPLACE_ME_AMI_ID": "ami-0123456789abcdef0", "REPLACE_ME_ACCOUNT_ID": "123456789012",
          "REPLACE_ME_SECURITY_GROUP": "sg-0123456789abcdef0", "REPLACE_ME_BUCKET": "my-tmcl"}


def edited(tmp_path: Path, change=None) -> Path:
    """docker/cluster.yaml with its EDIT places filled in as a user would, then ``change`` applied."""
    text = CLUSTER_YAML.read_text()
    for k, v in FILLED.items():
        text = text.replace(k, v)
    cfg = yaml.safe_load(text)
    if change:
        change(cfg)
    out = tmp_path / "cluster.yaml"
    out.write_text(yaml.safe_dump(cfg))
    return out


def test_the_committed_cluster_file_names_every_place_left_to_edit():
    report = cluster_file.check(CLUSTER_YAML)
    where = sorted(p.split(": ")[1].split(" is still")[0] for p in report.problems)
    node = [f"available_node_types.{t}.node_config.{k}" for t in ("head", "gpu-spot", "gpu-ondemand")
            for k in ("ImageId", "IamInstanceProfile.Arn", "SecurityGroupIds[0]")]
    assert where == sorted([
        "docker.head_image", "docker.worker_image", "initialization_commands[0]", "initialization_commands[1]",
        "available_node_types.head.node_config.UserData", *node]), report.problems
    assert not [p for p in report.problems if "min_workers" in p]  # nothing GPU kept up
    out = subprocess.run([sys.executable, "-m", "sweeps.cluster_file", str(CLUSTER_YAML)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and f"{len(where)} problem(s): fix them before `ray up`" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_the_edited_cluster_file_passes_rays_schema_and_holds_the_paper_sweep(tmp_path):
    """At submission a fresh cluster is its head alone (CPU 0: no trial there, no GPU worker kept up), so
    the sweep waits; the autoscaler adds spot GPU nodes for the documented --max-concurrent 4, one trial
    each, with the on-demand type as the fallback."""
    report = cluster_file.check(edited(tmp_path), "paper", ["halfcheetah"], "paper", max_concurrent=4)
    assert report.problems == []
    at_submission, joined, fallback = report.lines[1:4]
    assert "the sweep waits for workers" in at_submission and "no node with CPUs" in at_submission
    assert ("once the autoscaler has added 4 x gpu-spot (4 CPUs, 1 GPU, spot): 4 trials at once, each 2 CPUs and "
            "1 GPU") in joined
    assert "where spot cannot be had: on demand instead, up to 2 x gpu-ondemand" in fallback
    guide = (ROOT / "docs" / "cluster.md").read_text()
    assert "--max-concurrent 4" in guide and "--max-concurrent 2" not in guide
    # the planner itself on those node types: refused on the head alone, planned with one GPU per trial after
    cfg = yaml.safe_load(edited(tmp_path).read_text())
    head, workers = cluster_file.node_types(cfg)
    run = config.resolve("halfcheetah", "tmcl", "paper", 0, []).run
    with pytest.raises(res.ResourceError):
        res.plan(run, cluster_file.cluster_of([head]), trial=True, concurrent=2)
    assert all(w.min_workers == 0 for w in workers) and {w.name: w.spot for w in workers} == {
        "gpu-spot": True, "gpu-ondemand": False}
    added, r, _ = cluster_file.autoscaled(run, head, workers, 4, 4, cfg["max_workers"])
    assert [w.name for w in added] == ["gpu-spot"] * 4
    assert r.learner_gpus + run.num_workers * r.worker_gpus == 1.0
    assert res.packs(r.bundles(run.num_workers), cluster_file.cluster_of([head, *added]).per_node) == 4


@pytest.mark.parametrize("change, problem", [
    (lambda c: c["available_node_types"]["gpu-ondemand"]["node_config"].update(ImageId="latest_dlami"),
     "ImageId is latest_dlami"),
    (lambda c: c["available_node_types"]["gpu-ondemand"].update(min_workers=2),
     "gpu-ondemand.min_workers is 2: those GPU nodes bill from `ray up` to `ray down`"),
    (lambda c: c["available_node_types"].update({"gpu-cheap": c["available_node_types"].pop("gpu-spot")}),
     "a spot type (InstanceMarketOptions) whose name does not end in -spot"),
    (lambda c: c.update(head_start_ray_commands=["ray stop", "ray start --head --port=6379"]),
     "without RAY_AUTOSCALER_UTILIZATION_SCORER=workers.infra.autoscaler_score.prefer_spot"),
    (lambda c: c["provider"].update(region="eu-west-1"), "the registry us-west-2 is not provider.region eu-west-1"),
    (lambda c: c.update(initialization_commands=["aws ecr get-login-password --region us-west-2 | docker login x"]),
     "initialization_commands name a region"),
    (lambda c: c["available_node_types"]["gpu-ondemand"]["node_config"].pop("IamInstanceProfile"),
     "could not write an s3:// --storage-path"),
    (lambda c: [c["available_node_types"][t].update(resources={"CPU": 1, "GPU": 1}) for t in ("gpu-spot", "gpu-ondemand")],
     "the sweep is refused"),
    (lambda c: c.update(max_worker=4), "Ray's cluster schema refuses"),
], ids=["old-ami", "gpu-kept-up", "spot-unnamed", "no-spot-scorer", "other-region", "region-twice", "no-worker-role", "too-small", "schema"])
def test_a_cluster_file_that_cannot_work_is_refused(tmp_path, change, problem):
    report = cluster_file.check(edited(tmp_path, change))
    assert any(problem in p for p in report.problems), report.problems


def test_a_trial_no_node_can_hold_is_refused_not_left_waiting():
    """Two nodes of 4 CPUs: 8 CPUs in all, but a trial of 4 workers packs 5 CPUs on one node (0.1 + 0.9 + 4)."""
    run = config.resolve("pendulum", "tmcl", "smoke", 0, ["run.num_workers=4"]).run
    two = res.Cluster(cpus=8, gpus=0, node_cpus=4, node_gpus=0, nodes=2, per_node=((4, 0), (4, 0)))
    with pytest.raises(res.ResourceError, match="packs its learner and 4 rollout workers on one node, 5 CPUs"):
        res.plan(run, two, trial=True)


def test_how_long_a_command_waits_for_nodes(monkeypatch):
    monkeypatch.delenv(res.WAIT_ENV, raising=False)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert res.wait_seconds() == 0  # its own cluster: nothing will join
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.1:6379")
    assert res.wait_seconds() == res.JOINED_WAIT_S
    assert res.wait_seconds(30) == 30
    monkeypatch.setenv(res.WAIT_ENV, "120")
    assert res.wait_seconds() == 120
    for bad in ("nan", "-1", "inf", "soon"):
        monkeypatch.setenv(res.WAIT_ENV, bad)
        with pytest.raises(ConfigError, match=f"{res.WAIT_ENV}='{bad}': give seconds between 0 and 604800"):
            res.wait_seconds()
    with pytest.raises(ConfigError, match="--wait-for-resources -5"):
        res.wait_seconds(-5)


# ----- the upload of `ray job submit` ---------------------------------------------------------------
def test_the_upload_is_the_packages_tracked_files_and_nothing_secret():
    env = runtime_env.runtime_env()
    files = runtime_env.uploaded(env)
    tracked = subprocess.run(["git", "-C", str(ROOT), "ls-files", "platform/tmcl", "workers", "sweeps", "dashboards"],
                             capture_output=True, text=True, check=True).stdout.split()
    # every tracked file of the packages is shipped (an exclude pattern never drops code)
    shipped = {f"platform/{f}" if f.startswith("tmcl/") else f for f in files}
    assert set(tracked) <= shipped, sorted(set(tracked) - shipped)
    assert not [f for f in files if "__pycache__" in f or f.endswith(".pyc")]


def test_untracked_files_in_the_upload_tag_the_run_dirty_and_secrets_stay_behind(tmp_path):
    root = tmp_path / "checkout"
    for pkg in ("platform/tmcl", "tmcl_cli", "workers", "sweeps", "dashboards"):
        (root / pkg).mkdir(parents=True)
        (root / pkg / "__init__.py").write_text("")
    git = ["git", "-C", str(root), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-qm", "x"], check=True)
    env = runtime_env.runtime_env(root)
    assert env["env_vars"]["TMCL_GIT_DIRTY"] == "false" and "TMCL_GIT_UNTRACKED" not in env["env_vars"]
    # files that may hold secrets are never uploaded, so they make nothing dirty
    for name in (".env", ".env.local", "prod.env", "deploy.pem", "tls.key", "id_ed25519", "aws_credentials.json",
                 "mlflow.db"):
        (root / "workers" / name).write_text("secret")
    env = runtime_env.runtime_env(root)
    assert not [f for f in runtime_env.uploaded(env) if not f.endswith("__init__.py")]
    assert env["env_vars"]["TMCL_GIT_DIRTY"] == "false"
    # an untracked module is shipped and runs: the job's runs say so
    (root / "sweeps" / "scratch.py").write_text("X = 1\n")
    env = runtime_env.runtime_env(root)
    assert "sweeps/scratch.py" in runtime_env.uploaded(env)
    assert env["env_vars"]["TMCL_GIT_DIRTY"] == "true" and env["env_vars"]["TMCL_GIT_UNTRACKED"] == "sweeps/scratch.py"
    # Ray's own validation takes the environment as printed
    from ray.runtime_env import RuntimeEnv

    RuntimeEnv(**env)


# ----- a fresh cluster: the head alone, then a worker joining --------------------------------------
@pytest.mark.runtime
@pytest.mark.slow
def test_a_sweep_on_a_fresh_cluster_waits_for_its_workers_then_runs(tmp_path):
    """A head with no CPU (as `ray up` starts one) and no worker yet: a sweep with a short wait is refused
    once the wait is over (exit 2, one line, no MLflow run); one with a longer wait says it is waiting, a
    worker node joins at that moment, and the sweep runs on it to the end."""
    tmp = Path(tempfile.mkdtemp(prefix="tmclw-", dir="/tmp"))  # short: Ray's socket paths have a limit
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    head, worker = node_ports(("--port", "--ray-client-server-port"), ())
    try:
        ray_start(["--head", "--node-ip-address", "127.0.0.1", *flags(head), "--include-dashboard=false",
                   "--disable-usage-stats", "--num-cpus", "0", f"--temp-dir={tmp}"], env)
        address = f"127.0.0.1:{head['--port']}"
        with mlflow_server(tmp_path / "mlflow.db", "--default-artifact-root", str(tmp_path / "art")) as url:
            sweep = ("sweep", "ablate-heads", "--only", "tmcl-H2", "--env", "pendulum", "--preset", "smoke",
                     "--seeds", "1", "--tracking-uri", url, "--storage-path", str(tmp_path / "results"))
            out = tmcl(*sweep, "--wait-for-resources", "3", cwd=tmp_path, env={"RAY_ADDRESS": address}, timeout=300)
            assert out.returncode == 2, (out.stdout + out.stderr)[-3000:]
            assert "after waiting 3 s for nodes to join" in out.stderr and "Traceback" not in out.stderr
            assert "[tmcl] waiting for the cluster (1 nodes, 0 CPUs, 0 GPUs: no node with CPUs" in out.stderr
            import mlflow

            assert mlflow.MlflowClient(url).get_experiment_by_name("sweep-ablate-heads") is None

            proc = start(*sweep, "--wait-for-resources", "300", cwd=tmp_path, env={"RAY_ADDRESS": address})
            seen = []
            for line in proc.stdout:
                seen.append(line)
                if "[tmcl] waiting for the cluster" in line:
                    break
            ray_start(["--node-ip-address", "127.0.0.1", *flags(worker), "--address", address, "--num-cpus", "2",
                       "--disable-usage-stats"], env)
            rest, _ = proc.communicate(timeout=600)
            text = "".join(seen) + rest
            assert proc.returncode == 0, text[-4000:]
            c = mlflow.MlflowClient(url)
            runs = c.search_runs([c.get_experiment_by_name("sweep-ablate-heads").experiment_id])
            assert len(runs) == 2 and all(r.info.status == "FINISHED" for r in runs)
    finally:
        kill_all(with_marker(str(tmp)))  # every process of this cluster names its temp dir
        shutil.rmtree(tmp, ignore_errors=True)


def test_the_job_gets_where_its_password_is_never_the_password():
    """Ray's job table shows the runtime environment in plain text to anyone holding the cluster's token: the
    job gets the name of the SSM parameter (or a file on the nodes) its processes read the password from,
    and the old flag that copied this shell's password there is refused with what to use instead."""
    env = runtime_env.runtime_env()
    assert not set(runtime_env.CREDENTIALS) & set(env["env_vars"])  # never by default
    runtime_env.with_password_reference(env, ssm="/tmcl/mlflow/job-password")
    assert env["env_vars"]["TMCL_TRACKING_PASSWORD_SSM"] == "/tmcl/mlflow/job-password"
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_TRACKING_")}
    out = subprocess.run([sys.executable, "-m", "workers.infra.runtime_env", "--tracking-password-ssm", "/tmcl/mlflow/job-password"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={**clean, "MLFLOW_TRACKING_PASSWORD": "s3cretPW"})
    assert out.returncode == 0 and "s3cretPW" not in out.stdout, out.stderr
    assert json.loads(out.stdout)["env_vars"]["TMCL_TRACKING_PASSWORD_SSM"] == "/tmcl/mlflow/job-password"
    out = subprocess.run([sys.executable, "-m", "workers.infra.runtime_env", "--with-tracking-credentials"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120, env={**clean, "MLFLOW_TRACKING_PASSWORD": "s3cretPW"})
    assert out.returncode == 2 and "--tracking-password-ssm" in out.stderr and not out.stdout


def test_the_gpu_check_job_ships_the_benchmarks_and_tests_and_says_where_its_results_go():
    """`python -m workers.infra.runtime_env --gpu-check OUT`: the packages, and a working directory holding what
    bench/gpu_check.sh runs (the benchmarks, the tests, pytest's settings), as Ray takes it."""
    from ray.runtime_env import RuntimeEnv

    out = subprocess.run([sys.executable, "-m", "workers.infra.runtime_env", "--gpu-check", "s3://my-tmcl/gpu-check"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    env = json.loads(out.stdout)
    staged = Path(env["working_dir"])
    try:
        assert (staged / "bench" / "gpu_check.sh").is_file() and (staged / "tests" / "conftest.py").is_file()
        assert (staged / "pyproject.toml").is_file() and not list(staged.rglob("__pycache__"))
        assert env["env_vars"]["GPU_CHECK_OUT"] == "s3://my-tmcl/gpu-check"
        RuntimeEnv(**env)  # Ray's own validation
        guide = (ROOT / "docs" / "cluster.md").read_text()
        assert "--entrypoint-num-gpus 1" in guide and "--gpu-check s3://$BUCKET/gpu-check" in guide
    finally:
        shutil.rmtree(staged, ignore_errors=True)


def test_the_node_roles_are_the_ones_the_cluster_file_names():
    """The head hands the workers the role the cluster file gives them (iam:PassRole), both may write the
    bucket's storage prefixes and pull the image, and the guide creates exactly these."""
    import json

    cfg = yaml.safe_load(CLUSTER_YAML.read_text())
    profiles = {name: t["node_config"]["IamInstanceProfile"]["Arn"].rsplit("/", 1)[1]
                for name, t in cfg["available_node_types"].items()}
    assert profiles == {"head": "tmcl-head", "gpu-spot": "tmcl-worker", "gpu-ondemand": "tmcl-worker"}
    policies = {r: json.loads((ROOT / "docker" / "aws" / f"{r}-policy.json").read_text()) for r in ("head", "worker")}
    json.loads((ROOT / "docker" / "aws" / "trust.json").read_text())

    def allowed(policy, action):
        return [s["Resource"] for s in policy["Statement"]
                if s["Effect"] == "Allow" and action in ([s["Action"]] if isinstance(s["Action"], str) else s["Action"])]

    def flat(rs):
        return [r for x in rs for r in ([x] if isinstance(x, str) else x)]

    # the worker's role alone (the head is made by `ray up` from your machine); tests/test_policies.py: the rest
    passed = flat(allowed(policies["head"], "iam:PassRole"))
    assert {p.rsplit("/", 1)[1] for p in passed} == {"tmcl-worker"}
    storage = {"arn:aws:s3:::REPLACE_ME_BUCKET/tmcl/*", "arn:aws:s3:::REPLACE_ME_BUCKET/gpu-check/*"}
    assert set(flat(allowed(policies["worker"], "s3:PutObject"))) == storage  # not setup/
    # the head no more than the workers: the tracking server, with a role of its own, writes the artifacts
    assert set(flat(allowed(policies["head"], "s3:PutObject"))) == storage
    for policy in policies.values():
        assert allowed(policy, "ecr:BatchGetImage")
    # the guide's set-up script makes exactly these (tests/test_s3.py runs it against moto's server)
    guide = (ROOT / "docs" / "cluster.md").read_text()
    assert "python docker/aws/setup.py up --region $REGION" in guide
    spec = importlib.util.spec_from_file_location("aws_setup", ROOT / "docker" / "aws" / "setup.py")
    setup = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(setup)
    assert set(setup.NODE_ROLES) == set(profiles.values())  # and the tracking server's own, tmcl-mlflow
    assert set(setup.ROLES) - set(setup.NODE_ROLES) == {setup.SERVER}
    # a stopped job gets the time to end its runs (Ray's default is 3 s before SIGKILL)
    assert int(runtime_env.runtime_env()["env_vars"]["RAY_JOB_STOP_WAIT_TIME_S"]) >= 60
