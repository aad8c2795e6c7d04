"""Running a sweep on Ray Tune: one trial = one experiment of ``workers.runtime.driver``, nested in MLflow.

The sweep driver creates one MLflow parent run; each trial creates its child run (tag
``mlflow.parentRunId``), logs every iteration as ``tmcl train`` does, and reports every iteration to
Tune with its checkpoint, so a failed trial is retried from its last iteration and an interrupted sweep
resumes (``Tuner.restore``) without redoing finished trials.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from sweeps.errors import SweepInterrupted
from tmcl import config as tconfig
from tmcl.config import ConfigError, ExperimentConfig
from tmcl.metric_names import REF_GROUP, TEST_RETURN
from tmcl.sweeps import Sweep, get
from workers.infra import faults, provenance
from workers.infra import resources as res
from workers.infra.tracking import (
    Tracker,
    TrackingError,
    check_reachable,
    has_password,
    outage_error,
    resolve_uri,
    unreachable,
    with_password,
    without_password,
)
from workers.runtime import checkpoint as ckpt
from workers.runtime.pool import actor_start_timeout

STATE_FILE = "tmcl_sweep.json"
MAX_SEEDS = 1000  # seeds per configuration of one sweep
METRIC = TEST_RETURN  # what Tune ranks trials by


@dataclass
class SweepResult:
    path: Path | str  # a str where Tune's storage is a URI
    parent_run_id: str
    table: pd.DataFrame
    trials: pd.DataFrame
    tracking_uri: str


def trial_key(env: str, variant: dict[str, Any], seed: int) -> str:
    """The key of a trial in the sweep's plan, from the Tune config of that trial."""
    return json.dumps([env, variant, seed], sort_keys=True)


def plan_trials(
    sweep: Sweep, envs: list[str], preset: str, seeds: int, overrides: list[str]
) -> list[dict[str, Any]]:
    """Every trial's fully resolved config, validated now (before Ray starts)."""
    if not 1 <= seeds <= MAX_SEEDS:
        raise ConfigError(f"--seeds={seeds} must be >= 1 and at most {MAX_SEEDS}")
    twice = sorted({e for e in envs if envs.count(e) > 1})
    if twice:
        raise ConfigError(f"--env {','.join(envs)}: {', '.join(twice)} given more than once; give each env once")
    user = tconfig.parse_overrides(overrides)
    clash = set(user) & set(sweep.swept_keys)
    if clash:
        raise ConfigError(f"--set {', '.join(sorted(clash))}: sweep {sweep.name!r} sweeps that key itself")
    # a --set applies to the variants whose algorithm family reads its section (--set train.epochs=5 on
    # `compare` changes the ensemble methods, not GrBAL); one that no variant reads is refused
    from tmcl.methods import get as get_method

    read = {s for v in sweep.variants for s in tconfig.family_reads(get_method(v.method).algo)}
    unread = sorted(k for k in user if k.partition(".")[0] not in read and k not in tconfig.TOP_KEYS)
    if unread:
        raise ConfigError(f"--set {', '.join(unread)}: no method of sweep {sweep.name!r} reads that section")
    trials = []
    for env in envs:
        for variant in sweep.variants:
            for seed in range(seeds):
                cfg = tconfig.resolve(env, variant.method, preset, seed, {**user, **dict(variant.overrides)},
                                      unread="drop")
                trials.append({"cfg": cfg.model_dump(mode="json"), "variant": variant.label,
                               "swept": {k: v for k, v in variant.overrides}, "name": variant.run_name(env, seed),
                               "key": trial_key(env, variant.param, seed)})
    return trials


def param_space(sweep: Sweep, envs: list[str], seeds: int) -> dict[str, Any]:
    """What Tune sweeps (and shows in its table): the env, the variant (its method and swept keys), the
    seed; the grid's product is exactly ``plan_trials``."""
    from workers.infra import ray_api as ray

    return {"env": ray.grid_search(list(envs)), "variant": ray.grid_search([v.param for v in sweep.variants]),
            "seed": ray.grid_search(list(range(seeds)))}


def run_trial(param: dict[str, Any], plan: dict[str, dict[str, Any]], tracking: dict[str, str]) -> None:
    """The Tune trainable: one experiment, resumed from Tune's checkpoint when the trial is retried.
    ``plan``: the sweep's trials by key; ``tracking``: the MLflow URI, experiment, parent run and sweep
    name (given again on resume, so a restored sweep logs to its new tracking server)."""
    from workers.infra import ray_api as ray
    from workers.runtime.driver import Experiment

    config = plan[trial_key(param["env"], param["variant"], param["seed"])]
    cfg = ExperimentConfig.model_validate(config["cfg"])
    trial_dir = Path(tempfile.mkdtemp(prefix=trial_dir_prefix(tracking["parent_run_id"])))
    run_dir = trial_dir / "run"
    tracker = Tracker(tracking["uri"], tracking["experiment"])
    state = None
    checkpoint = ray.get_checkpoint()
    if checkpoint is not None:
        with checkpoint.as_directory() as d:
            shutil.copytree(d, ckpt.checkpoint_dir(run_dir), dirs_exist_ok=True)
        state = ckpt.load(ckpt.checkpoint_dir(run_dir) / ckpt.LATEST)
        changes = provenance.code_changes(state.get("code"))
        if changes and not tracking.get("allow_code_change"):
            raise ckpt.CheckpointError(f"trial {config['name']}'s checkpoint was made by other code than this "
                                       f"({'; '.join(changes)}): resume the sweep with that code, or with "
                                       "--allow-code-change")
        tracker.start(config["name"], {}, {}, "", run_id=state["mlflow_run_id"])
        if changes:
            from workers.runtime.commands import tag_code_change

            tag_code_change(tracker.client, tracker.run_id, state.get("code"))
    else:
        trial_id = ray.get_context().get_trial_id()
        tags = {"env": cfg.env, "method": cfg.method, "seed": str(cfg.seed), "preset": cfg.preset,
                "sweep": tracking["sweep"], "variant": config["variant"], "trial": trial_id, **tracking["tags"]}
        params = {**cfg.flat(), **{f"swept.{k}": v for k, v in config["swept"].items()}}
        tracker.start(config["name"], tags, params, cfg.to_yaml(), parent_run_id=tracking["parent_run_id"])
        tracker.supersede(tracking["parent_run_id"], trial_id)

    def report(row: dict[str, Any], ckpt_dir: Path | None) -> None:
        metrics = {k: v for k, v in row.items() if not k.startswith("_")}
        # a checkpoint only with the iterations that saved one (run.checkpoint_every): Tune keeps the last
        ray.report(metrics, checkpoint=None if ckpt_dir is None else ray.Checkpoint.from_directory(str(ckpt_dir)))

    group = ray.current_placement_group()
    resources = res.from_bundles(group.bundle_specs, os.cpu_count() or 1)
    exp = Experiment(cfg, run_dir, tracker, resources, progress=False, placement_group=group)
    exp.checkpoint_artifacts = False  # each iteration's checkpoint goes to Tune's storage only (tune.report)
    try:
        exp.run(state, on_iteration=report)
    except SystemExit:  # tune.report's way of ending a trial that Tune stops (an interrupted sweep)
        tracker.end("KILLED")
        raise
    except BaseException as e:
        if unreachable(e):  # a run whose server does not answer cannot be marked: it stays RUNNING
            tracker.detach()
        else:
            tracker.end("FAILED")
        raise
    finally:
        exp.shutdown()
        shutil.rmtree(trial_dir, ignore_errors=True)
    tracker.end("FINISHED")


def ready_cluster(trials: list[dict[str, Any]], max_concurrent: int, wait_s: float) -> res.Cluster:
    """The running cluster (``init_ray`` first) once it holds the sweep's trials, waiting up to ``wait_s``
    for nodes to join (``workers.infra.resources.ready_cluster``)."""
    cfg = ExperimentConfig.model_validate(trials[0]["cfg"])
    return res.ready_cluster(cfg.run, trial=True, concurrent=max_concurrent, trials=len(trials), seconds=wait_s)


def placement(trials: list[dict[str, Any]], max_concurrent: int = 0, cluster: res.Cluster | None = None):
    """Each trial's placement group (packed on one node), planned on ``cluster`` (default: the running
    one, ``init_ray`` first); a sweep asking for what the cluster lacks is refused here, before any MLflow
    run exists."""
    from workers.infra import ray_api as ray

    # every trial of a sweep has the same worker layout (presets and --set apply to all)
    cfg = ExperimentConfig.model_validate(trials[0]["cfg"])
    resources = res.plan(cfg.run, cluster or res.cluster_info(), trial=True, concurrent=max_concurrent)
    from tmcl.experiment import DeviceError
    from workers.runtime.commands import check_plan_dtype_here

    try:
        check_plan_dtype_here([ExperimentConfig.model_validate(t["cfg"]) for t in trials], resources)
    except DeviceError as e:
        if any("plan.dtype" in t["swept"] for t in trials):  # no --set can help: the sweep plans in both
            raise DeviceError(f"{e}. (This sweep's own variants set plan.dtype=bfloat16, which no --set "
                              "changes: run it on such a machine.)") from None
        raise
    return ray.PlacementGroupFactory(resources.bundles(cfg.run.num_workers), strategy="STRICT_PACK")


def _trainable(trials: list[dict[str, Any]], tracking: dict[str, str], group):
    from workers.infra import ray_api as ray

    plan = {t["key"]: t for t in trials}
    return ray.with_resources(ray.with_parameters(run_trial, plan=plan, tracking=tracking), group)


def storage_root(storage_path: str | None) -> str:
    """Tune's storage: a URI (``s3://``, ``gs://``, ...) exactly as given; a local path made absolute."""
    if storage_path and "://" in storage_path:
        return storage_path.rstrip("/")
    return str(Path(storage_path or "results/sweeps").resolve())


def _join(root: str, name: str) -> str:
    return f"{root}/{name}" if "://" in root else str(Path(root) / name)


def write_state(path: str, meta: dict[str, Any]) -> None:
    text = json.dumps(meta, indent=2)
    if "://" not in path:
        ckpt.atomic_write_text(Path(path) / STATE_FILE, text)
        return
    import pyarrow.fs

    fs, base = pyarrow.fs.FileSystem.from_uri(path)
    fs.create_dir(base, recursive=True)
    with fs.open_output_stream(f"{base}/{STATE_FILE}") as f:
        f.write(text.encode())


def read_state(path: str) -> dict[str, Any] | None:
    if "://" not in path:
        f = Path(path) / STATE_FILE
        return json.loads(f.read_text()) if f.is_file() else None
    import pyarrow.fs

    fs, base = pyarrow.fs.FileSystem.from_uri(path)
    if fs.get_file_info(f"{base}/{STATE_FILE}").type != pyarrow.fs.FileType.File:
        return None
    with fs.open_input_stream(f"{base}/{STATE_FILE}") as f:
        return json.loads(f.read().decode())


def check_store(uri: str, cluster: res.Cluster) -> None:
    """A store that is a file on this machine cannot take the trials of other nodes."""
    if cluster.nodes > 1 and not uri.startswith(("http://", "https://", "databricks", "postgresql", "mysql")):
        raise TrackingError(
            f"{uri} is a file on this machine, but this Ray cluster has {cluster.nodes} nodes: trials on the "
            "others would each write a store of their own. Run an MLflow server that every node reaches and "
            "pass it as --tracking-uri http://<host>:5000 (docker/compose.yaml runs one)"
        )


@contextlib.contextmanager
def one_writer(uri: str) -> Iterator[str]:
    """The URI the trials log to: a SQLite store is served by an ``mlflow server`` of the sweep's own
    (sweeps/tracking_server.py) for as long as the sweep runs; any other URI as it is."""
    if not uri.startswith("sqlite:"):
        yield uri
        return
    import mlflow

    from workers.infra.tracking import mlflow_uri

    from .tracking_server import serve

    try:
        with serve(uri, Path.cwd() / "mlruns") as url:
            yield url
    finally:  # the sweep's Tracker made the server MLflow's default store: it is gone now, the store is not
        mlflow.set_tracking_uri(mlflow_uri(uri))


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
    only: list[str] | None = None,
    resource_wait_s: float | None = None,
) -> SweepResult:
    """Run a registered sweep from scratch. ``resource_wait_s``: how long to wait for a joined cluster's
    nodes to hold the trials (``workers.infra.resources.wait_seconds``)."""
    faults.active()  # a malformed TMCL_FAULT is refused before anything starts
    actor_start_timeout()  # and a malformed TMCL_ACTOR_START_TIMEOUT
    wait_s = res.wait_seconds(resource_wait_s)
    provenance.tags()  # while the working directory exists (see there)
    if max_concurrent < 0:
        raise ConfigError(f"--max-concurrent={max_concurrent} must be >= 1 (or 0: as resources allow)")
    sweep = get(name).only(only)
    trials = plan_trials(sweep, envs, preset, seeds, list(overrides or []))
    uri = resolve_uri(tracking_uri)
    check_reachable(uri)
    experiment = experiment or f"sweep-{name}"
    from workers.infra.tracking import check_names, check_not_deleted, check_writable

    check_names(experiment)
    check_not_deleted(uri, experiment=experiment)
    check_writable(uri, experiment)  # a server's 401 / 403 / 405 / 5xx on a write: one line, before anything
    root = storage_root(storage_path)
    tune_name = f"{name}-{'_'.join(envs)}-{preset}-{time.strftime('%Y%m%d-%H%M%S')}"
    path = _join(root, tune_name)
    from tmcl.durable import make_output_dir, remove_if_empty
    from workers.infra.ray_session import init_ray
    from workers.runtime.commands import ensure_cache_dir

    created = ensure_cache_dir()
    try:
        if "://" not in root:  # a bucket is Tune's to reach (pyarrow), at its first write
            created += make_output_dir(root, "the sweep's storage path", "pick another --storage-path")
        init_ray()
        cluster = ready_cluster(trials, max_concurrent, wait_s)  # the nodes the trials need, joined
        check_store(uri, cluster)
        group = placement(trials, max_concurrent, cluster)  # refuses what the cluster lacks: no run yet
    except BaseException:
        remove_if_empty(created)
        raise
    meta = {"sweep": name, "envs": envs, "preset": preset, "seeds": seeds, "overrides": list(overrides or []),
            "tracking_uri": without_password(uri), "tracking_password": has_password(uri), "experiment": experiment,
            "trials": len(trials), "max_concurrent": max_concurrent, "only": list(only or []),
            "code": provenance.code_identity()}  # a resume with other code is refused (unless allowed)
    with one_writer(uri) as writer:
        tracker = Tracker(writer, experiment)
        parent = tracker.create_parent(name, {"sweep": name, "env": ",".join(envs), "preset": preset,
                                              "seeds": str(seeds), **provenance.tags()},
                                       {"sweep": name, "envs": ",".join(envs), "preset": preset, "seeds": seeds,
                                        "trials": len(trials), "overrides": " ".join(overrides or [])})
        meta["parent_run_id"] = parent
        tracker.describe(f"Sweep **{name}** on `{', '.join(envs)}`, preset `{preset}`, {seeds} seed(s): "
                         f"{len(trials)} trials, running; its results and report here when it ends.", run_id=parent)
        write_state(path, meta)
        owner = _claim(path)  # this process drives the sweep until it ends; a resume waits for that
        # the sweep driver's provenance: a trial's process runs in Tune's trial directory
        tracking = {"uri": writer, "experiment": experiment, "sweep": name, "parent_run_id": parent,
                    "tags": provenance.tags()}

        from workers.infra import ray_api as ray

        tuner = ray.Tuner(
            _trainable(trials, tracking, group),
            param_space=param_space(sweep, envs, seeds),
            # a trial's process is reused by the next trial (Tune's default for function trainables): a
            # smoke trial spends more time starting its process (Ray, Tune, torch, MLflow imports) than
            # running, and each trial ends its MLflow run and its actors itself (run_trial)
            tune_config=ray.TuneConfig(metric=METRIC, mode="max", max_concurrent_trials=max_concurrent or None,
                                        reuse_actors=True),
            run_config=ray.RunConfig(
                name=tune_name,
                storage_path=root,
                failure_config=ray.FailureConfig(max_failures=max_failures),
                checkpoint_config=ray.CheckpointConfig(num_to_keep=1),
                callbacks=_fault_callbacks(),
                verbose=1,
            ),
        )
        try:
            return _finish(tuner, path, meta, tracker, trials)
        finally:
            if owner is not None:
                owner.release()


def _claim(path: str):
    """This process's ownership of a local sweep directory (``tmcl.durable.claim``); None for a URI."""
    if "://" in path:
        return None
    from tmcl.durable import claim

    return claim(path, "sweep")


def _fault_callbacks() -> list:
    """The fault point ``sweep_after_trial`` (workers/infra/faults.py), only when ``TMCL_FAULT`` is set."""
    from workers.infra import ray_api as ray

    if faults.active() is None:
        return []

    class AfterTrial(ray.Callback):
        ended = 0

        def on_trial_complete(self, iteration, trials, trial, **info) -> None:
            n, self.ended = self.ended, self.ended + 1
            faults.hit("sweep_after_trial", n)

    return [AfterTrial()]


def check_trusted(path: Path) -> None:
    """Resuming unpickles Tune's state from ``path``: refuse a local sweep directory with anything in it
    that another user wrote or can write (owned by another user than you or root, or writable by its group
    or by every user), a symlink's target checked as well as the link, naming it and the fix. A remote
    storage URI's trust is its bucket's access policy (docs/cluster.md)."""
    import stat

    uid = os.getuid()
    for p in (path, *path.rglob("*")):
        for where, st in ((p, p.lstat()), *(((p.resolve(), p.stat()),) if p.is_symlink() else ())):
            if st.st_uid not in (uid, 0):
                raise ConfigError(f"refusing to resume {path}: {where} belongs to uid {st.st_uid}, not to you (uid "
                                  f"{uid}); resuming unpickles the sweep's Tune state, so resume only a directory that "
                                  "only you (or root) wrote")
            if st.st_mode & (stat.S_IWOTH | stat.S_IWGRP) and not stat.S_ISLNK(st.st_mode):
                who = "every user" if st.st_mode & stat.S_IWOTH else "its group"
                raise ConfigError(f"refusing to resume {path}: {where} is writable by {who} (mode "
                                  f"{stat.filemode(st.st_mode)}); resuming unpickles the sweep's Tune state. If you "
                                  f"trust what is there: chmod -R go-w {path}")


# Tune's files that Tuner.restore unpickles or reads trial states from (the trials' own checkpoints are
# loaded as tensors, weights_only)
TUNE_STATE = ("tuner.pkl", "experiment_state-*.json", "basic-variant-state-*.json")


def state_digest(path: str) -> str | None:
    """A SHA-256 over Tune's state files of a local sweep directory (None for a URI): recorded in the sweep's
    state file when its driver ends, and compared just before a resume restores that state."""
    if "://" in path:
        return None
    import hashlib

    h = hashlib.sha256()
    for pattern in TUNE_STATE:
        for f in sorted(Path(path).glob(pattern)):
            h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def check_state_unchanged(path: str, meta: dict[str, Any]) -> None:
    """Just before ``Tuner.restore``: the directory still trusted, and Tune's state what the sweep's driver
    left (``state_sha256``); a sweep whose driver was killed recorded none, and is restored on the
    ownership check alone (said in one line)."""
    if "://" in path:
        return
    check_trusted(Path(path))
    recorded = meta.get("state_sha256")
    if recorded is None:
        print(f"[tmcl] {path}: its driver did not end (no digest of Tune's state recorded); resuming on the "
              "directory's ownership and modes alone", flush=True)
        return
    if state_digest(path) != recorded:
        raise ConfigError(f"refusing to resume {path}: Tune's state files ({', '.join(TUNE_STATE)}) changed since the "
                          "sweep's driver ended; resuming unpickles them, so restore what it left or start the sweep "
                          "again")


def resume_sweep(path: str | os.PathLike, max_failures: int = 2, tracking_uri: str | None = None,
                 resource_wait_s: float | None = None, allow_code_change: bool = False) -> SweepResult:
    """Continue an interrupted sweep; finished trials are kept, not rerun. ``tracking_uri``: its store with
    the password that the sweep's state file does not hold (else from the environment). Refused where the
    code (commit, source files, libraries) differs from the one that started the sweep, unless
    ``allow_code_change``: then the parent and each restored trial's run are tagged with both."""
    from workers.infra import ray_api as ray

    wait_s = res.wait_seconds(resource_wait_s)
    actor_start_timeout()  # a malformed TMCL_ACTOR_START_TIMEOUT refused before anything starts
    provenance.tags()  # while the working directory exists
    path = str(path) if "://" in str(path) else str(Path(path).resolve())
    if "://" not in path and Path(path).is_dir():
        check_trusted(Path(path))
    meta = read_state(path)
    if meta is None or not ray.Tuner.can_restore(path):
        raise ConfigError(f"{path} is not a sweep directory that can be resumed (no {STATE_FILE} / Tune state)")
    changes = provenance.code_changes(meta.get("code"))
    if changes and not allow_code_change:
        raise ConfigError(f"{path}'s sweep was started by other code than this ({'; '.join(changes)}): its trials "
                          "would mix the two; resume with that code, or pass --allow-code-change (its runs are then "
                          "tagged with both source digests)")
    owner = _claim(path)  # refused while the sweep's own driver (or another resume) still runs
    try:
        return _resume_owned(path, meta, max_failures, tracking_uri, wait_s, allow_code_change)
    finally:
        if owner is not None:
            owner.release()


def _resume_owned(path: str, meta: dict[str, Any], max_failures: int, tracking_uri: str | None,
                  wait_s: float, allow_code_change: bool = False) -> SweepResult:
    """``resume_sweep`` from the point where this process owns the sweep's directory."""
    from workers.infra import ray_api as ray

    uri = meta["tracking_uri"] = with_password(meta["tracking_uri"], bool(meta.get("tracking_password")), tracking_uri)
    check_reachable(uri)
    from workers.infra.tracking import check_not_deleted, sqlite_path

    if uri.startswith("sqlite:///") and not sqlite_path(uri).is_file():
        raise ConfigError(f"{path}'s sweep was tracked in {uri}, which does not exist: restore that file (or pass "
                          "--tracking-uri with the store it moved to)")
    check_not_deleted(uri, experiment=meta["experiment"], run_id=meta["parent_run_id"])
    from workers.infra.ray_session import init_ray

    init_ray()
    # the same trials as the interrupted sweep: its --set overrides are in its state file
    trials = plan_trials(get(meta["sweep"]).only(meta.get("only")), meta["envs"], meta["preset"], meta["seeds"],
                         meta.get("overrides", []))
    cluster = ready_cluster(trials, meta.get("max_concurrent", 0), wait_s)
    check_store(uri, cluster)
    group = placement(trials, meta.get("max_concurrent", 0), cluster)
    with one_writer(meta["tracking_uri"]) as writer:
        tracking = {"uri": writer, "experiment": meta["experiment"], "sweep": meta["sweep"],
                    "parent_run_id": meta["parent_run_id"], "tags": provenance.tags(),
                    "allow_code_change": allow_code_change}
        tracker = Tracker(writer, meta["experiment"])
        tracker.client.update_run(meta["parent_run_id"], "RUNNING")  # an interrupted sweep's parent was KILLED
        if provenance.code_changes(meta.get("code")):
            from workers.runtime.commands import tag_code_change

            tag_code_change(tracker.client, meta["parent_run_id"], meta.get("code"))
        try:
            check_state_unchanged(path, meta)
            tuner = ray.Tuner.restore(path, trainable=_trainable(trials, tracking, group), resume_errored=True)
        except KeyboardInterrupt as e:  # Ctrl-C (SIGTERM, SIGHUP: ray_session.Terminated) before Tune runs
            import signal

            _end_interrupted(tracker, meta, path, getattr(e, "signum", signal.SIGINT))
        return _finish(tuner, path, meta, tracker, trials)




def _record_state(path: str, meta: dict[str, Any]) -> None:
    """The digest of Tune's state as the sweep's driver leaves it, in the sweep's state file."""
    digest = state_digest(path)
    if digest is not None:
        write_state(path, {**meta, "tracking_uri": without_password(meta["tracking_uri"]), "state_sha256": digest})


def _end_interrupted(tracker: Tracker, meta: dict[str, Any], path: str, signum: int) -> None:
    """The parent and every child still RUNNING ended KILLED (the parent tagged with the signal), then
    SweepInterrupted raised."""
    import signal

    tracker.end_children(meta["parent_run_id"], "KILLED")
    tracker.client.set_tag(meta["parent_run_id"], "interrupted", signal.Signals(signum).name)
    tracker.client.set_terminated(meta["parent_run_id"], "KILLED")
    raise SweepInterrupted(path, signum)


def trial_dir_prefix(parent_run_id: str) -> str:
    """A trial's run directory is a temp directory named by its sweep, so that the sweep removes on every
    node what the trials it stopped (or Ray killed) could not."""
    return f"tmcl-trial-{parent_run_id}-"


def _finish(tuner, path: str, meta: dict[str, Any], tracker: Tracker, trials: list[dict[str, Any]]) -> SweepResult:
    """Run ``tuner`` to its end, or to an interruption: the first Ctrl-C (or a SIGTERM, passed on as one) lets
    Tune stop the trials and save its state; then the trials that were stopped, and the parent, are ended
    KILLED (finished trials untouched), every node's trial temp dirs removed, and SweepInterrupted raised.
    A second Ctrl-C skips Tune's saving step and is handled the same way."""
    import signal

    from workers.infra.ray_session import threading_is_main

    # Under `ray job submit` the working directory is Ray's unpacked copy of the upload, which Ray may
    # delete once the trials' actors end; Tune then fails on os.getcwd(). Every path here is absolute.
    os.chdir(path if "://" not in path else tempfile.gettempdir())
    received: list[int] = []

    def on_term(signum, frame):  # Tune handles SIGINT gracefully (while fit runs); SIGTERM the same way
        received.append(signum)
        handler = signal.getsignal(signal.SIGINT)
        if callable(handler) and handler is not signal.default_int_handler:
            handler(signal.SIGINT, frame)
        else:
            raise KeyboardInterrupt

    main_thread = threading_is_main()
    # SIGTERM and SIGHUP (a closed terminal or ssh connection) end the sweep as Ctrl-C does
    previous = {sig: signal.signal(sig, on_term) for sig in (signal.SIGTERM, signal.SIGHUP)} if main_thread else {}
    plan = {t["key"]: t for t in trials}
    try:
        results = tuner.fit()
        # Tune ends the trials it stops on Ctrl-C as TERMINATED and never creates those not yet started:
        # the sweep was interrupted when a trial neither failed nor reached its last iteration
        ended = [r for r in results if r.config]
        complete = [r for r in ended if r.error is not None or (r.metrics or {}).get("iteration") == plan[
            trial_key(r.config["env"], r.config["variant"], r.config["seed"])]["cfg"]["run"]["iterations"] - 1]
        interrupted = bool(received) or len(complete) < len(trials)
    except KeyboardInterrupt as e:
        results, interrupted = None, True
        if hasattr(e, "signum") and not received:  # a SIGTERM or SIGHUP (ray_session.Terminated) outside fit
            received.append(e.signum)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        remove_trial_dirs(meta["parent_run_id"])
        _record_state(path, meta)
    try:
        if interrupted:
            _end_interrupted(tracker, meta, path, received[0] if received else signal.SIGINT)
        return _summarized(results, path, meta, tracker, plan)
    except Exception as e:
        if tracker.uri.startswith(("http://", "https://")) and unreachable(e):
            # the server gone for longer than MLflow's retries (the trials' own retries spent too)
            tracker.detach()
            raise outage_error(tracker.uri, path, f"tmcl sweep --resume {path}", what="sweep") from None
        raise


def _summarized(results, path: str, meta: dict[str, Any], tracker: Tracker,
                plan: dict[str, dict[str, Any]]) -> SweepResult:
    """The sweep's summary of Tune's ``results``: its tables and description logged to the parent run, which
    ends FINISHED (FAILED where a trial failed)."""
    rows = []
    for r in results:
        c = r.config
        trial = plan[trial_key(c["env"], c["variant"], c["seed"])]
        cfg = trial["cfg"]
        row = {"env": cfg["env"], "method": cfg["method"], **trial["swept"], "seed": cfg["seed"],
               "variant": trial["variant"], "iterations": (r.metrics or {}).get("iteration", -1) + 1,
               "final_test_return": (r.metrics or {}).get(METRIC, float("nan")),
               "error": "" if r.error is None else type(r.error).__name__}
        rows.append(row)
    trials_frame = pd.DataFrame(rows)
    table = summarize(trials_frame)
    status = "FINISHED" if not results.errors else "FAILED"
    tracker.describe(sweep_description(meta, trials_frame, _children_metrics(tracker, meta["parent_run_id"])),
                     run_id=meta["parent_run_id"])
    tracker.log_to(meta["parent_run_id"], {"summary.csv": table, "trials.csv": trials_frame}, status)
    return SweepResult(Path(path) if "://" not in path else path, meta["parent_run_id"], table, trials_frame,
                       meta["tracking_uri"])


def remove_trial_dirs(parent_run_id: str, timeout_s: float = 30.0) -> None:
    """Remove this sweep's trial temp dirs on every live node of the cluster (one zero-CPU task pinned to
    each): those of trials stopped or killed before their own cleanup ran."""
    from workers.infra import ray_api as ray
    from workers.infra.ray_api import NodeAffinitySchedulingStrategy

    if not ray.is_initialized():
        return
    remove = ray.remote(num_cpus=0, max_retries=0)(_remove_local_trial_dirs)
    refs = [remove.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)).remote(
        trial_dir_prefix(parent_run_id)) for n in ray.nodes() if n.get("Alive")]
    try:
        ray.get(refs, timeout=timeout_s)
    except Exception:  # noqa: BLE001 - a node that died meanwhile keeps its temp dir; nothing else to do
        pass


def _remove_local_trial_dirs(prefix: str) -> int:
    import glob

    found = glob.glob(os.path.join(tempfile.gettempdir(), glob.escape(prefix) + "*"))
    for d in found:
        shutil.rmtree(d, ignore_errors=True)
    return len(found)


def summarize(trials: pd.DataFrame) -> pd.DataFrame:
    """Mean and sample std (ddof = 1; NaN for one seed) over seeds of the final unseen-env return, per env and
    variant (one decimal)."""
    ok = trials[trials["error"] == ""]
    g = ok.groupby(["env", "variant"], sort=False)["final_test_return"]
    out = pd.DataFrame({"mean": g.mean().round(1), "std": g.std(ddof=1).round(1), "seeds": g.count()}).reset_index()
    return out


def _children_metrics(tracker: Tracker, parent_run_id: str) -> pd.DataFrame:
    """One row per finished trial run of the sweep: env, variant and the last value of each metric."""
    exp = tracker.client.get_run(parent_run_id).info.experiment_id
    found = tracker.client.search_runs([exp], f"tags.`mlflow.parentRunId` = '{parent_run_id}' and "
                                       "attributes.status = 'FINISHED'", max_results=10000)
    return pd.DataFrame([{"env": r.data.tags.get("env"), "variant": r.data.tags.get("variant"), **r.data.metrics}
                         for r in found])


def sweep_description(meta: dict[str, Any], trials: pd.DataFrame, children: pd.DataFrame) -> str:
    """The parent run's MLflow description (Markdown, on its Overview): the sweep, its trials, and per env
    each variant's final unseen-env return (mean ± sample std over seeds) next to the references (uniformly random
    actions, MPC with the exact physics: means over seeds and test groups)."""
    failed = int((trials["error"] != "").sum()) if len(trials) else 0
    parts = [f"Sweep **{meta['sweep']}** on `{', '.join(meta['envs'])}`, preset `{meta['preset']}`, "
             f"{meta['seeds']} seed(s): {len(trials)} trials" + (f", {failed} failed." if failed else ".")]
    if len(children) and TEST_RETURN in children:
        items = []
        for env, runs in children.groupby("env", sort=False):
            g = runs.groupby("variant", sort=False)[TEST_RETURN]
            cells = [f"{v} {m:.1f} ± {sd:.1f}" if n > 1 else f"{v} {m:.1f} (1 seed)"
                     for v, m, sd, n in zip(g.mean().index, g.mean(), g.std(ddof=1), g.count(), strict=True)]
            refs = []
            for kind, name in (("random_return", "random actions"), ("true_dynamics_return", "exact physics")):
                cols = [c for c in runs if c.startswith(REF_GROUP) and c.endswith("/" + kind)]
                if cols:
                    refs.append(f"{name} {runs[cols].mean(axis=1).mean():.1f}")
            items.append(f"- `{env}`: {', '.join(cells)}" + (f" ({'; '.join(refs)})" if refs else ""))
        parts.append("Final unseen-env return, mean ± sample std over seeds:\n\n" + "\n".join(items))
    parts.append("Its report (report.html, every figure as PNG, the tables as CSV and Markdown) is in this run's "
                 "artifacts under `report/`; its trials are its child runs.")
    return "\n\n".join(parts)
