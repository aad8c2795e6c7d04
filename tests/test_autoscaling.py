"""A fresh cloud cluster, as far as one machine can be one: Ray's own fake multi-node provider (the
autoscaler launching and ending local nodes, as `ray.cluster_utils.AutoscalingCluster` sets it up) with the
worker node types of docker/cluster.yaml, their CPUs scaled to this machine and their GPUs logical. It
starts with the head alone; a paper-shaped sweep (smoke sizes, the GPU bundles the paper preset asks for)
is submitted with `ray job submit`; the autoscaler must launch the GPU node type, the trials must run and
finish, and the nodes must go away after the idle timeout. Started and stopped by PID, never `ray stop`
(AutoscalingCluster.start runs `ray stop --force`, which would end every cluster on the machine)."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mlflow
import pytest
import yaml

from procs import flags, kill_all, node_ports, ray_start, with_marker

pytestmark = [pytest.mark.extended, pytest.mark.runtime]  # 5-7 minutes on 2 cores: past CI's time, `make test-extended`

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SCALE_CPUS = 2 / 4  # the cluster file's 4-vCPU GPU nodes on this 2-core machine: 2 logical CPUs each


def node_types() -> dict:
    """docker/cluster.yaml's worker node types for the fake provider: their resources (CPUs scaled, GPUs as
    logical resources), min_workers 0 (a fresh cluster: the sweep's demand launches them), max_workers."""
    cfg = yaml.safe_load((ROOT / "docker" / "cluster.yaml").read_text())
    out = {}
    for name, t in cfg["available_node_types"].items():
        if name == cfg["head_node_type"]:
            continue
        r = dict(t["resources"])
        r["CPU"] = max(1, int(r["CPU"] * SCALE_CPUS))
        out[name] = {"resources": r, "node_config": {}, "min_workers": 0, "max_workers": min(2, t["max_workers"])}
    return out


def fake_provider_config(gcs: int) -> dict:
    """The autoscaling config the fake multi-node provider reads, whole (the ray wheel ships no example file):
    no set-up or start commands (the provider starts each node as a local raylet), no Docker, the head
    without CPUs (the trials go to worker nodes), a 15-second idle timeout."""
    no_commands = {k: [] for k in ("initialization_commands", "setup_commands", "head_setup_commands",
                                   "worker_setup_commands", "head_start_ray_commands", "worker_start_ray_commands")}
    return {"cluster_name": "tmcl-fake", "max_workers": 2, "idle_timeout_minutes": 0.25, "upscaling_speed": 1.0,
            "provider": {"type": "fake_multinode", "use_node_id_as_ip": True, "disable_node_updaters": True,
                         "disable_launch_config_check": True, "gcs_address": f"127.0.0.1:{gcs}"},
            "available_node_types": {**node_types(), "ray.head.default": {"resources": {"CPU": 0}, "node_config": {},
                                                                           "max_workers": 0}},
            "head_node_type": "ray.head.default", "docker": {}, "auth": {"ssh_user": "ubuntu"}, **no_commands,
            "file_mounts": {}, "cluster_synced_files": [], "file_mounts_sync_continuously": False,
            "rsync_exclude": [], "rsync_filter": []}


def wait_http(url: str, timeout: float) -> None:
    import urllib.error
    import urllib.request

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except urllib.error.HTTPError:
            return
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(url)


def alive_nodes(address: str, env: dict) -> list[dict]:
    out = subprocess.run([sys.executable, "-c", "import json, ray; ray.init(address='auto', logging_level='ERROR'); "
                          "print(json.dumps([{'alive': n['Alive'], 'resources': n['Resources']} for n in ray.nodes()]))"],
                         env={**env, "RAY_ADDRESS": address}, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return [n for n in json.loads(out.stdout.strip().splitlines()[-1]) if n["alive"]]


def test_a_fresh_autoscaling_cluster_launches_the_gpu_nodes_a_sweep_asks_for_and_ends_them(tmp_path):
    tmp = Path(tempfile.mkdtemp(prefix="tmcla-", dir="/tmp"))  # short: Ray's socket paths have a limit
    (head,) = node_ports(("--port", "--dashboard-port", "--ray-client-server-port", "mlflow"))
    gcs, dash, mlf = head["--port"], head["--dashboard-port"], head["mlflow"]
    config = fake_provider_config(gcs)
    (tmp / "autoscaling.yaml").write_text(json.dumps(config))
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_AUTH_MODE": "token",
           "PATH": f"{BIN}:{os.environ['PATH']}", "RAY_USAGE_STATS_ENABLED": "0", "RAY_FAKE_CLUSTER": "1",
           "AUTOSCALER_UPDATE_INTERVAL_S": "1"}
    env.pop("RAY_ADDRESS", None)
    env.pop("MLFLOW_TRACKING_URI", None)
    server = None
    try:
        ray_start(["--head", "--node-ip-address", "127.0.0.1", *flags(head), "--num-cpus", "0", "--num-gpus", "0",
                   "--dashboard-host", "127.0.0.1", "--disable-usage-stats", f"--temp-dir={tmp / 'ray'}",
                   f"--autoscaling-config={tmp / 'autoscaling.yaml'}"], env)
        server = subprocess.Popen(
            [str(BIN / "mlflow"), "server", "--host", "127.0.0.1", "--port", str(mlf), "--workers", "1",
             "--backend-store-uri", f"sqlite:///{tmp / 'mlflow.db'}", "--artifacts-destination", str(tmp / "art")],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        wait_http(f"http://127.0.0.1:{mlf}/health", 180)
        wait_http(f"http://127.0.0.1:{dash}/api/version", 180)
        assert [n["resources"].get("GPU", 0) for n in alive_nodes(f"127.0.0.1:{gcs}", env)] == [0]  # the head alone
        runtime = subprocess.run([sys.executable, "-m", "workers.infra.runtime_env"], cwd=ROOT, capture_output=True,
                                 text=True, check=True).stdout
        cmd = [str(BIN / "ray"), "job", "submit", "--address", f"http://127.0.0.1:{dash}", "--runtime-env-json",
               runtime, "--", "tmcl", "sweep", "compare", "--env", "pendulum", "--preset", "smoke", "--seeds", "1",
               "--only", "tmcl,pets", "--max-concurrent", "2", "--wait-for-resources", "300",
               "--tracking-uri", f"http://127.0.0.1:{mlf}", "--storage-path", str(tmp / "results")]
        for _ in range(30):  # the job agent of a fresh head takes a few seconds to register
            out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
            if "No available agent to submit job" not in out.stdout + out.stderr:
                break
            time.sleep(2)
        text = out.stdout + out.stderr
        assert out.returncode == 0 and "succeeded" in text.lower(), text[-6000:]
        assert "[tmcl] waiting for the cluster" in text  # it waited for the nodes it asked for
        c = mlflow.MlflowClient(f"http://127.0.0.1:{mlf}")
        runs = c.search_runs([c.get_experiment_by_name("sweep-compare").experiment_id])
        trials = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
        assert sorted(r.info.run_name for r in trials) == ["pets-pendulum-s0", "tmcl-pendulum-s0"]
        assert all(r.info.status == "FINISHED" for r in runs)
        # the trials held GPU shares (the paper preset's bundles, derived from a cluster with GPUs) on the
        # autoscaler's GPU node type, and computed on the CPU (the GPUs are logical)
        for r in trials:
            assert " GPU" in r.data.tags["resources"] and "0 GPU for the learner" not in r.data.tags["resources"], \
                r.data.tags["resources"]
            assert r.data.tags["device.learner"].startswith("cpu")
        # idle: the autoscaler ends the workers (idle_timeout_minutes 0.25), the head stays
        deadline = time.monotonic() + 300
        while len(alive_nodes(f"127.0.0.1:{gcs}", env)) > 1:
            assert time.monotonic() < deadline, "the idle GPU nodes were not ended"
            time.sleep(5)
    finally:
        started = with_marker(str(tmp))
        if server is not None and server.poll() is None:
            import psutil

            proc = psutil.Process(server.pid)
            started += [proc, *proc.children(recursive=True)]
        kill_all(started)
        shutil.rmtree(tmp, ignore_errors=True)
