"""Running a sweep on Ray Tune: one trial = one experiment of ``workers.driver``, nested in MLflow.

The sweep driver creates one MLflow parent run; each trial creates its child run (tag
``mlflow.parentRunId``), logs every iteration as ``tmcl train`` does, and reports every iteration to
Tune with its checkpoint, so a failed trial is retried from its last iteration and an interrupted sweep
resumes (``Tuner.restore``) without redoing finished trials.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from tmcl import config as tconfig
from tmcl.config import ConfigError, ExperimentConfig
from workers import checkpoint as ckpt
from workers import faults
from workers import resources as res
from workers.tracking import Tracker, check_reachable, resolve_uri

from .registry import Sweep, get

STATE_FILE = "tmcl_sweep.json"
METRIC = "test/return"


@dataclass
class SweepResult:
    path: Path
    parent_run_id: str
    table: pd.DataFrame
    trials: pd.DataFrame
    tracking_uri: str


def plan_trials(
    sweep: Sweep, envs: list[str], preset: str, seeds: int, overrides: list[str]
) -> list[dict[str, Any]]:
    """Every trial's fully resolved config, validated now (before Ray starts)."""
    if seeds < 1:
        raise ConfigError(f"--seeds={seeds} must be >= 1")
    user = tconfig.parse_overrides(overrides)
    clash = set(user) & set(sweep.swept_keys)
    if clash:
        raise ConfigError(f"--set {', '.join(sorted(clash))}: sweep {sweep.name!r} sweeps that key itself")
    trials = []
    for env in envs:
        for variant in sweep.variants:
            for seed in range(seeds):
                cfg = tconfig.resolve(env, variant.method, preset, seed, {**user, **dict(variant.overrides)})
                trials.append({"cfg": cfg.model_dump(mode="json"), "variant": variant.label,
                               "swept": {k: v for k, v in variant.overrides}})
    return trials


def run_trial(param: dict[str, Any]) -> None:
    """The Tune trainable: one experiment, resumed from Tune's checkpoint when the trial is retried."""
    import ray
    from ray import tune

    from workers.driver import Experiment

    config = param["trial"]
    cfg = ExperimentConfig.model_validate(config["cfg"])
    trial_dir = Path(tempfile.mkdtemp(prefix="tmcl-trial-"))
    run_dir = trial_dir / "run"
    tracker = Tracker(config["tracking_uri"], config["experiment"])
    state = None
    checkpoint = tune.get_checkpoint()
    if checkpoint is not None:
        with checkpoint.as_directory() as d:
            shutil.copytree(d, ckpt.checkpoint_dir(run_dir), dirs_exist_ok=True)
        state = ckpt.load(ckpt.checkpoint_dir(run_dir) / ckpt.LATEST)
        tracker.start(cfg.run_name, {}, {}, "", run_id=state["mlflow_run_id"])
    else:
        trial_id = tune.get_context().get_trial_id()
        tags = {"env": cfg.env, "method": cfg.method, "seed": str(cfg.seed), "preset": cfg.preset,
                "sweep": config["sweep"], "variant": config["variant"], "trial": trial_id}
        params = {**cfg.flat(), **{f"swept.{k}": v for k, v in config["swept"].items()}}
        tracker.start(cfg.run_name, tags, params, cfg.to_yaml(), parent_run_id=config["parent_run_id"])
        tracker.supersede(config["parent_run_id"], trial_id)

    def report(row: dict[str, Any], ckpt_dir: Path | None) -> None:
        metrics = {k: v for k, v in row.items() if not k.startswith("_")}
        # a checkpoint only with the iterations that saved one (run.checkpoint_every): Tune keeps the last
        tune.report(metrics, checkpoint=None if ckpt_dir is None else tune.Checkpoint.from_directory(str(ckpt_dir)))

    group = ray.util.get_current_placement_group()
    resources = res.from_bundles(group.bundle_specs, os.cpu_count() or 1)
    exp = Experiment(cfg, run_dir, tracker, resources, progress=False, placement_group=group)
    try:
        exp.run(state, on_iteration=report)
    except BaseException:
        tracker.end("FAILED")
        raise
    finally:
        exp.shutdown()
        shutil.rmtree(trial_dir, ignore_errors=True)
    tracker.end("FINISHED")


def _trainable(trials: list[dict[str, Any]]):
    """The trainable with its placement group, planned on the running cluster (``init_ray`` first); a
    sweep asking for GPUs the cluster lacks is refused here, before any MLflow run exists."""
    from ray import tune

    # every trial of a sweep has the same worker layout (presets and --set apply to all)
    cfg = ExperimentConfig.model_validate(trials[0]["cfg"])
    resources = res.plan(cfg.run, res.cluster_info(), trial=True)
    return tune.with_resources(run_trial, tune.PlacementGroupFactory(resources.bundles(cfg.run.num_workers)))


def run_sweep(
    name: str,
    envs: list[str],
    preset: str,
    seeds: int = 3,
    overrides: list[str] | None = None,
    tracking_uri: str | None = None,
    experiment: str | None = None,
    max_concurrent: int = 0,
    storage_path: str | None = None,
    max_failures: int = 2,
) -> SweepResult:
    """Run a registered sweep from scratch."""
    faults.active()  # a malformed TMCL_FAULT is refused before anything starts
    sweep = get(name)
    trials = plan_trials(sweep, envs, preset, seeds, list(overrides or []))
    uri = resolve_uri(tracking_uri)
    check_reachable(uri)
    experiment = experiment or f"sweep-{name}"
    root = Path(storage_path or "results/sweeps").resolve()
    tune_name = f"{name}-{'_'.join(envs)}-{preset}-{time.strftime('%Y%m%d-%H%M%S')}"
    path = root / tune_name

    from workers.driver import init_ray

    init_ray()
    trainable = _trainable(trials)
    tracker = Tracker(uri, experiment)
    parent = tracker.create_parent(name, {"sweep": name, "env": ",".join(envs), "preset": preset,
                                          "seeds": str(seeds)},
                                   {"sweep": name, "envs": ",".join(envs), "preset": preset, "seeds": seeds,
                                    "trials": len(trials), "overrides": " ".join(overrides or [])})
    for t in trials:
        t.update(tracking_uri=uri, experiment=experiment, parent_run_id=parent, sweep=name)
    path.mkdir(parents=True, exist_ok=True)
    meta = {"sweep": name, "envs": envs, "preset": preset, "seeds": seeds, "overrides": list(overrides or []),
            "parent_run_id": parent, "tracking_uri": uri, "experiment": experiment, "trials": len(trials)}
    ckpt.atomic_write_text(path / STATE_FILE, json.dumps(meta, indent=2))

    from ray import tune

    tuner = tune.Tuner(
        trainable,
        param_space={"trial": tune.grid_search(trials)},
        tune_config=tune.TuneConfig(max_concurrent_trials=max_concurrent or None, reuse_actors=False),
        run_config=tune.RunConfig(
            name=tune_name,
            storage_path=str(root),
            failure_config=tune.FailureConfig(max_failures=max_failures),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=1),
            callbacks=_fault_callbacks(),
            verbose=1,
        ),
    )
    return _finish(tuner, path, meta, tracker)


def _fault_callbacks() -> list:
    """The fault point ``sweep_after_trial`` (workers/faults.py), only when ``TMCL_FAULT`` is set."""
    from ray import tune

    if faults.active() is None:
        return []

    class AfterTrial(tune.Callback):
        ended = 0

        def on_trial_complete(self, iteration, trials, trial, **info) -> None:
            n, self.ended = self.ended, self.ended + 1
            faults.hit("sweep_after_trial", n)

    return [AfterTrial()]


def resume_sweep(path: str | os.PathLike, max_failures: int = 2) -> SweepResult:
    """Continue an interrupted sweep; finished trials are kept, not rerun."""
    from ray import tune

    path = Path(path).resolve()
    state_file = path / STATE_FILE
    if not state_file.is_file() or not tune.Tuner.can_restore(str(path)):
        raise ConfigError(f"{path} is not a sweep directory that can be resumed (no {STATE_FILE} / Tune state)")
    meta = json.loads(state_file.read_text())
    check_reachable(meta["tracking_uri"])
    from workers.driver import init_ray

    init_ray()
    tracker = Tracker(meta["tracking_uri"], meta["experiment"])
    # the same trials as the interrupted sweep: its --set overrides are in its state file
    trials = plan_trials(get(meta["sweep"]), meta["envs"], meta["preset"], meta["seeds"], meta.get("overrides", []))
    tuner = tune.Tuner.restore(str(path), trainable=_trainable(trials), resume_errored=True)
    return _finish(tuner, path, meta, tracker)


def _finish(tuner, path: Path, meta: dict[str, Any], tracker: Tracker) -> SweepResult:
    # Under `ray job submit` the working directory is Ray's unpacked copy of the upload, which Ray may
    # delete once the trials' actors end; Tune then fails on os.getcwd(). Every path here is absolute.
    os.chdir(path)
    results = tuner.fit()
    rows = []
    for r in results:
        trial = r.config["trial"]
        cfg = trial["cfg"]
        row = {"env": cfg["env"], "method": cfg["method"], **trial["swept"], "seed": cfg["seed"],
               "variant": trial["variant"], "iterations": (r.metrics or {}).get("iteration", -1) + 1,
               "final_test_return": (r.metrics or {}).get(METRIC, float("nan")),
               "error": "" if r.error is None else type(r.error).__name__}
        rows.append(row)
    trials = pd.DataFrame(rows)
    table = summarize(trials)
    status = "FINISHED" if not results.errors else "FAILED"
    tracker.log_to(meta["parent_run_id"], {"summary.csv": table, "trials.csv": trials}, status)
    return SweepResult(path, meta["parent_run_id"], table, trials, meta["tracking_uri"])


def summarize(trials: pd.DataFrame) -> pd.DataFrame:
    """Mean and std over seeds of the final unseen-env return, per env and variant."""
    ok = trials[trials["error"] == ""]
    g = ok.groupby(["env", "variant"], sort=False)["final_test_return"]
    out = pd.DataFrame({"mean": g.mean(), "std": g.std(ddof=0), "seeds": g.count()}).reset_index()
    return out
