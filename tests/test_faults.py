"""Interruptions at named fault points (``TMCL_FAULT``, workers/infra/faults.py), each compared with the
uninterrupted run of the same seed: a real driver, real Ray actors, a real MLflow SQLite store, and
real SIGKILLs, SIGTERMs and hangs. No sleeps: every fault happens where its point says.

The default suite kills a worker, hangs one, and ends a run with SIGTERM; the slow suite (CI runs both)
kills at the points that once had no way back (before the first checkpoint, in the middle of a checkpoint
write, between the checkpoint and the log), with checkpoints every two iterations, each baseline family,
diverges after a good checkpoint, leaves a dead cluster behind, and ``test_resume_matrix`` kills at
every point."""

from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from sweeps.tracking_server import free_port
from workers.infra import faults

from procs import flags, kill_all, node_ports, ray_start, with_marker
from runs import client, end_session, only_run, signal_at, start, steps, tmcl

RUN = ["--env", "pendulum", "--method", "tmcl", "--preset", "smoke", "--no-progress", "--set", "run.iterations=3",
       "--run-dir", "run"]
STEPS = [40, 80, 120]  # 3 iterations x 2 episodes x 20 steps
VARIES = ("time/", "plan/ms_per_action", "worker/restarts", "system/")  # wall-clock and fault bookkeeping
# A fit that resumes from a checkpoint usually reproduces the uninterrupted fit bit for bit, but not always:
# in 2 of 14 matrix cases (2026-12-15, CPU under load) the last iteration's losses differed in the 5th
# significant digit while every transition and return was identical. So what the fitted model alone
# determines (its losses, its k-step errors) is compared to a relative 1e-3; the data (and the returns that
# depend on the data) exactly.
FIT_REL = 1e-3


def of_fit(key: str) -> bool:
    return not key.startswith(VARIES) and (key.startswith("model/") or "/model_error_" in key)


# The runs here join the session's Ray cluster (conftest.ray_cluster), as `tmcl` does on a cluster, rather
# than each starting one of its own: a kill of the driver then leaves Ray to end its actors, as it does on
# any cluster. The tests of a command's own cluster (SIGTERM, a dead leftover cluster) start their own.
@pytest.fixture(scope="module")
def reference(tmp_path_factory, ray_cluster) -> Path:
    """The uninterrupted run every interrupted one is compared with."""
    d = tmp_path_factory.mktemp("reference")
    out = tmcl("train", *RUN, cwd=d, env=ray_cluster)
    assert out.returncode == 0, out.stderr[-3000:]
    return d


def killed_run(cwd: Path, fault: str, *args: str, env: dict) -> str:
    """``tmcl train`` killed by itself at ``fault``; whatever it started in its session is then gone too (its
    actors on the session's cluster Ray ends, as it does for any driver that dies)."""
    proc = start("train", *RUN, *args, cwd=cwd, env={**env, faults.ENV: fault, faults.ONCE_ENV: str(cwd / "fired")})
    out, _ = proc.communicate(timeout=300)
    end_session(proc.pid)
    assert proc.returncode == -signal.SIGKILL, out[-3000:]
    assert f"fault point {fault}: kill" in out
    return out


def resumed(cwd: Path, env: dict) -> str:
    out = tmcl("resume", "run", "--no-progress", cwd=cwd, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def assert_same_run(ref: Path, cut: Path, store: Path | None = None) -> None:
    """The interrupted run ended as the reference did: the same transitions, history and metrics (each
    logged exactly once per step), every iteration's artifacts, FINISHED, and no temp files. ``store``: the
    folder of the interrupted run's mlflow.db (default: ``cut``)."""
    a = torch.load(ref / "run" / "checkpoints" / "final.pt", weights_only=True)
    b = torch.load(cut / "run" / "checkpoints" / "final.pt", weights_only=True)
    for k, v in a["learner"]["store"].items():
        assert torch.equal(v, b["learner"]["store"][k]) if torch.is_tensor(v) else v == b["learner"]["store"][k], k
    assert a["iteration"] == b["iteration"] and a["total_steps"] == b["total_steps"] == STEPS[-1]
    for ra, rb in zip(a["history"], b["history"], strict=True):
        assert {k: v for k, v in ra.items() if not (k.startswith(VARIES) or of_fit(k))} == \
               {k: v for k, v in rb.items() if not (k.startswith(VARIES) or of_fit(k))}
        assert {k: v for k, v in rb.items() if of_fit(k)} == \
               pytest.approx({k: v for k, v in ra.items() if of_fit(k)}, rel=FIT_REL, nan_ok=True)
    ca, run_a = only_run(ref)
    cb, run_b = only_run(store or cut)
    assert run_b.info.status == "FINISHED"
    keys = {k for k in run_a.data.metrics if not k.startswith("system/")}
    assert {k for k in run_b.data.metrics if not k.startswith("system/")} == keys
    for key in keys:
        ha = sorted((m.step, m.value) for m in ca.get_metric_history(run_a.info.run_id, key))
        hb = sorted((m.step, m.value) for m in cb.get_metric_history(run_b.info.run_id, key))
        if key == "time/checkpoint_s":
            # an iteration killed after its checkpoint was written logs, on resume, the phases its checkpoint
            # holds: not the checkpoint's own time, which is known only after it was saved; once per step
            assert len({s for s, _ in hb}) == len(hb) and {s for s, _ in hb} <= {s for s, _ in ha}, key
            continue
        assert [s for s, _ in hb] == [s for s, _ in ha], key  # once per step, none missing
        if of_fit(key):
            assert [v for _, v in hb] == pytest.approx([v for _, v in ha], rel=FIT_REL), key
        elif not key.startswith(VARIES):
            assert hb == ha, key
    def artifacts(run) -> set[str]:  # every file the run logged (its artifact root is a local directory)
        root = Path(run.info.artifact_uri)
        return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}

    assert artifacts(run_b) == artifacts(run_a)
    assert {"model/model.pt", "checkpoints/final.pt", "video/test_episode.gif", "returns.csv"} <= artifacts(run_b)
    headed = "model/assignment_nmi" in run_a.data.metrics  # a model with heads logs its assignment tables
    assert ({f"assignment/iter_{i:03d}.csv" for i in range(3)} <= artifacts(run_b)) == headed
    for i in range(3 if headed else 0):  # the tables themselves
        path = f"assignment/iter_{i:03d}.csv"
        got = [Path(c.download_artifacts(r.info.run_id, path, str(d / "downloaded"))).read_text()
               for c, r, d in ((ca, run_a, cut / "a"), (cb, run_b, cut / "b"))]
        assert got[0] == got[1], path
    temps = [p for p in (cut / "run").rglob("*") if p.name.endswith(".tmp")]
    assert not temps, temps


def test_fault_specs_are_checked():
    assert faults.parse("after_fit:1") == faults.Fault("after_fit", 1, "kill")
    assert faults.parse("worker_mid_chunk:0:hang").action == "hang"
    for bad in ("after_fit", "after_fit:x", "nowhere:1", "after_fit:1:diverge", "learner_fit:1:kill", "a:1:2:3"):
        with pytest.raises(faults.FaultSpecError):
            faults.parse(bad)


def test_the_fill_action_fills_a_disk_to_the_last_byte(tmp_path, monkeypatch):
    monkeypatch.delenv(faults.FILL_ENV, raising=False)
    with pytest.raises(faults.FaultSpecError, match="needs TMCL_FAULT_FILL"):
        faults.parse("after_fit:1:fill")
    monkeypatch.setenv(faults.FILL_ENV, str(tmp_path / "filler"))
    assert faults.parse("after_fit:1:fill").action == "fill"
    disk = tmp_path / "disk"  # a disk of its own, never the machine's: a tmpfs of 1 MiB
    disk.mkdir()
    import subprocess

    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        faults.fill(str(disk / "filler"))
        st = os.statvfs(disk)
        assert st.f_bavail == 0 and (disk / "filler").stat().st_size > 900_000
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)
    monkeypatch.delenv(faults.PAUSE_ENV, raising=False)
    with pytest.raises(faults.FaultSpecError, match="needs TMCL_FAULT_PAUSE"):
        faults.parse("after_checkpoint:1:pause")


@pytest.mark.runtime
def test_malformed_fault_refused_before_anything_starts(tmp_path):
    out = tmcl("train", *RUN, cwd=tmp_path, timeout=60, env={faults.ENV: "after_fitt:1"})
    assert out.returncode == 2 and "TMCL_FAULT='after_fitt:1': expected <point>:<iteration>" in out.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "mlflow.db").exists()


@pytest.mark.runtime
@pytest.mark.slow  # kept out of the default suite's 20 minutes; the slow resume matrix has this point too
def test_run_killed_before_its_first_checkpoint_resumes_from_scratch_in_the_same_run(tmp_path, reference, ray_cluster):
    killed_run(tmp_path, "after_fit:0", env=ray_cluster)
    assert not (tmp_path / "run" / "checkpoints" / "latest.pt").exists()
    c, run = only_run(tmp_path)
    assert run.info.status == "RUNNING"  # SIGKILL: nothing could end it
    out = resumed(tmp_path, ray_cluster)
    assert "starting it again from scratch in MLflow run" in out
    assert_same_run(reference, tmp_path)


@pytest.mark.runtime
@pytest.mark.slow  # kept out of the default suite's 20 minutes
@pytest.mark.parametrize("point", ["before_mlflow_run", "after_mlflow_run"])
def test_a_run_killed_as_its_mlflow_run_starts_is_resumable(tmp_path, reference, ray_cluster, point):
    """run.json comes first, with the run's identity: killed before its MLflow run exists, the resume creates
    it; killed once it exists but before run.json names it, the resume finds it by its identity tag. Either
    way one MLflow run, ending as the uninterrupted one does."""
    import json

    killed_run(tmp_path, f"{point}:0", env=ray_cluster)
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    assert meta["run_id"] is None and meta["identity"]
    c = client(tmp_path)
    exp = c.get_experiment_by_name("tmcl")
    runs = [] if exp is None else c.search_runs([exp.experiment_id])
    if point == "before_mlflow_run":
        assert not runs
    else:
        assert [(r.info.status, r.data.tags["tmcl.identity"]) for r in runs] == [("RUNNING", meta["identity"])]
    out = resumed(tmp_path, ray_cluster)
    assert ("before its MLflow run existed" if point == "before_mlflow_run" else "as its MLflow run") in out
    assert json.loads((tmp_path / "run" / "run.json").read_text())["run_id"] == only_run(tmp_path)[1].info.run_id
    assert_same_run(reference, tmp_path)


@pytest.mark.runtime
@pytest.mark.slow  # kept out of the default suite's 20 minutes (~40 s each on 2 cores)
def test_checkpoint_every_two_iterations_resumes_without_logging_twice(tmp_path, reference, ray_cluster):
    # checkpoints after iterations 1 and 2 only: a kill once iteration 0 is logged leaves no checkpoint,
    # so the resume runs iteration 0 again, and must not log it again
    killed_run(tmp_path, "after_artifacts:0", "--set", "run.checkpoint_every=2", env=ray_cluster)
    assert not (tmp_path / "run" / "checkpoints" / "latest.pt").exists()
    c, run = only_run(tmp_path)
    assert steps(c, run.info.run_id, "test/return") == STEPS[:1]
    resumed(tmp_path, ray_cluster)
    assert_same_run(reference, tmp_path)  # the same run as one checkpointed every iteration


# the standard metrics every family logs at every iteration (GrBAL and ReBAL add their own model/ losses; a
# model with heads its assignment's, HEADED)
STANDARD = ["train/return", "test/return", "test/group0/return", "test/group1/return", "model/loss",
            "plan/ms_per_action", "time/iteration_s",
            "test/normalized_return", "test/model_error_1", "test/model_error_10", "eval_train/model_error_1",
            "eval_train/model_error_10", "worker/restarts", "test/reference/model_error_1", "test/random/model_error_10",
            "test/group1/reference/model_error_10_median", "test/model_error_1_median"]
HEADED = ["model/assignment_nmi", "model/assignment_purity"]


# slow: kept out of the default suite's 20 minutes; every family's smoke run and standard metrics are checked
# in the default suite on test_dashboards' compare sweep
@pytest.mark.runtime
@pytest.mark.slow
@pytest.mark.parametrize("method, fault, own", [
    ("grbal", "after_fit:1", ["model/pre_adaptation", "model/inner_lr"]),
    pytest.param("rebal", "after_metrics:1", ["model/epochs_run"], marks=pytest.mark.slow),
    pytest.param("pearl", "after_collect:1", ["model/q", "model/v", "model/policy", "model/kl", "test/explore_steps"],
                 marks=pytest.mark.slow),
])
def test_baseline_family_runs_every_standard_metric_and_resumes_as_uninterrupted(tmp_path, ray_cluster, method, fault, own):
    """GrBAL and ReBAL through the same driver, workers, checkpoints and MLflow as every method: the smoke
    run logs every standard metric at every iteration (and its family's losses), its files load, and a run
    killed at a fault point and resumed is the uninterrupted one."""
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    ref.mkdir(), cut.mkdir()
    out = tmcl("train", *RUN, "--method", method, cwd=ref, env=ray_cluster)
    assert out.returncode == 0, out.stderr[-3000:]
    c, run = only_run(ref)
    assert run.info.run_name == f"{method}-pendulum-s0" and run.data.params["algo"] == method
    assert not [k for k in run.data.params if k.startswith(("model.", "train."))]  # it reads no such section
    for key in [k for k in STANDARD if method != "pearl" or "model_error" not in k] + own:  # PEARL: no dynamics model
        assert steps(c, run.info.run_id, key) == STEPS, key
    m = run.data.metrics
    # a model without heads has no assignment to report: no scores, no tables
    assert not [k for k in m if k.startswith("model/assignment")]
    assert "assignment" not in {a.path for a in c.list_artifacts(run.info.run_id)}
    if method != "pearl":
        assert 0 < m["test/model_error_1"] < m["test/model_error_10"]
    from tmcl.experiment import load_model, model_from_state

    state = torch.load(ref / "run" / "checkpoints" / "final.pt", weights_only=True)
    saved = load_model(ref / "run" / "model.pt")
    trained = model_from_state(state["learner"]["trainer"]["model"])
    assert type(saved).__name__ == {"grbal": "GrBALModel", "rebal": "ReBALModel", "pearl": "PEARLModel"}[method]
    for k, v in saved.state_dict().items():
        assert torch.equal(v, trained.state_dict()[k]), k
    killed_run(cut, fault, "--method", method, env=ray_cluster)
    resumed(cut, ray_cluster)
    assert_same_run(ref, cut)


@pytest.mark.runtime
def test_killed_rollout_worker_is_survived_with_the_same_transitions(tmp_path, reference, ray_cluster):
    proc = start("train", *RUN, cwd=tmp_path,
                 env={**ray_cluster, faults.ENV: "worker_mid_chunk:1", faults.ONCE_ENV: str(tmp_path / "fired")})
    out, _ = proc.communicate(timeout=300)
    end_session(proc.pid)
    assert proc.returncode == 0, out[-3000:]
    assert "fault point worker_mid_chunk:1: kill" in out
    assert "rollout worker 0 died" in out and "collecting its chunk again" in out
    assert_same_run(reference, tmp_path)
    c, run = only_run(tmp_path)
    assert max(m.value for m in c.get_metric_history(run.info.run_id, "worker/restarts")) == 1


@pytest.mark.runtime
def test_hung_rollout_worker_is_killed_and_its_chunk_collected_again(tmp_path, reference, ray_cluster):
    proc = start("train", *RUN, "--set", "run.chunk_timeout_s=12", cwd=tmp_path,
                 env={**ray_cluster, faults.ENV: "worker_mid_chunk:1:hang", faults.ONCE_ENV: str(tmp_path / "fired")})
    out, _ = proc.communicate(timeout=300)
    end_session(proc.pid)
    assert proc.returncode == 0, out[-3000:]
    assert "fault point worker_mid_chunk:1: hang" in out
    assert "rollout worker 0 did not answer within run.chunk_timeout_s=12 s; killed it" in out
    assert_same_run(reference, tmp_path)


@pytest.mark.runtime
@pytest.mark.slow  # kept out of the default suite's 20 minutes (~40 s each on 2 cores)
def test_divergence_after_a_good_checkpoint_leaves_it_byte_identical(tmp_path, ray_cluster):
    killed_run(tmp_path, "after_artifacts:0", env=ray_cluster)  # iteration 0 complete: a good checkpoint
    latest = tmp_path / "run" / "checkpoints" / "latest.pt"
    good = latest.read_bytes()
    out = tmcl("resume", "run", "--no-progress", cwd=tmp_path, timeout=300,
               env={**ray_cluster, faults.ENV: "learner_fit:1:diverge"})
    assert out.returncode == 1, out.stderr[-3000:]
    assert "model loss diverged at iteration 1" in out.stderr
    assert latest.read_bytes() == good
    assert not (tmp_path / "run" / "checkpoints" / "final.pt").exists()
    _, run = only_run(tmp_path)
    assert run.info.status == "FAILED"


# SIGINT in the slow suite: the default suite's 20 minutes are nearly spent
@pytest.mark.runtime
@pytest.mark.parametrize("sig", [signal.SIGTERM, pytest.param(signal.SIGINT, marks=pytest.mark.slow),
                                 pytest.param(signal.SIGHUP, marks=pytest.mark.slow)],
                         ids=["SIGTERM", "SIGINT", "SIGHUP"])
def test_a_signal_ends_a_run_promptly_and_cleanly_and_it_resumes(tmp_path, reference, ray_cluster, sig):
    """SIGTERM (a scheduler's stop), SIGINT (Ctrl-C) and SIGHUP (its terminal or ssh connection closed) at a
    named point: exit 128 + signal with one line and no traceback, the run KILLED, nothing left running, and
    the resumed run is the uninterrupted one."""
    proc = start("train", *RUN, cwd=tmp_path, env={faults.ENV: "after_collect:0:hang"})
    # the driver hangs inside iteration 0; nothing left running: it stopped its Ray cluster on the way out
    rest = signal_at(proc, "fault point after_collect:0: hang", sig)
    assert proc.returncode == 128 + sig
    assert "Traceback" not in rest and "KeyboardInterrupt" not in rest, rest[-3000:]
    if sig == signal.SIGINT:
        assert "tmcl train: interrupted (continue it with `tmcl resume RUN_DIR`)" in rest
    _, run = only_run(tmp_path)
    assert run.info.status == "KILLED"
    resumed(tmp_path, ray_cluster)
    assert_same_run(reference, tmp_path)



@pytest.mark.runtime
def test_unreachable_ray_address_is_refused(tmp_path):
    out = tmcl("train", *RUN, cwd=tmp_path, timeout=60, env={"RAY_ADDRESS": f"127.0.0.1:{free_port()}"})
    assert out.returncode == 2, out.stderr[-3000:]
    assert "no Ray cluster answers at RAY_ADDRESS=127.0.0.1:" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.runtime
@pytest.mark.slow  # kept out of the default suite's 20 minutes (~40 s each on 2 cores)
def test_a_dead_leftover_cluster_is_not_joined(tmp_path):
    """``ray start --head`` whose processes died without ``ray stop`` leaves its address behind (Ray's
    ``ray_current_cluster`` file); a command without RAY_ADDRESS starts its own cluster regardless."""
    ray_tmp = Path("/tmp") / f"tmclr-{os.getpid()}"  # short: Ray's socket paths have a limit
    env = {"RAY_TMPDIR": str(ray_tmp), "RAY_USAGE_STATS_ENABLED": "0"}
    (ports,) = node_ports(("--port", "--ray-client-server-port"))
    try:
        ray_start(["--head", *flags(ports), "--num-cpus", "1", "--include-dashboard=false", "--disable-usage-stats"],
                  {**os.environ, **env})
        address_file = ray_tmp / "ray" / "ray_current_cluster"
        assert address_file.exists()
        cluster = with_marker(str(ray_tmp))  # every process of that cluster names its temp dir
        assert cluster
        kill_all(cluster)  # SIGKILLed: no `ray stop`, the address file stays
        assert address_file.exists() and not with_marker(str(ray_tmp))
        out = tmcl("train", *RUN, cwd=tmp_path, timeout=180, env=env)
        assert out.returncode == 0, out.stderr[-3000:]
        assert only_run(tmp_path)[1].info.status == "FINISHED"
    finally:
        kill_all(with_marker(str(ray_tmp)))
        shutil.rmtree(ray_tmp, ignore_errors=True)


# every point of an iteration, and the points of iteration 0 (no checkpoint yet); a worker killed in iteration
# 1 is test_killed_rollout_worker_is_survived_with_the_same_transitions (default suite). In the slow suite
# every point at iteration 1 (a resume from a checkpoint) and those of iteration 0 before its checkpoint (a
# resume from scratch); iteration 0's points after its checkpoint (resumed as iteration 1's are) in `make
# test-extended`, to keep CI within its time
MATRIX = [(p, i) for i in (0, 1) for p in faults.ITERATION_POINTS if (p, i) != ("worker_mid_chunk", 1)]
CHECKPOINTED_AT_0 = {("after_checkpoint", 0), ("after_metrics", 0), ("after_artifacts", 0)}


@pytest.mark.runtime
@pytest.mark.parametrize("point, iteration", [
    pytest.param(p, i, id=f"{p}:{i}", marks=pytest.mark.extended if (p, i) in CHECKPOINTED_AT_0 else pytest.mark.slow)
    for p, i in MATRIX])
def test_resume_matrix(tmp_path, reference, ray_cluster, point, iteration):
    fault = f"{point}:{iteration}"
    if point == "worker_mid_chunk":  # survived in the run itself: Ray restarts the worker
        proc = start("train", *RUN, cwd=tmp_path,
                     env={**ray_cluster, faults.ENV: fault, faults.ONCE_ENV: str(tmp_path / "fired")})
        out, _ = proc.communicate(timeout=300)
        end_session(proc.pid)
        assert proc.returncode == 0 and f"fault point {fault}: kill" in out, out[-3000:]
    else:
        killed_run(tmp_path, fault, env=ray_cluster)
        ckpts = tmp_path / "run" / "checkpoints"
        if fault == "mid_checkpoint:1":  # the new checkpoint complete and synced, not renamed; the old one whole
            temps = list(ckpts.glob(".latest.pt.*.tmp"))
            assert len(temps) == 1 and temps[0].stat().st_size > 0
            assert torch.load(ckpts / "latest.pt", weights_only=True)["iteration"] == 0
        if fault == "after_checkpoint:1":  # iteration 1 checkpointed, not logged
            c, run = only_run(tmp_path)
            assert steps(c, run.info.run_id, "test/return") == STEPS[:1]
        resumed(tmp_path, ray_cluster)
    assert_same_run(reference, tmp_path)
    assert client(tmp_path).get_run(only_run(tmp_path)[1].info.run_id).info.status == "FINISHED"


def test_an_armed_fault_point_leaves_pearls_episodes_unchanged(monkeypatch):
    """With a fault point armed (here one that never fires) a rollout worker wraps its agent to count
    planning calls; the wrapper must pass on every hook of the agent, e.g. PEARL's per-episode z
    (``begin_episodes``) and which rows are real (``set_active``), or the training episodes change."""
    from tmcl import config
    from workers.runtime.rollout import RolloutWorker

    cfg = config.resolve("pendulum", "pearl", "smoke", 0, ["run.envs_per_worker=2"]).model_dump()

    def episodes(fault: str | None):
        if fault:
            monkeypatch.setenv(faults.ENV, fault)
        else:
            monkeypatch.delenv(faults.ENV, raising=False)
        worker = RolloutWorker(cfg, 0, threads=1)
        out = worker.sample(split="train", test_group=None, seeds=[11, 12], noise_seed=5, random_actions=False,
                            weights_version=0, weights=None, phase="train", iteration=0)
        return [ep["act"] for ep in out.episodes]

    plain, armed = episodes(None), episodes("worker_mid_chunk:99")
    assert all(np.array_equal(a, b) for a, b in zip(plain, armed, strict=True))


@pytest.mark.runtime
@pytest.mark.slow  # a run, then its resume: ~1 minute
def test_a_full_disk_stops_the_run_with_its_path_and_resume_ends_it_as_the_uninterrupted_run(
        tmp_path, reference, ray_cluster):
    """The run directory on a small tmpfs, filled to the last byte after iteration 1's fit: the next write
    there (its evaluation's files or its checkpoint) fails; the run stops with one line naming the disk,
    iteration 0's checkpoint intact and no temp file; once space is free, `tmcl resume` ends the run as the
    uninterrupted one."""
    import subprocess

    run = tmp_path / "run"
    run.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(run)], capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {mounted.stderr.strip()}")
    try:
        filler = run / "filler"
        out = tmcl("train", *RUN, cwd=tmp_path, timeout=300,
                   env={**ray_cluster, faults.ENV: "after_fit:1:fill", faults.FILL_ENV: str(filler)})
        assert out.returncode == 2, (out.stdout + out.stderr)[-3000:]
        assert f"no space left on the disk that holds {run}" in out.stderr and "Traceback" not in out.stderr
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr
        latest = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)
        assert latest["iteration"] == 0  # the previous checkpoint, intact
        assert not [p for p in run.rglob("*") if p.name.endswith(".tmp")]
        filler.unlink()  # space again
        resumed(tmp_path, ray_cluster)
        assert_same_run(reference, tmp_path)
    finally:
        subprocess.run(["umount", "-l", str(run)], capture_output=True)


@pytest.mark.runtime
@pytest.mark.slow  # a run, then its resume: ~1 minute
def test_a_store_locked_by_another_process_stops_the_run_and_resume_completes_it(tmp_path, reference, ray_cluster):
    """Another process holds the run's SQLite store (an exclusive transaction) as the run is about to log
    iteration 1: past SQLite's wait the run stops with one line naming the store and the resume, exit 2, no
    traceback, its MLflow run RUNNING; once the store is let go, `tmcl resume` ends the run as the
    uninterrupted one."""
    import sqlite3
    import time

    flag = tmp_path / "paused"
    proc = start("train", *RUN, cwd=tmp_path,
                 env={**ray_cluster, faults.ENV: "after_checkpoint:1:pause", faults.PAUSE_ENV: str(flag)})
    holder = None
    try:
        deadline = time.monotonic() + 300
        while not flag.exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()[-3000:]
            time.sleep(0.1)
        holder = sqlite3.connect(tmp_path / "mlflow.db", timeout=30, isolation_level=None)
        holder.execute("BEGIN EXCLUSIVE")  # every writer now waits, then gives up
        flag.unlink()
        out, _ = proc.communicate(timeout=300)
    finally:
        if holder is not None:
            holder.execute("ROLLBACK")
            holder.close()
        end_session(proc.pid)
    assert proc.returncode == 2, out[-3000:]
    assert "stayed locked by another process past SQLite's wait" in out and "`tmcl resume run` completes it" in out
    assert "Traceback" not in out, out[-3000:]
    _, run = only_run(tmp_path)
    assert run.info.status == "RUNNING"
    resumed(tmp_path, ray_cluster)
    assert_same_run(reference, tmp_path)


@pytest.mark.runtime
@pytest.mark.slow  # a run, then its resume: ~1 minute
def test_a_full_disk_under_the_store_stops_the_run_and_resume_completes_it(tmp_path, reference, ray_cluster):
    """The run's SQLite store on a small tmpfs, filled to the last byte after iteration 1's fit: the next
    write of the store fails; the run stops with one line, exit 2, its checkpoints intact; once space is
    free, `tmcl resume` ends the run as the uninterrupted one."""
    import subprocess

    store = tmp_path / "store"
    store.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(store)], capture_output=True,
                             text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {mounted.stderr.strip()}")
    try:
        filler = store / "filler"
        out = tmcl("train", *RUN, "--tracking-uri", f"sqlite:///{store / 'mlflow.db'}", cwd=tmp_path, timeout=300,
                   env={**ray_cluster, faults.ENV: "after_fit:1:fill", faults.FILL_ENV: str(filler)})
        assert out.returncode == 2, (out.stdout + out.stderr)[-3000:]
        assert "no space left for the MLflow store" in out.stderr and "Traceback" not in out.stderr, out.stderr[-3000:]
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr
        filler.unlink()  # space again
        resumed(tmp_path, ray_cluster)
        assert_same_run(reference, tmp_path, store=store)
    finally:
        subprocess.run(["umount", "-l", str(store)], capture_output=True)


class Server:
    """A real `mlflow server` on 127.0.0.1 over one store (SQLite, artifacts in a local directory), that a
    test stops (SIGKILL: connections refused) and starts again on the same port."""

    def __init__(self, tmp: Path):
        self.tmp, self.port = tmp, free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc = None

    def serve(self) -> None:
        import subprocess
        import sys
        import time
        import urllib.request

        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(self.port), "--workers",
             "1", "--backend-store-uri", f"sqlite:///{self.tmp / 'mlflow.db'}", "--no-serve-artifacts",
             "--default-artifact-root", str(self.tmp / "mlruns")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.monotonic() + 120
        while True:
            try:
                with urllib.request.urlopen(f"{self.url}/health", timeout=2):
                    return
            except OSError:
                assert time.monotonic() < deadline, "the mlflow server did not start"
                time.sleep(0.3)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
        if self.proc is not None:
            self.proc.wait()

    def down_under(self, proc, flag: Path, seconds: float | None = None) -> None:
        """Stopped under ``proc``, paused at ``flag`` (which is then removed: it goes on, into refused
        connections); with ``seconds``, started again that long after, ``proc`` alive all the while."""
        import time

        self.stop()
        flag.unlink()
        if seconds is None:
            return
        outage = time.monotonic() + seconds
        while time.monotonic() < outage:
            assert proc.poll() is None, proc.stdout.read()[-3000:]  # it waits, it does not give up
            time.sleep(1)
        self.serve()


# MLflow's client told to retry a request once (by default it retries for about 4 minutes)
BRIEF_RETRIES = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "1", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
                 "MLFLOW_HTTP_REQUEST_TIMEOUT": "10"}


def _paused_before_logging(tmp_path: Path, server: Server, env: dict, also: str = ""):
    """``tmcl train`` against ``server``, paused once iteration 1 is checkpointed and nothing of it logged:
    the process and the pause flag (remove it to let the run go on). ``also``: another fault, at its point."""
    import time

    flag = tmp_path / "paused"
    proc = start("train", *RUN, "--tracking-uri", server.url, cwd=tmp_path,
                 env={**env, faults.ENV: ",".join(["after_checkpoint:1:pause", *filter(None, [also])]),
                      faults.PAUSE_ENV: str(flag)})
    deadline = time.monotonic() + 300
    while not flag.exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()[-3000:]
        time.sleep(0.1)
    return proc, flag


# a minute of outage, past CI's time beside the rest: `make test-extended`, with the same outage under a sweep
# (tests/test_sweep_outage.py); the outage past the client's retries (below) stays in the slow suite
@pytest.mark.runtime
@pytest.mark.extended
def test_the_tracking_server_down_for_a_minute_loses_nothing(tmp_path, reference, ray_cluster):
    """A real `mlflow server` stopped (connections refused) as the run is about to log iteration 1, for a
    minute, then started again on the same port and store: the run waits it out and ends as the
    uninterrupted run, every metric, parameter and artifact logged once, FINISHED."""
    server = Server(tmp_path)
    server.serve()
    proc, flag = _paused_before_logging(tmp_path, server, ray_cluster)
    try:
        server.down_under(proc, flag, seconds=60)
        out, _ = proc.communicate(timeout=600)
        assert proc.returncode == 0, out[-3000:]
    finally:
        end_session(proc.pid)
        server.stop()
    assert_same_run(reference, tmp_path)


@pytest.mark.runtime
@pytest.mark.slow  # two short runs
def test_a_tracking_outage_past_the_clients_retries_stops_the_run_and_resume_completes_it(
        tmp_path, reference, ray_cluster):
    """The server stopped as the run is about to log iteration 1, and MLflow's client told to retry once
    (the default retries for about 4 minutes): the run stops with one line naming the server and the
    resume, exit 2, no traceback, no process left; with the server back, `tmcl resume` ends the run as the
    uninterrupted one, nothing missing."""
    server = Server(tmp_path)
    server.serve()
    proc, flag = _paused_before_logging(tmp_path, server, {**ray_cluster, **BRIEF_RETRIES})
    try:
        server.down_under(proc, flag)
        out, _ = proc.communicate(timeout=300)
    finally:
        end_session(proc.pid)
    assert proc.returncode == 2, out[-3000:]
    assert f"the tracking server {server.url} did not answer" in out and "`tmcl resume run` completes it" in out
    assert "Traceback" not in out
    try:
        server.serve()
        resumed(tmp_path, ray_cluster)  # the store from run.json
    finally:
        server.stop()
    assert_same_run(reference, tmp_path)


@pytest.mark.runtime
@pytest.mark.slow  # two short runs
def test_a_server_back_before_the_stopped_run_exits_leaves_it_resumable(tmp_path, reference, ray_cluster):
    """The outage above, with the server answering again between the run's decision to stop and its
    process's exit (fault point after_outage): MLflow's exit hook would end the active run FINISHED then, and
    a FINISHED run was refused by `tmcl resume`. The run stays RUNNING, and the resume completes it as the
    uninterrupted one."""
    import time

    server = Server(tmp_path)
    server.serve()
    proc, flag = _paused_before_logging(tmp_path, server, {**ray_cluster, **BRIEF_RETRIES},
                                        also="after_outage:0:pause")
    try:
        server.down_under(proc, flag)
        deadline = time.monotonic() + 300
        while not flag.exists():  # paused again, at the exit the outage leads to
            assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()[-3000:]
            time.sleep(0.1)
        server.serve()  # back before the process exits
        flag.unlink()
        out, _ = proc.communicate(timeout=300)
    finally:
        end_session(proc.pid)
    assert proc.returncode == 2, out[-3000:]
    _, run = only_run(tmp_path)
    assert run.info.status == "RUNNING"
    try:
        resumed(tmp_path, ray_cluster)
    finally:
        server.stop()
    assert_same_run(reference, tmp_path)
