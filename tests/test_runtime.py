"""The experiment runtime for real: `tmcl train` / `tmcl resume` as subprocesses, on a local Ray
cluster, tracked in a real MLflow SQLite store, with real faults (killed actors, a killed driver)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import psutil
import pytest
import torch
from procs import descendants

from tmcl.config import ExperimentConfig
from tmcl.models import DynamicsEnsemble

SMOKE = ["--env", "pendulum", "--method", "tmcl", "--preset", "smoke", "--no-progress"]


def tmcl(*args: str, cwd: Path, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    full_env.pop("MLFLOW_TRACKING_URI", None)
    return subprocess.run(
        [sys.executable, "-m", "tmcl.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
        env=full_env,
    )


def client(cwd: Path) -> mlflow.MlflowClient:
    return mlflow.MlflowClient(f"sqlite:///{cwd / 'mlflow.db'}")


def only_run(cwd: Path):
    c = client(cwd)
    exp = c.get_experiment_by_name("tmcl")
    runs = c.search_runs([exp.experiment_id])
    assert len(runs) == 1
    return c, runs[0]


def steps(c, run_id: str, key: str) -> list[int]:
    return sorted(m.step for m in c.get_metric_history(run_id, key))


def test_smoke_run_end_to_end(tmp_path):
    out = tmcl("train", *SMOKE, "--run-dir", "run", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "random actions:" in out.stdout and "mlflow ui --backend-store-uri sqlite:///" in out.stdout
    c, run = only_run(tmp_path)
    assert run.info.status == "FINISHED"
    assert run.info.run_name == "tmcl-pendulum-s0"
    assert {run.data.tags[k] for k in ("env", "method", "seed", "preset")} == {"pendulum", "tmcl", "0", "smoke"}
    assert run.data.params["model.num_heads"] == "3" and run.data.params["plan.horizon"] == "5"
    # smoke: 2 iterations x 2 episodes x 20 steps; step = training env steps so far
    expected = [40, 80]
    for key in ["train/return", "test/return", "test/group0/return", "test/group1/return", "model/loss",
                "model/assignment_nmi", "model/assignment_purity", "plan/ms_per_action", "time/iteration_s"]:
        assert steps(c, run.info.run_id, key) == expected, key
    arts = {a.path for a in c.list_artifacts(run.info.run_id)}
    assert {"config.yaml", "returns.csv", "assignment", "checkpoints", "model", "video"} <= arts
    assert run.data.tags["video"].startswith("video/test_episode.gif")
    assign = {a.path for a in c.list_artifacts(run.info.run_id, "assignment")}
    assert {"assignment/iter_000.csv", "assignment/iter_000.png", "assignment/iter_001.png"} <= assign
    # the checkpoint restores: config, model and store
    run_dir = tmp_path / "run"
    state = torch.load(run_dir / "checkpoints" / "final.pt", weights_only=True)
    assert state["iteration"] == 1 and state["total_steps"] == 80
    assert state["mlflow_run_id"] == run.info.run_id
    from workers.learner import Learner

    learner = Learner(state["config"])
    assert learner.set_state(state["learner"]) == 80
    model = DynamicsEnsemble.load(run_dir / "model.pt")
    for k, v in model.state_dict().items():
        assert torch.equal(v, learner.model.state_dict()[k]), k
    ExperimentConfig.model_validate(state["config"])


LONGER = [*SMOKE, "--set", "run.episode_len=100", "--set", "run.iterations=3", "--set", "run.train_episodes=4",
          "--set", "run.random_iterations=1", "--set", "run.eval_episodes=1", "--set", "plan.candidates=64",
          "--set", "plan.horizon=10"]


def test_killed_rollout_worker_is_survived_with_exact_transitions(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "tmcl.cli", "train", *LONGER, "--run-dir", "run"], cwd=tmp_path,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    killed = None
    deadline = time.time() + 240
    try:
        while killed is None and time.time() < deadline and proc.poll() is None:
            # Ray titles an actor's process by the method it is running: kill one mid-sample (planning)
            # (Ray may keep that title after the call returns: also require that it is computing)
            ckpt = tmp_path / "run" / "checkpoints" / "latest.pt"
            for p in descendants(proc.pid, "RolloutWorker.sample") if ckpt.exists() else []:
                try:
                    if p.cpu_percent(interval=0.3) > 30:  # past the random iteration: planning
                        p.kill()
                        killed = p.pid
                        break
                except psutil.Error:
                    pass
            time.sleep(0.05)
        out, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert killed is not None, "never caught a worker mid-sample"
    assert proc.returncode == 0, out[-3000:]
    assert "died" in out and "collecting its chunk again" in out
    c, run = only_run(tmp_path)
    # 3 iterations x 4 episodes x 100 steps, no transition lost or duplicated
    assert steps(c, run.info.run_id, "test/return") == [400, 800, 1200]
    state = torch.load(tmp_path / "run" / "checkpoints" / "final.pt", weights_only=True)
    assert state["total_steps"] == 1200
    assert int(state["learner"]["store"]["length"].sum()) == 1200
    assert len(state["learner"]["store"]["length"]) == 12
    assert max(m.value for m in c.get_metric_history(run.info.run_id, "worker/restarts")) >= 1


def test_killed_driver_resumes_with_identical_bookkeeping(tmp_path):
    ref_dir, cut_dir = tmp_path / "ref", tmp_path / "cut"
    ref_dir.mkdir()
    cut_dir.mkdir()
    args = [*LONGER, "--set", "run.iterations=4"]
    ref = tmcl("train", *args, "--run-dir", "run", cwd=ref_dir)
    assert ref.returncode == 0, ref.stderr[-3000:]

    proc = subprocess.Popen(
        [sys.executable, "-m", "tmcl.cli", "train", *args, "--run-dir", "run"], cwd=cut_dir,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )
    ckpt_path = cut_dir / "run" / "checkpoints" / "latest.pt"
    deadline = time.time() + 240
    while time.time() < deadline:
        if ckpt_path.exists() and torch.load(ckpt_path, weights_only=True)["iteration"] >= 1:
            break
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and everything it started, mid-iteration 2
    proc.wait()
    cut_at = torch.load(ckpt_path, weights_only=True)["iteration"]
    assert cut_at < 3, "the run finished before it could be killed"

    res = tmcl("resume", "run", "--no-progress", cwd=cut_dir)
    assert res.returncode == 0, res.stderr[-3000:]
    (cr, ref_run), (cc, cut_run) = only_run(ref_dir), only_run(cut_dir)
    assert cut_run.info.status == "FINISHED"
    for key in ["train/return", "test/return", "time/iteration_s", "model/loss", "iteration"]:
        assert steps(cc, cut_run.info.run_id, key) == steps(cr, ref_run.info.run_id, key) == [400, 800, 1200, 1600]
    a = torch.load(ref_dir / "run" / "checkpoints" / "final.pt", weights_only=True)
    b = torch.load(cut_dir / "run" / "checkpoints" / "final.pt", weights_only=True)
    assert a["iteration"] == b["iteration"] == 3
    assert a["total_steps"] == b["total_steps"] == 1600
    assert [r["env_steps"] for r in a["history"]] == [r["env_steps"] for r in b["history"]]
    assert torch.equal(a["learner"]["store"]["length"], b["learner"]["store"]["length"])
    # the data itself: the first iterations' episodes are identical (same seeds, same weights)
    n = int(a["learner"]["store"]["length"][: 4 * (cut_at + 1)].sum())
    assert torch.equal(a["learner"]["store"]["act"][:n], b["learner"]["store"]["act"][:n])
    assert json.loads((cut_dir / "run" / "run.json").read_text())["run_id"] == cut_run.info.run_id


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "pendulm"], "unknown env 'pendulm': use one of cartpole_swingup, pendulum"),
        (["--env", "pendulum", "--method", "tmlc"], "unknown method 'tmlc': use one of tmcl, pets"),
        (["--env", "pendulum", "--preset", "huge"], "unknown preset 'huge': use one of paper, cpu, quick, smoke"),
        (["--env", "pendulum", "--set", "model.num_head=2"], "unknown config key 'model.num_head'. Did you mean model.num_heads"),
        (["--env", "pendulum", "--set", "model.num_heads=0"], "model.num_heads: Input should be greater than or equal to 1"),
        (["--env", "pendulum", "--set", "train.segment_len=ten"], "train.segment_len: Input should be a valid integer"),
        (["--env", "pendulum", "--set", "plan.horizon"], "is not of the form key=value"),
        (["--env", "pendulum", "--method", "pets", "--set", "model.num_heads=3"], "contradicts method 'pets'"),
        (["--env", "pendulum", "--set", "method=pets"], "method is not a config override; use --method pets"),
        (["--env", "pendulum", "--set", "env=nosuch"], "env is not a config override; use --env nosuch"),
    ],
)
def test_bad_config_refused_before_anything_starts(tmp_path, args, message):
    out = tmcl("train", *args, "--run-dir", "run", cwd=tmp_path, timeout=60)
    assert out.returncode == 2
    assert message in out.stderr
    assert "Traceback" not in out.stderr
    assert "Ray" not in out.stdout + out.stderr
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "run").exists()


def test_unusable_run_dir_refused_before_anything_starts(tmp_path):
    (tmp_path / "a-file").write_text("not a directory")
    out = tmcl("train", *SMOKE, "--run-dir", "a-file/run", cwd=tmp_path, timeout=60)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "cannot create the run directory a-file/run" in out.stderr and "is not a directory" in out.stderr
    assert "Traceback" not in out.stderr and "Ray" not in out.stdout + out.stderr
    assert not (tmp_path / "mlflow.db").exists()


def test_unreachable_tracking_server_fails_fast(tmp_path):
    tic = time.time()
    out = tmcl("train", *SMOKE, "--tracking-uri", "http://127.0.0.1:9", "--run-dir", "run", cwd=tmp_path, timeout=60)
    assert out.returncode == 2
    assert "cannot reach the MLflow tracking server at http://127.0.0.1:9" in out.stderr
    assert time.time() - tic < 30
    assert not (tmp_path / "run").exists()


def test_resume_refuses_missing_and_corrupt_checkpoints(tmp_path):
    out = tmcl("resume", "nowhere", cwd=tmp_path, timeout=60)
    assert out.returncode == 2 and "is not a run directory" in out.stderr
    ok = tmcl("train", *SMOKE, "--run-dir", "run", cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr[-3000:]
    run_files = [p for p in (tmp_path / "run").rglob("*") if p.is_file()]
    assert not [p for p in run_files if p.name.startswith(".")], run_files  # durable writes leave no temp
    latest = tmp_path / "run" / "checkpoints" / "latest.pt"
    good = latest.read_bytes()
    latest.write_bytes(good[: len(good) // 2])
    stale = latest.parent / ".latest.pt.k1ll3d.tmp"  # what a kill in the middle of a checkpoint write leaves
    stale.write_bytes(good[:100])
    out = tmcl("resume", "run", cwd=tmp_path, timeout=60)
    assert out.returncode == 2 and "is corrupt or not a checkpoint" in out.stderr
    assert not stale.exists()
    latest.unlink()
    out = tmcl("resume", "run", cwd=tmp_path, timeout=60)
    assert out.returncode == 2 and "no checkpoint at" in out.stderr
    # a second train into the same run dir is refused instead of overwriting it
    out = tmcl("train", *SMOKE, "--run-dir", "run", cwd=tmp_path, timeout=60)
    assert out.returncode == 2 and "already holds a run" in out.stderr


def test_diverging_loss_fails_the_run_clearly(tmp_path):
    out = tmcl("train", *SMOKE, "--set", "train.lr=1e12", "--run-dir", "run", cwd=tmp_path)
    assert out.returncode == 1, out.stderr[-3000:]
    assert "model loss diverged at iteration" in out.stderr
    _, run = only_run(tmp_path)
    assert run.info.status == "FAILED"
    assert not (tmp_path / "run" / "checkpoints" / "final.pt").exists()
