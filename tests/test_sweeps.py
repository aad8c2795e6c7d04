"""Sweeps on real Ray Tune with a real MLflow store: nesting, retries from checkpoints, resume."""

from __future__ import annotations

import os
import re
import shutil
import signal
import tempfile
from pathlib import Path

import mlflow
import psutil
import pytest

from sweeps.runner import plan_trials
from tmcl.config import ConfigError
from tmcl.sweeps import SWEEPS
from workers.infra import faults

from procs import with_marker
from runs import end_session, runs_of, signal_at, start, tmcl

SMOKE = ["--env", "pendulum", "--preset", "smoke", "--seeds", "1"]


def test_registered_sweeps_are_the_papers():
    assert [v.overrides[0][1] for v in SWEEPS["ablate-heads"].variants] == [2, 3, 4, 5, 8]
    assert [v.overrides[0][1] for v in SWEEPS["ablate-segment"].variants] == [1, 5, 10, 20, 30]
    assert [v.overrides[0][1] for v in SWEEPS["ablate-selection"].variants] == [1, 5, 10, 20, 30]
    assert {v.method for v in SWEEPS["compare"].variants} == {
        "tmcl", "pets", "mh_pets", "mcl", "cadm", "tmcl_no_context", "tmcl_non_adaptive", "grbal", "rebal", "pearl"}
    assert [v.method for v in SWEEPS["study"].variants] == ["tmcl", "pets", "mh_pets", "tmcl_non_adaptive",
                                                            "tmcl_no_context"]
    assert [v.overrides for v in SWEEPS["dtype"].variants] == [(("plan.dtype", "float32"),),
                                                                (("plan.dtype", "bfloat16"),)]
    assert [v.run_name("pendulum", 0) for v in SWEEPS["dtype"].variants] == ["tmcl-float32-pendulum-s0",
                                                                           "tmcl-bfloat16-pendulum-s0"]
    labels = [v.label for v in SWEEPS["paper"].variants]
    assert len(labels) == len(set(labels)) == 10 + 3 * 4 - 1  # M = 1 is MCL, run once
    configs = [tuple(sorted(plan_trials(SWEEPS["paper"], ["pendulum"], "smoke", 1, [])[i]["cfg"].items(),
                            key=lambda kv: kv[0])) for i in range(len(labels))]
    assert len({repr(c) for c in configs}) == len(labels)  # no two variants are the same configuration
    trials = plan_trials(SWEEPS["ablate-heads"], ["pendulum", "cartpole_swingup"], "smoke", 3, [])
    assert len(trials) == 2 * 5 * 3
    assert sorted({t["cfg"]["model"]["num_heads"] for t in trials}) == [2, 3, 4, 5, 8]


# bad sweep arguments: tests/test_bad_inputs.py


def test_resume_refuses_a_sweep_directory_others_could_have_written(tmp_path):
    """Resuming unpickles Tune's state: a file there writable by its group or every user, or (as root can arrange) owned by
    another user, is refused with the file and the fix; a directory only its owner wrote is accepted.
    (The command-level refusal: tests/test_bad_inputs.py.)"""
    from sweeps.runner import check_trusted

    sweep = tmp_path / "sweep"
    (sweep / "trial").mkdir(parents=True)
    planted = sweep / "trial" / "tuner.pkl"
    planted.write_bytes(b"not read")
    planted.chmod(0o666)
    with pytest.raises(ConfigError, match=f"{re.escape(str(planted))} is writable by every user.*chmod -R go-w"):
        check_trusted(sweep)
    planted.chmod(0o664)  # its group can write it: refused too
    with pytest.raises(ConfigError, match=f"{re.escape(str(planted))} is writable by its group"):
        check_trusted(sweep)
    planted.chmod(0o644)
    check_trusted(sweep)
    (sweep / "trial").chmod(0o777)
    with pytest.raises(ConfigError, match="trial is writable by every user"):
        check_trusted(sweep)
    (sweep / "trial").chmod(0o755)
    if os.geteuid() == 0:  # only root can give a file away
        os.chown(planted, 65534, 65534)
        with pytest.raises(ConfigError, match=f"{re.escape(str(planted))} belongs to uid 65534"):
            check_trusted(sweep)


def test_plan_refuses_bad_values():
    with pytest.raises(ConfigError, match="plan.horizon"):
        plan_trials(SWEEPS["compare"], ["pendulum"], "smoke", 1, ["plan.horizon=0"])


@pytest.mark.slow  # 85 s; kept out of the default suite's 20 minutes (the compare sweep of test_dashboards and the
# job-submitted ablate-heads sweep of test_job_submit stay in it)
@pytest.mark.runtime
def test_smoke_ablate_heads_sweep_nests_five_children(tmp_path):
    # two trials at a time on the default SQLite store: through the sweep's own mlflow server
    out = tmcl("sweep", "ablate-heads", *SMOKE, "--storage-path", "results", "--max-concurrent", "2", cwd=tmp_path)
    assert out.returncode == 0, (out.stdout + out.stderr)[-4000:]
    assert "trials log through an mlflow server on http://127.0.0.1:" in out.stdout
    assert "database is locked" not in out.stdout + out.stderr
    _, alive = psutil.wait_procs(with_marker(str(tmp_path / "mlflow.db")), timeout=30)
    assert not alive, "the sweep's mlflow server outlived it"
    # its log lived in a private directory (0700), removed with the server
    logdir = Path(re.search(r"its log, while it runs: (\S+)\)", out.stdout).group(1)).parent
    assert logdir.parent == Path(tempfile.gettempdir()) and not logdir.exists()
    c, runs = runs_of(tmp_path, "sweep-ablate-heads")
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(parents) == 1 and len(children) == 5
    parent = parents[0]
    assert parent.data.tags["sweep"] == "ablate-heads" and parent.data.tags["env"] == "pendulum"
    assert {r.data.tags["mlflow.parentRunId"] for r in children} == {parent.info.run_id}
    assert sorted(int(r.data.params["swept.model.num_heads"]) for r in children) == [2, 3, 4, 5, 8]
    for r in children:
        assert r.info.status == "FINISHED"
        assert sorted(m.step for m in c.get_metric_history(r.info.run_id, "test/return")) == [40, 80]
        assert {"config.yaml", "returns.csv", "assignment"} <= {a.path for a in c.list_artifacts(r.info.run_id)}
        assert r.info.artifact_uri.startswith(str(tmp_path / "mlruns"))  # where a direct SQLite client puts them
    assert sorted(r.info.run_name for r in children) == [f"tmcl-H{h}-pendulum-s0" for h in (2, 3, 4, 5, 8)]
    spans = sorted((r.info.start_time, r.info.end_time) for r in children)
    assert any(b[0] < a[1] for a, b in zip(spans, spans[1:], strict=False)), "no two trials ran at once"
    summary = Path(c.download_artifacts(parent.info.run_id, "summary.csv", str(tmp_path)))
    import pandas as pd

    table = pd.read_csv(summary)
    assert len(table) == 5 and set(table["seeds"]) == {1}
    finals = {r.data.tags["variant"]: r.data.metrics["test/return"] for r in children}
    for _, row in table.iterrows():
        assert row["mean"] == pytest.approx(finals[row["variant"]], abs=0.05)  # rounded to one decimal
    assert "mean" in out.stdout and "resume it: tmcl sweep --resume" in out.stdout


def test_restarted_trial_supersedes_the_run_its_killed_attempt_left_running(tmp_path):
    from workers.infra.tracking import Tracker

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    tracker = Tracker(uri, "sweep-x")
    parent = tracker.create_parent("x", {"sweep": "x"}, {})
    # a killed attempt of trial "t1" (never ended), a finished "t2", and an unrelated RUNNING "t1" run
    # outside the sweep: only the first may be touched
    exp = tracker.client.get_experiment_by_name("sweep-x").experiment_id
    orphan = tracker.client.create_run(exp, tags={"mlflow.parentRunId": parent, "trial": "t1"}).info.run_id
    done = tracker.client.create_run(exp, tags={"mlflow.parentRunId": parent, "trial": "t2"}).info.run_id
    tracker.client.set_terminated(done, "FINISHED")
    other = tracker.client.create_run(exp, tags={"trial": "t1"}).info.run_id
    new = tracker.start("again", {"trial": "t1"}, {}, "", parent_run_id=parent)
    try:
        assert tracker.supersede(parent, "t1") == [orphan]
    finally:
        tracker.end()
    c = mlflow.MlflowClient(uri)
    assert c.get_run(orphan).info.status == "KILLED"
    assert c.get_run(orphan).data.tags["superseded_by"] == new
    assert c.get_run(done).info.status == "FINISHED" and c.get_run(other).info.status == "RUNNING"
    assert c.get_run(new).info.status == "FINISHED"


LONG = ["--env", "pendulum", "--preset", "smoke", "--seeds", "1", "--set", "run.iterations=4",
        "--set", "run.episode_len=60", "--set", "plan.candidates=32"]


@pytest.mark.slow
@pytest.mark.runtime
def test_killed_trial_is_retried_from_its_checkpoint(tmp_path):
    # checkpoints after iterations 1 and 3 only; the first trial to log iteration 2 is SIGKILLed before it
    # reports it to Tune: Tune retries it from iteration 1's checkpoint, so iteration 2 runs again, and
    # is logged only once
    proc = start("sweep", "ablate-heads", *LONG, "--only", "tmcl-H2,tmcl-H3", "--set", "run.checkpoint_every=2",
                 "--storage-path", "results",
                 cwd=tmp_path, env={faults.ENV: "after_artifacts:2", faults.ONCE_ENV: str(tmp_path / "fired")})
    out, _ = proc.communicate(timeout=900)
    end_session(proc.pid)
    assert proc.returncode == 0, out[-4000:]
    assert (tmp_path / "fired").exists()
    c, runs = runs_of(tmp_path, "sweep-ablate-heads")
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(children) == 2  # the retried trial continued its own MLflow run
    for r in children:
        assert r.info.status == "FINISHED"
        steps = sorted(m.step for m in c.get_metric_history(r.info.run_id, "test/return"))
        assert steps == [120, 240, 360, 480], steps  # 2 episodes x 60 steps per iteration; retried from the checkpoint: no iteration twice


@pytest.mark.extended  # 3-6 minutes on 2 cores: past CI's time beside the SIGTERM sweep test, `make test-extended`
@pytest.mark.runtime
def test_interrupted_sweep_resumes_without_rerunning_finished_trials(tmp_path):
    # the sweep driver SIGKILLs itself once its second trial has ended; two rollout workers per trial
    # on half a CPU each (--set that the resumed sweep must keep to schedule its trials)
    proc = start("sweep", "ablate-heads", *LONG, "--only", "tmcl-H2,tmcl-H3,tmcl-H4", "--set", "run.num_workers=2",
                 "--set", "run.worker_cpus=0.5", "--storage-path", "results",
                 "--max-concurrent", "1", cwd=tmp_path, env={faults.ENV: "sweep_after_trial:1"})
    out, _ = proc.communicate(timeout=900)
    end_session(proc.pid)
    assert proc.returncode == -signal.SIGKILL and "fault point sweep_after_trial:1: kill" in out, out[-4000:]
    # the sweep's mlflow server (in a session of its own) follows the killed sweep
    _, alive = psutil.wait_procs(with_marker(str(tmp_path / "mlflow.db")), timeout=30)
    assert not alive, [p.cmdline() for p in alive]
    c, runs = runs_of(tmp_path, "sweep-ablate-heads")
    finished_before = {r.info.run_id for r in runs
                       if "mlflow.parentRunId" in r.data.tags and r.info.status == "FINISHED"}
    assert len(finished_before) == 2
    path = next((tmp_path / "results").glob("ablate-heads-*"))
    out = tmcl("sweep", "--resume", str(path), cwd=tmp_path)
    assert out.returncode == 0, (out.stdout + out.stderr)[-4000:]
    c, runs = runs_of(tmp_path, "sweep-ablate-heads")
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    by_heads: dict[str, list] = {}
    for r in children:
        by_heads.setdefault(r.data.params["swept.model.num_heads"], []).append(r)
    assert sorted(by_heads, key=int) == ["2", "3", "4"]
    for rs in by_heads.values():
        done = [r for r in rs if r.info.status == "FINISHED"]
        assert len(done) == 1  # each configuration finished exactly once
        for r in rs:  # an attempt killed before its first checkpoint was superseded, not left RUNNING
            if r.info.status != "FINISHED":
                assert r.info.status == "KILLED" and r.data.tags["superseded_by"] == done[0].info.run_id
    for rid in finished_before:  # finished trials were not rerun: their runs are untouched and unique
        assert c.get_run(rid).info.status == "FINISHED"
        steps = [m.step for m in c.get_metric_history(rid, "test/return")]
        assert sorted(steps) == [120, 240, 360, 480]


# SIGTERM in the slow suite; SIGINT, which resumes the sweep afterwards (~6 minutes on 2 cores; what the resume
# does is test_interrupted_sweep_resumes_without_rerunning_finished_trials), in `make test-extended`
@pytest.mark.parametrize("sig", [pytest.param(signal.SIGINT, marks=pytest.mark.extended),
                                 pytest.param(signal.SIGTERM, marks=pytest.mark.slow)], ids=["SIGINT", "SIGTERM"])
@pytest.mark.runtime
def test_a_signal_on_a_sweep_kills_its_runs_cleanly_and_resume_finishes_it(tmp_path, sig):
    """A real SIGINT (Ctrl-C) or SIGTERM (a scheduler's stop) while the second of two trials (H=3) hangs
    after its first checkpoint: exit 128 + signal with one line, the parent and that trial's run KILLED, the
    finished trial untouched, nothing left in the temp directory or running; after Ctrl-C, `tmcl sweep
    --resume` then finishes H=3 from its checkpoint in its own run (the resume is the same after either)."""
    # the sweep's temp directory, and Ray's outside it (short: Ray's socket paths have a limit)
    tmp, ray_tmp = Path(tempfile.mkdtemp(prefix="tmclc-", dir="/tmp")), Path(f"/tmp/tmclr-{os.getpid()}")
    env = {"TMPDIR": str(tmp), "RAY_TMPDIR": str(ray_tmp)}
    try:
        _signal_then_resume(tmp_path, tmp, env, sig, resume=sig == signal.SIGINT)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(ray_tmp, ignore_errors=True)


def _signal_then_resume(tmp_path: Path, tmp: Path, env: dict, sig: int, resume: bool) -> None:
    proc = start("sweep", "ablate-heads", *LONG, "--only", "tmcl-H2,tmcl-H3", "--storage-path", "results",
                 "--max-concurrent", "1", cwd=tmp_path,
                 env={faults.ENV: "after_collect:1:hang", faults.WHERE_ENV: "model.num_heads=3", **env})
    out = signal_at(proc, "fault point after_collect:1: hang", sig, timeout=180)
    assert proc.returncode == 128 + sig, out[-4000:]
    assert "Traceback" not in out, out[-4000:]
    path = next((tmp_path / "results").glob("ablate-heads-*"))
    assert f"tmcl sweep: interrupted; continue it with `tmcl sweep --resume {path}`" in out
    assert not ours(tmp), ours(tmp)  # no trial dir, no server log
    c, runs = runs_of(tmp_path, "sweep-ablate-heads")
    parent = next(r for r in runs if "mlflow.parentRunId" not in r.data.tags)
    children = {r.data.params["swept.model.num_heads"]: r for r in runs if "mlflow.parentRunId" in r.data.tags}
    assert parent.info.status == "KILLED" and parent.data.tags["interrupted"] == signal.Signals(sig).name
    assert sorted(children) == ["2", "3"], sorted(children)
    assert children["2"].info.status == "FINISHED" and children["3"].info.status == "KILLED"
    finished, stopped = children["2"].info.run_id, children["3"].info.run_id
    if not resume:
        return
    out = tmcl("sweep", "--resume", str(path), cwd=tmp_path, env=env)
    assert out.returncode == 0, (out.stdout + out.stderr)[-4000:]
    c, runs = runs_of(tmp_path, "sweep-ablate-heads")
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert sorted(int(r.data.params["swept.model.num_heads"]) for r in children) == [2, 3]
    assert all(r.info.status == "FINISHED" for r in children)
    # H=3 continued its own run from its checkpoint; H=2 was not rerun
    assert next(r for r in children if r.data.params["swept.model.num_heads"] == "3").info.run_id == stopped
    for r in children:
        assert sorted(m.step for m in c.get_metric_history(r.info.run_id, "test/return")) == [120, 240, 360, 480]
    assert c.get_run(finished).info.status == "FINISHED"
    assert c.get_run(parent.info.run_id).info.status == "FINISHED"
    assert not ours(tmp), ours(tmp)


def ours(tmp: Path) -> list[Path]:
    """What the platform left in the temp directory (torch's compile cache and MLflow's lock files stay)."""
    return [p for p in tmp.iterdir() if p.name.startswith("tmcl")]


def test_a_sweep_has_one_driver_its_resume_is_refused_while_it_runs(tmp_path):
    """`tmcl sweep --resume` of a sweep directory another process owns (the sweep's own driver, still
    running): refused with its PID, one line, before Ray starts."""
    import json
    import subprocess
    import sys

    from runs import refused

    d = tmp_path / "sweep"
    d.mkdir()
    (d / "tuner.pkl").write_bytes(b"not read: the refusal comes first")
    (d / "tmcl_sweep.json").write_text(json.dumps({"sweep": "compare", "tracking_uri": "sqlite:///x.db"}))
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from tmcl.durable import claim; claim(sys.argv[1], 'sweep'); "
         "print('owned', flush=True); sys.stdin.read()", str(d)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        text=True)
    try:
        assert holder.stdout.readline().strip() == "owned"
        code, _, err = refused("sweep", "--resume", str(d), cwd=tmp_path)
    finally:
        holder.kill()
        holder.wait(timeout=60)
    assert code == 2 and f"sweep in use by PID {holder.pid}: " in err and len(err.strip().splitlines()) == 1, err


def test_a_resume_refuses_tune_state_changed_since_its_driver_ended(tmp_path, capsys):
    """The sweep's driver records a digest of Tune's state files as it ends; just before the restore the
    resume compares it: a changed tuner.pkl is refused, a sweep whose driver was killed (no digest) goes on
    the ownership check alone and says so."""
    from sweeps.runner import check_state_unchanged, state_digest
    from tmcl.config import ConfigError

    (tmp_path / "tuner.pkl").write_bytes(b"the state the driver left")
    (tmp_path / "experiment_state-2026-12-23_10-00-00.json").write_text("{}")
    meta = {"state_sha256": state_digest(str(tmp_path))}
    check_state_unchanged(str(tmp_path), meta)
    (tmp_path / "tuner.pkl").write_bytes(b"a state someone put there")
    with pytest.raises(ConfigError, match="Tune's state files .* changed since the sweep's driver ended"):
        check_state_unchanged(str(tmp_path), meta)
    check_state_unchanged(str(tmp_path), {})  # no digest recorded: said, not refused
    assert "its driver did not end" in capsys.readouterr().out
