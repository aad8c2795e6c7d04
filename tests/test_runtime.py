"""The experiment runtime for real: `tmcl train` / `tmcl resume` as subprocesses, on a local Ray
cluster, tracked in a real MLflow SQLite store; bad input refused. (Kills, hangs and signals at named
fault points: tests/test_faults.py.)"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from tmcl import envs as tenvs
from tmcl.config import ExperimentConfig
from tmcl.families.ensemble.model import DynamicsEnsemble

from runs import only_run, refused, steps, tmcl

pytestmark = pytest.mark.runtime  # starts Ray, MLflow servers or tmcl runs: not in `make test-fast`

SMOKE = ["--env", "pendulum", "--method", "tmcl", "--preset", "smoke", "--no-progress"]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """One finished smoke run (its directory and its `tmcl train` output), made once for the module: the
    end-to-end test reads it, the resume test damages a copy of its run directory."""
    d = tmp_path_factory.mktemp("smoke")
    out = tmcl("train", *SMOKE, "--run-dir", "run", "--register-model", "tmcl-pendulum", cwd=d)
    assert out.returncode == 0, out.stderr[-3000:]
    return d, out


def test_smoke_run_end_to_end(smoke, monkeypatch):
    tmp_path, out = smoke
    assert "random actions:" in out.stdout and "mlflow ui --backend-store-uri sqlite:///" in out.stdout
    c, run = only_run(tmp_path)
    assert run.info.status == "FINISHED"
    assert run.info.run_name == "tmcl-pendulum-s0"
    assert {run.data.tags[k] for k in ("env", "method", "seed", "preset")} == {"pendulum", "tmcl", "0", "smoke"}
    assert run.data.params["model.num_heads"] == "3" and run.data.params["plan.horizon"] == "5"
    # smoke: 2 iterations x 2 episodes x 20 steps; step = training env steps so far
    expected = [40, 80]
    for key in ["train/return", "test/return", "test/group0/return", "test/group1/return", "model/loss",
                "model/assignment_nmi", "model/assignment_purity", "plan/ms_per_action", "time/iteration_s",
                "model/assignment_nmi_max", "model/assignment_purity_max", "model/assignment_nmi_ratio",
                "test/normalized_return", "test/model_error_1", "test/model_error_10", "eval_train/model_error_1",
                "eval_train/model_error_10"] + [f"test/group{g}/{m}" for g in (0, 1)
                                           for m in ("model_error_1", "model_error_10", "normalized_return")]:
        assert steps(c, run.info.run_id, key) == expected, key
    m = run.data.metrics
    # the scores and the most these heads and parameters allow (values: tests/test_diagnostics.py)
    for key in ("nmi", "purity"):
        assert 0 <= m[f"model/assignment_{key}"] <= m[f"model/assignment_{key}_max"] <= 1
        assert m[f"model/assignment_{key}_ratio"] == pytest.approx(
            m[f"model/assignment_{key}"] / m[f"model/assignment_{key}_max"])
    for g in (0, 1):  # the references, once: the ceiling of an exact model is above random actions
        assert steps(c, run.info.run_id, f"ref/group{g}/true_dynamics_return") == [0]
        assert m[f"ref/group{g}/true_dynamics_return"] > m[f"ref/group{g}/random_return"]
        assert m[f"test/group{g}/normalized_return"] == pytest.approx(
            (m[f"test/group{g}/return"] - m[f"ref/group{g}/random_return"])
            / (m[f"ref/group{g}/true_dynamics_return"] - m[f"ref/group{g}/random_return"]))
        assert 0 < m[f"test/group{g}/model_error_1"] < m[f"test/group{g}/model_error_10"]
    arts = {a.path for a in c.list_artifacts(run.info.run_id)}
    assert {"config.yaml", "returns.csv", "assignment", "checkpoints", "model", "video"} <= arts
    assert run.data.tags["video"].startswith("video/test_episode.gif")
    # the video replays the final iteration's test episode of group 0 (its only one here): the same return
    assert run.data.tags["video"].endswith(f"return {m['test/group0/return']:.1f}"), run.data.tags["video"]
    assign = {a.path for a in c.list_artifacts(run.info.run_id, "assignment")}
    assert {"assignment/iter_000.csv", "assignment/iter_000.png", "assignment/iter_001.png"} <= assign
    # the checkpoint restores: config, model and store
    run_dir = tmp_path / "run"
    state = torch.load(run_dir / "checkpoints" / "final.pt", weights_only=True)
    assert state["iteration"] == 1 and state["total_steps"] == 80
    assert state["mlflow_run_id"] == run.info.run_id
    from workers.runtime.learner import Learner

    learner = Learner(state["config"])
    assert learner.set_state(state["learner"]) == 80
    model = DynamicsEnsemble.load(run_dir / "model.pt")
    for k, v in model.state_dict().items():
        assert torch.equal(v, learner.model.state_dict()[k]), k
    ExperimentConfig.model_validate(state["config"])
    # the MLflow model (tmcl flavor): loads by run and by registry without unpickling
    # runs:/ and models:/ resolve against the current tracking URI: this store's, then back (set_tracking_uri
    # exports MLFLOW_TRACKING_URI, which monkeypatch takes back after the test)
    import mlflow.pyfunc

    from workers.infra.model_flavor import load_model

    before = mlflow.get_tracking_uri()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlflow.db'}")
    try:
        loaded_models = [load_model(u) for u in (f"runs:/{run.info.run_id}/model", "models:/tmcl-pendulum/1")]
        with open(mlflow.pyfunc.get_model_dependencies(f"runs:/{run.info.run_id}/model")) as f:
            reqs_text = f.read()
    finally:
        mlflow.set_tracking_uri(before)
    for loaded in loaded_models:
        assert isinstance(loaded, DynamicsEnsemble)
        n, k = 4, loaded.context_len
        obs, act = torch.randn(loaded.ensemble_size, n, loaded.obs_dim), torch.rand(loaded.ensemble_size, n, 1) * 2 - 1
        hist = (torch.randn(n, k, loaded.obs_dim) * 0.1, torch.rand(n, k, 1) * 2 - 1, torch.ones(n, k))
        with torch.no_grad():
            got = loaded(obs, act, loaded.encode_context(*hist))
            want = model.predict(obs, act, model.encode_context(*hist))
        assert all(torch.equal(g, w) for g, w in zip(got, want, strict=True))
        assert got[0].shape == (loaded.ensemble_size, 3, n, loaded.obs_dim)  # every head
    assert "its model:  workers.infra.model_flavor.load_model('runs:/" in out.stdout
    # its pip requirements: what loading it imports, pinned to this machine's versions
    from workers.infra.tracking import MODEL_REQUIREMENTS

    pinned = dict(line.split("==") for line in reqs_text.split() if "==" in line)
    assert set(MODEL_REQUIREMENTS) <= set(pinned) and pinned["torch"] == torch.__version__.split("+")[0]


# slow (30-45 s each): the default suite's 20 minutes are nearly spent
@pytest.mark.slow
@pytest.mark.parametrize("slug", ["hopper", "slim_humanoid", "halfcheetah", "crippled_ant"])
def test_mujoco_smoke_run_logs_the_exact_simulator_reference_and_shared_episode_errors(slug, tmp_path, ray_cluster):
    """Each MuJoCo env end to end (on the session's cluster): the exact-simulator reference at step 0, a
    normalized return and the model errors on the own, the random and the reference episodes (mean and
    median over dimensions), every iteration, and the episode video rendered with MUJOCO_GL=egl."""
    out = tmcl("train", "--env", slug, "--preset", "smoke", "--no-progress", "--run-dir", "run", cwd=tmp_path,
               env={**ray_cluster, "TMCL_CACHE_DIR": str(tmp_path / "cache")})
    assert out.returncode == 0, out.stderr[-3000:]
    assert "normalized:" in out.stdout and "(own / random / reference episodes; median over" in out.stdout, out.stdout
    c, run = only_run(tmp_path)
    m, groups = run.data.metrics, range(len(tenvs.spec(slug).test_groups))
    for g in groups:
        assert steps(c, run.info.run_id, f"ref/group{g}/true_dynamics_return") == [0]
        assert m[f"ref/group{g}/true_dynamics_return"] > m[f"ref/group{g}/random_return"]
        assert m[f"test/group{g}/normalized_return"] == pytest.approx(
            (m[f"test/group{g}/return"] - m[f"ref/group{g}/random_return"])
            / (m[f"ref/group{g}/true_dynamics_return"] - m[f"ref/group{g}/random_return"]))
        for kind in ("", "random/", "reference/"):
            for k in (1, 10):
                assert steps(c, run.info.run_id, f"test/group{g}/{kind}model_error_{k}") == [40, 80]
                assert m[f"test/group{g}/{kind}model_error_{k}"] > 0
                assert m[f"test/group{g}/{kind}model_error_{k}_median"] > 0
            assert m[f"test/group{g}/{kind}model_error_1"] < m[f"test/group{g}/{kind}model_error_10"]
    for key in ("normalized_return", "reference/model_error_1", "random/model_error_10_median"):
        assert m[f"test/{key}"] == pytest.approx(np.mean([m[f"test/group{g}/{key}"] for g in groups]))
    # the reference was computed once and cached: its returns and its episodes
    assert len(list((tmp_path / "cache" / "references").glob("*.json"))) == len(groups)
    assert len(list((tmp_path / "cache" / "references").glob("*.pt"))) == len(groups)
    assert run.data.tags["video"].startswith("video/test_episode.gif"), run.data.tags["video"]
    if slug == "crippled_ant":  # the errors' training scale saw every training leg: none of their joints is still
        scale = np.asarray(torch.load(tmp_path / "run" / "checkpoints" / "final.pt", weights_only=True)
                           ["references"]["scale"]["train"])
        joints = scale[[*range(7, 15), *range(21, 29)]]  # the 8 leg joints' angles and velocities
        assert (joints > 0.05 * np.median(joints)).all(), joints


# bad configurations, tracking URIs and run directories: tests/test_bad_inputs.py


def test_resume_refuses_missing_and_corrupt_checkpoints(tmp_path, smoke):
    code, _, err = refused("resume", "nowhere", cwd=tmp_path)
    assert code == 2 and "is not a run directory" in err
    shutil.copytree(smoke[0] / "run", tmp_path / "run")  # a finished run's directory, to damage
    run_files = [p for p in (tmp_path / "run").rglob("*") if p.is_file()]
    assert not [p for p in run_files if p.name.startswith(".")], run_files  # durable writes leave no temp
    latest = tmp_path / "run" / "checkpoints" / "latest.pt"
    good = latest.read_bytes()
    latest.write_bytes(good[: len(good) // 2])
    stale = latest.parent / ".latest.pt.k1ll3d.tmp"  # what a kill in the middle of a checkpoint write leaves
    stale.write_bytes(good[:100])
    code, _, err = refused("resume", "run", cwd=tmp_path)
    assert code == 2 and "is corrupt or not a checkpoint" in err
    assert not stale.exists()
    latest.unlink()
    code, _, err = refused("resume", "run", cwd=tmp_path)
    assert code == 2 and "no checkpoint at" in err
    # a second train into the same run dir is refused instead of overwriting it
    code, _, err = refused("train", *SMOKE, "--run-dir", "run", cwd=tmp_path)
    assert code == 2 and "already holds a run" in err


def test_resume_refuses_what_it_cannot_honour_and_leaves_the_mlflow_run_alone(tmp_path, smoke):
    """A damaged or edited run directory, and a finished run: exit 2, one line, before Ray starts; the MLflow
    run keeps its status and its artifacts (no second model)."""
    c, run = only_run(smoke[0])
    artifacts = sorted(a.path for a in c.list_artifacts(run.info.run_id))
    versions = len(c.search_model_versions("name='tmcl-pendulum'"))
    meta_text = (smoke[0] / "run" / "run.json").read_text()
    config_text = (smoke[0] / "run" / "config.yaml").read_text()
    cases = [
        ("run.json", "{not json", "run.json cannot be read (JSONDecodeError"),
        ("run.json", '{"tracking_uri": "sqlite:///x.db", "experiment": "tmcl"}', "run.json lacks run_id"),
        ("config.yaml", config_text.replace("horizon: 5", "horizon: 0"),
         "config.yaml is not a valid configuration (invalid configuration: plan.horizon: Input should be greater"),
        ("config.yaml", ": [", "config.yaml cannot be read (ParserError)"),
        ("config.yaml", config_text.replace("horizon: 5", "horizon: 6"),
         "differs from the configuration its checkpoint was made with: plan.horizon (5 in the checkpoint, 6 in "
         "config.yaml)"),
        ("config.yaml", config_text.replace("method: tmcl", "method: pets").replace("num_heads: 3", "num_heads: 1"),
         "config.yaml is not a configuration this version runs (model.context_at='heads' contradicts method 'pets'"),
        (None, None, "finished (all 2 of its iterations are done): nothing to resume; for a longer run start a new "
                     "one (`tmcl train --env pendulum --method tmcl --preset smoke --seed 0 --set run.iterations=N`)"),
        # run.json's fields, its identity against the MLflow run's, config.yaml against what the run logged
        ("run.json", json.dumps({**json.loads(meta_text), "register_model": "a/b"}), "Invalid model name 'a/b'"),
        ("run.json", meta_text.replace(json.loads(meta_text)["run_id"], "not-a-run-id"),
         "run_id 'not-a-run-id' is not an MLflow run id (32 hex digits)"),
        ("run.json", meta_text.replace(json.loads(meta_text)["identity"], "0" * 32),
         f"whose identity tag {json.loads(meta_text)['identity']} is not run.json's {'0' * 32}: the run directory and "
         "the MLflow run are of two runs"),
        ("config.yaml", config_text.replace("method: tmcl", "method: tmlc"),
         "config.yaml is not a configuration this version runs (unknown method 'tmlc'"),
        # the checkpoint made by other code: refused, and with --allow-code-change the finished run's own
        # refusal comes next (the code check passed)
        ("checkpoints/latest.pt", "other code", "checkpoint was made by other code than this (commit 0000000000"),
        ("checkpoints/latest.pt", "other code, allowed", "finished (all 2 of its iterations are done)"),
    ]
    for i, (name, text, message) in enumerate(cases):
        d = tmp_path / f"case{i}"
        shutil.copytree(smoke[0] / "run", d)
        allow = []
        if name == "checkpoints/latest.pt":
            state = torch.load(d / name, weights_only=True)
            state["code"] = {**state["code"], "commit": "0" * 40}
            torch.save(state, d / name)
            allow = ["--allow-code-change"] if "allowed" in text else []
        elif name:
            (d / name).write_text(text)
        code, out, err = refused("resume", str(d), *allow, cwd=smoke[0])
        assert code == 2, (name, out[-2000:], err[-2000:])
        assert message in err, (message, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert c.get_run(run.info.run_id).info.status == "FINISHED"
    assert sorted(a.path for a in c.list_artifacts(run.info.run_id)) == artifacts
    assert len(c.search_model_versions("name='tmcl-pendulum'")) == versions  # no second model registered
    assert (smoke[0] / "run" / "run.json").read_text() == meta_text


def test_diverging_loss_fails_the_run_clearly(tmp_path, ray_cluster):  # on the session's cluster
    # the learner's own fault point sets a learning rate of 1e12 (above train.lr's range, which --set refuses)
    out = tmcl("train", *SMOKE, "--run-dir", "run", cwd=tmp_path, env={**ray_cluster, "TMCL_FAULT": "learner_fit:0:diverge"})
    assert out.returncode == 1, out.stderr[-3000:]
    assert "model loss diverged at iteration" in out.stderr
    _, run = only_run(tmp_path)
    assert run.info.status == "FAILED"
    assert not (tmp_path / "run" / "checkpoints" / "final.pt").exists()


def test_a_run_has_one_driver_resume_waits_for_the_live_one(tmp_path):
    """`tmcl resume` of a run whose driver still runs: refused with that driver's PID, one line, before Ray,
    and the live driver's temp files left alone; the driver then finishes as if nothing had happened, and
    its finished run directory holds no lock."""
    import os
    import signal

    from runs import end_session, start

    flag, stale = tmp_path / "paused", tmp_path / "run" / ".config.yaml.l1ve.tmp"
    proc = start("train", *SMOKE, "--run-dir", "run", cwd=tmp_path,
                 env={"TMCL_FAULT": "after_fit:0:pause", "TMCL_FAULT_PAUSE": str(flag)})
    try:
        for line in proc.stdout:  # the driver is paused at its fault point, the run directory in use
            if "fault point after_fit:0" in line:
                break
        while not flag.exists():  # written just after that line
            os.sched_yield()
        stale.write_text("a live writer's temp file")
        code, _, err = refused("resume", "run", cwd=tmp_path)
        assert code == 2 and f"run in use by PID {proc.pid}: " in err and len(err.strip().splitlines()) == 1, err
        assert stale.exists()
        # a second train there is refused too: the directory holds the live run
        code, _, err = refused("train", *SMOKE, "--run-dir", "run", cwd=tmp_path)
        assert code == 2 and "already holds a run" in err, err
        stale.unlink()
        flag.unlink()  # the driver goes on
        out, _ = proc.communicate(timeout=300)
        assert proc.returncode == 0, out[-3000:]
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        end_session(proc.pid)
    assert not (tmp_path / "run" / ".tmcl.lock").exists()


@pytest.mark.slow  # two runs side by side: ~1 minute, out of the default suite's 20
def test_two_runs_started_at_once_on_a_fresh_store_both_finish(tmp_path):
    """Two `tmcl train` with default run names, started together on one SQLite store that does not exist
    yet: each gets a directory of its own and both finish (the store's schema is made once, under a lock;
    WAL keeps the two writers from failing each other)."""
    import sqlite3

    from runs import end_session, runs_of, start

    procs = [start("train", *SMOKE, cwd=tmp_path) for _ in range(2)]
    try:
        outs = [p.communicate(timeout=600)[0] for p in procs]
    finally:
        for p in procs:
            end_session(p.pid)
    assert [p.returncode for p in procs] == [0, 0], [o[-2000:] for o in outs]
    dirs = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(dirs) == 2 and all(d.startswith("tmcl-pendulum-s0-") for d in dirs), dirs
    _, runs = runs_of(tmp_path, "tmcl")
    assert sorted(r.info.status for r in runs) == ["FINISHED", "FINISHED"]
    with sqlite3.connect(tmp_path / "mlflow.db") as con:
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
