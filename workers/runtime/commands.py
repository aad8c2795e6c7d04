"""The commands ``tmcl train`` and ``tmcl resume`` below the CLI: the run directory and its identity, the
MLflow run opened (or reopened), the checks a resume makes before it accepts a directory, and the
experiment driven (``workers.runtime.driver.Experiment``) with what a run that fails or is stopped leaves behind.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from tmcl.config import ExperimentConfig
from workers.errors import RunDirError, TrackingError
from workers.infra import faults, provenance
from workers.infra import resources as res
from workers.infra.ray_session import init_ray
from workers.infra.tracking import Tracker, outage_error, store_fault, store_fault_error, unreachable
from workers.runtime import checkpoint as ckpt
from workers.runtime.driver import Experiment, Summary
from workers.runtime.pool import actor_start_timeout


def default_run_dir(cfg: ExperimentConfig) -> Path:
    return Path("runs") / f"{cfg.run_name}-{time.strftime('%Y%m%d-%H%M%S')}"


def train(
    cfg: ExperimentConfig,
    run_dir: str | os.PathLike | None = None,
    tracking_uri: str | None = None,
    experiment: str = "tmcl",
    progress: bool = True,
    parent_run_id: str | None = None,
    extra_tags: dict[str, str] | None = None,
    register_model: str | None = None,
    resource_wait_s: float | None = None,
) -> Summary:
    """Run one experiment from scratch in a new run directory, tracked in a new MLflow run;
    ``register_model``: register the final model in MLflow's model registry under this name;
    ``resource_wait_s``: how long to wait for a joined cluster's nodes (``resources.wait_seconds``). This
    process owns the run directory while it runs (``tmcl.durable.claim``)."""
    from workers.infra.tracking import check_reachable, resolve_uri

    faults.active()  # a malformed TMCL_FAULT is refused before anything starts
    actor_start_timeout()  # and a malformed TMCL_ACTOR_START_TIMEOUT
    wait_s = res.wait_seconds(resource_wait_s)
    provenance.tags()  # read while the working directory exists
    uri = resolve_uri(tracking_uri)
    check_reachable(uri)
    from tmcl.durable import claim, make_output_dir, make_unique_dir, remove_if_empty
    from workers.infra.tracking import check_names, check_not_deleted, check_writable

    check_names(experiment, register_model)
    check_not_deleted(uri, experiment=experiment)
    check_writable(uri, experiment)  # a server's 401 / 403 / 405 / 5xx on a write: one line, before any directory
    if run_dir is not None:
        run_dir = Path(run_dir)
        check_not_nested(run_dir)
        check_new_run_dir(run_dir)
        # every output directory exists before anything starts (a run dir that cannot be made is one line)
        created = make_output_dir(run_dir, "the run directory", "pick another --run-dir")
    else:  # a default name: a directory of its own, even beside a run started in the same second
        try:
            run_dir, created = make_unique_dir(default_run_dir(cfg))
        except OSError as e:
            from tmcl.errors import OutputPathError

            raise OutputPathError(f"cannot create the run directory under runs/: {e.strerror or e}; pass "
                                  "--run-dir") from None
    try:
        owner = claim(run_dir)  # this process drives the run until it returns (a probe write too)
    except BaseException:
        remove_if_empty(created)
        raise
    try:
        return _train_owned(cfg=cfg, run_dir=run_dir, owner=owner, created=created, uri=uri,
                            experiment=experiment, progress=progress, parent_run_id=parent_run_id, extra_tags=extra_tags,
                            register_model=register_model, wait_s=wait_s)
    finally:
        owner.release()


# the state file of a sweep's directory (sweeps.runner.STATE_FILE, which this layer cannot import; a test keeps
# the two alike) and Tune's own
SWEEP_STATE_FILES = ("tmcl_sweep.json", "tuner.pkl")


def _holds_run(d: Path) -> bool:
    try:
        return (d / "run.json").is_file() or (ckpt.checkpoint_dir(d) / ckpt.LATEST).is_file()
    except OSError:
        return False


def _sweep_dir(d: Path) -> str | None:
    """The sweep state file ``d`` holds, if any."""
    for name in SWEEP_STATE_FILES:
        try:
            if (d / name).is_file():
                return name
        except OSError:
            pass
    return None


def check_not_nested(run_dir: Path) -> None:
    """A new run's directory may not be inside another run's directory, a sweep's directory, or a sweeps'
    storage path (a folder whose subfolders are sweep directories): RunDirError, one line, before anything
    is made. Its parents as given and as resolved (through links) are both looked at."""
    import os

    parents = dict.fromkeys([*Path(os.path.abspath(run_dir)).parents, *run_dir.resolve().parents])
    for p in parents:
        if _holds_run(p):
            raise RunDirError(f"--run-dir {run_dir} is inside the run directory {p} (it holds run.json): a run's "
                              "folder is its own; pick a --run-dir outside it")
        found = _sweep_dir(p)
        if found is not None:
            raise RunDirError(f"--run-dir {run_dir} is inside the sweep directory {p} (it holds {found}): pick a "
                              "--run-dir outside it")
    for p in parents:
        try:
            children = [c for c in os.scandir(p) if c.is_dir(follow_symlinks=False)]
        except OSError:
            continue
        for c in children:
            found = _sweep_dir(Path(c.path))
            if found is not None:
                raise RunDirError(f"--run-dir {run_dir} is inside {p}, a sweeps' storage path (its sweep {c.name} "
                                  f"holds {found}): pick a --run-dir outside it")


def check_new_run_dir(run_dir: Path) -> None:
    """A directory a new run may use: missing, empty, or holding only an owner lock; one that holds a run
    (continued with ``tmcl resume``) or anything else (a user's own files) is refused."""
    from tmcl.durable import LOCK_FILE

    if (ckpt.checkpoint_dir(run_dir) / ckpt.LATEST).exists() or (run_dir / "run.json").exists():
        raise RunDirError(f"{run_dir} already holds a run: continue it with `tmcl resume {run_dir}` or pick another --run-dir")
    if run_dir.exists() and not run_dir.is_dir():
        return  # make_output_dir names it
    try:
        others = sorted(p.name for p in run_dir.iterdir() if p.name != LOCK_FILE) if run_dir.is_dir() else []
    except OSError as e:
        raise RunDirError(f"cannot read the run directory {run_dir}: {e.strerror or e}; pick another --run-dir") from None
    if others:
        shown = ", ".join(others[:3]) + (f" and {len(others) - 3} more" if len(others) > 3 else "")
        raise RunDirError(f"{run_dir} holds files that are not a tmcl run ({shown}): pick an empty or new --run-dir")


def _train_owned(cfg: ExperimentConfig, run_dir: Path, owner, created: list[Path], uri: str, experiment: str,
                 progress: bool, parent_run_id: str | None, extra_tags: dict[str, str] | None,
                 register_model: str | None, wait_s: float) -> Summary:
    """``train`` from the point where this process owns the (new or empty) run directory."""
    import json

    from tmcl.durable import remove_if_empty

    try:
        check_new_run_dir(run_dir)  # again, under the lock: a run another process started here in between
        created += ensure_cache_dir()
        init_ray()
        # refuses GPUs the cluster lacks (once the wait for joining nodes is over): no run yet
        resources = res.plan(cfg.run, res.ready_cluster(cfg.run, seconds=wait_s))
        check_plan_dtype_here([cfg], resources)
    except BaseException:
        owner.release()  # its lock file gone: the directory removed where it is empty
        remove_if_empty(created)  # refused before anything was written: no run directory left
        raise
    tracker = Tracker(uri, experiment)
    tags = {"env": cfg.env, "method": cfg.method, "seed": str(cfg.seed), "preset": cfg.preset,
            **provenance.tags(), **(extra_tags or {})}
    ckpt.atomic_write_text(run_dir / "config.yaml", cfg.to_yaml())
    # the run's identity before its MLflow run: a kill between the two leaves a run directory that
    # `tmcl resume` completes (it finds the MLflow run by the identity tag, or creates it)
    import uuid

    from workers.infra.tracking import has_password, without_password

    # no password in files: a resume takes it from the environment or --tracking-uri (tracking.with_password)
    meta = {"tracking_uri": without_password(uri), "tracking_password": has_password(uri), "experiment": experiment,
            "run_id": None, "identity": uuid.uuid4().hex, "tags": tags, "parent_run_id": parent_run_id,
            "source_digest": provenance.source_digest()}
    if register_model:
        meta["register_model"] = register_model
    ckpt.atomic_write_text(run_dir / "run.json", json.dumps(meta, indent=2))
    faults.hit("before_mlflow_run", 0)
    try:
        _open_run(tracker, cfg, run_dir, meta)
    except Exception as e:
        from workers.infra.tracking import write_refusal

        refusal = write_refusal(e, uri, experiment)  # the server refused the run's creation (a new experiment's)
        if refusal is None or tracker.run_id is not None:
            raise
        for name in ("run.json", "config.yaml"):  # nothing exists in MLflow: the run directory goes too
            (run_dir / name).unlink(missing_ok=True)
        owner.release()
        remove_if_empty(created)
        raise TrackingError(refusal) from None
    return _drive(cfg=cfg, run_dir=run_dir, tracker=tracker, state=None, progress=progress, resources=resources,
                  register_model=register_model)


IDENTITY_TAG = "tmcl.identity"


def _open_run(tracker: Tracker, cfg: ExperimentConfig, run_dir: Path, meta: dict[str, Any]) -> None:
    """Create the MLflow run that run.json announces (tagged with its identity), then record its id there."""
    import json

    tracker.start(cfg.run_name, {**meta["tags"], IDENTITY_TAG: meta["identity"]}, cfg.flat(), cfg.to_yaml(),
                  parent_run_id=meta.get("parent_run_id"))
    faults.hit("after_mlflow_run", 0)
    meta["run_id"] = tracker.run_id
    ckpt.atomic_write_text(run_dir / "run.json", json.dumps(meta, indent=2))


def check_plan_dtype_here(cfgs: list[ExperimentConfig], resources: res.Resources) -> None:
    """``plan.dtype=bfloat16`` where this machine's CPU (or GPU) has no bf16 kernels is refused here,
    before any run exists, when the cluster is this machine alone; on other clusters each rollout
    worker refuses it on its own node (DeviceError) as it starts."""
    from tmcl.experiment import DeviceError, check_plan_dtype, resolve_device
    from workers.infra import ray_api as ray

    cfgs = [c for c in cfgs if c.plan.dtype == "bfloat16"]
    if not cfgs:
        return
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    if len(nodes) != 1 or nodes[0]["NodeID"] != ray.get_runtime_context().get_node_id():
        return
    for cfg in cfgs:
        try:
            device = resolve_device(cfg.run.device, resources.worker_gpus > 0)
        except DeviceError:
            return  # the actors refuse that device themselves
        check_plan_dtype(cfg, device)


def ensure_cache_dir() -> list[Path]:
    """The reference cache (workers/runtime/references.py) created before anything starts: one line naming it and
    TMCL_CACHE_DIR when it cannot be. Returns the directories created (``remove_if_empty``)."""
    from tmcl.durable import make_output_dir
    from workers.runtime.references import cache_dir

    return make_output_dir(cache_dir(), "the reference cache", "set TMCL_CACHE_DIR to a writable directory")


def resume(run_dir: str | os.PathLike, progress: bool = True, tracking_uri: str | None = None,
           resource_wait_s: float | None = None, allow_code_change: bool = False) -> Summary:
    """Continue an interrupted run from its last completed iteration, in the same MLflow run. What it cannot
    honour (an unreadable run.json or config.yaml, a config.yaml edited since the checkpoint, a finished run)
    is refused before anything starts, the MLflow run untouched. ``tracking_uri``: the run's store with its
    password, which run.json does not hold (else from the environment: ``tracking.with_password``). Refused
    while another process drives the run (``tmcl.durable.claim``), and where the code (its commit, its source
    files' digest, the libraries' versions) differs from the checkpoint's unless ``allow_code_change``, which
    then tags the run with the resuming commit and both source digests (``tag_code_change``)."""
    faults.active()
    actor_start_timeout()
    res.wait_seconds(resource_wait_s)  # a bad value refused before anything starts
    run_dir = Path(run_dir)
    meta_path, cfg_path = run_dir / "run.json", run_dir / "config.yaml"
    if not meta_path.is_file() or not cfg_path.is_file():
        raise RunDirError(f"{run_dir} is not a run directory (no run.json / config.yaml): start a run with `tmcl train`")
    from tmcl.durable import claim

    owner = claim(run_dir)  # refused while another process drives it (its PID named)
    try:
        return _resume_owned(run_dir, progress, tracking_uri, resource_wait_s, allow_code_change)
    finally:
        owner.release()


RESUMED_COMMITS_TAG = "tmcl.resumed_commits"  # the commits that resumed a run with other code than its own
# the source digests it ran with, in order ("<before> -> <after>", comma separated: each resume with other source)
RESUMED_SOURCES_TAG = "tmcl.resumed_sources"


def tag_code_change(client, run_id: str, saved: dict[str, Any] | None) -> None:
    """MLflow run ``run_id``, resumed with other code than its checkpoint's (``--allow-code-change``), tagged
    with the resuming commit (``RESUMED_COMMITS_TAG``) and, where the source differs, both source digests
    (``RESUMED_SOURCES_TAG``); a run resumed so twice keeps the earlier changes in front."""
    now, tags = provenance.code_identity(), client.get_run(run_id).data.tags
    before = tags.get(RESUMED_COMMITS_TAG)
    client.set_tag(run_id, RESUMED_COMMITS_TAG, str(now["commit"]) if not before else f"{before},{now['commit']}")
    old = (saved or {}).get("source")
    if old and old != now["source"]:
        change = f"{old} -> {now['source']}"
        earlier = tags.get(RESUMED_SOURCES_TAG)
        client.set_tag(run_id, RESUMED_SOURCES_TAG, change if not earlier else f"{earlier},{change}")


def _resume_owned(run_dir: Path, progress: bool, tracking_uri: str | None,
                  resource_wait_s: float | None, allow_code_change: bool = False) -> Summary:
    """``resume`` from the point where this process owns the run directory."""
    from workers.infra.tracking import check_not_deleted, check_reachable, sqlite_path, with_password

    meta_path, cfg_path = run_dir / "run.json", run_dir / "config.yaml"
    ckpt.clean(run_dir)  # temp files of writes a kill interrupted: the dead owner's, as this process holds the lock
    meta, cfg = _run_identity(meta_path), _run_config(cfg_path)
    d = ckpt.checkpoint_dir(run_dir)
    uri = with_password(meta["tracking_uri"], bool(meta.get("tracking_password")), tracking_uri)
    check_reachable(uri)
    if uri.startswith("sqlite:///") and not sqlite_path(uri).is_file():
        raise RunDirError(f"{meta_path} names the MLflow store {uri}, which does not exist: restore that file, or "
                          "start a new run with `tmcl train`")
    check_not_deleted(uri, experiment=meta["experiment"], run_id=meta["run_id"])
    import mlflow

    # the checks read the store through a client of their own: the run's Tracker (which gives MLflow its
    # URI, and a server's password, through this process's environment) comes once Ray has started, so
    # that none of Ray's processes inherits them
    client = mlflow.MlflowClient(uri)
    if meta["run_id"] is None:  # killed between run.json and its MLflow run, or before run.json had its id
        return _resume_unopened(run_dir=run_dir, meta=meta, cfg=cfg, uri=uri, client=client, progress=progress,
                                resource_wait_s=resource_wait_s)
    try:
        run = client.get_run(meta["run_id"])
    except Exception as e:  # noqa: BLE001 - MLflow raises its own kinds for a missing run
        raise ckpt.CheckpointError(f"{run_dir} belongs to MLflow run {meta['run_id']}, which "
                                   f"{meta['tracking_uri']} does not have ({type(e).__name__})") from None
    status = run.info.status
    state = None
    if (d / ckpt.LATEST).exists() or (d / ckpt.FINAL).exists():
        state = ckpt.load(d / ckpt.LATEST)
        if state["mlflow_run_id"] != meta["run_id"]:
            raise ckpt.CheckpointError(
                f"checkpoint of run {state['mlflow_run_id']} in {run_dir}, which belongs to run {meta['run_id']}"
            )
        _same_config(state["config"], cfg, cfg_path)
        changes = provenance.code_changes(state.get("code"))
        if changes and not allow_code_change:
            raise ckpt.CheckpointError(
                f"{run_dir}'s checkpoint was made by other code than this ({'; '.join(changes)}): half a run on "
                f"each would be neither; resume with that code, or pass --allow-code-change (the run is then "
                f"tagged {RESUMED_COMMITS_TAG} with this commit and {RESUMED_SOURCES_TAG} with both source digests)")
    _same_run(run, meta, cfg, meta_path)
    # a run is over when its last checkpoint says so, whatever MLflow's status (an outage's run that a
    # server back too soon recorded FINISHED still resumes)
    if status == "FINISHED" and (state is None or state["iteration"] >= cfg.run.iterations - 1):
        what = ("its checkpoints were removed" if state is None else
                f"all {state['iteration'] + 1} of its iterations are done")
        raise ckpt.CheckpointError(
            f"MLflow run {meta['run_id']} of {run_dir} finished ({what}): nothing to resume; for a longer run "
            f"start a new one (`tmcl train --env {cfg.env} --method {cfg.method} --preset {cfg.preset} --seed "
            f"{cfg.seed} --set run.iterations=N`)")
    if state is None:  # killed before its first checkpoint: start again from scratch, in the same MLflow run
        print(f"[tmcl] {run_dir} has no checkpoint yet (killed during its first iteration): starting it again "
              f"from scratch in MLflow run {meta['run_id']}")
    init_ray()
    resources = res.plan(cfg.run, res.ready_cluster(cfg.run, seconds=res.wait_seconds(resource_wait_s)))
    check_plan_dtype_here([cfg], resources)
    tracker = Tracker(uri, meta["experiment"])
    tracker.start(cfg.run_name, {}, {}, "", run_id=meta["run_id"])
    if state is not None and provenance.code_changes(state.get("code")):
        tag_code_change(tracker.client, tracker.run_id, state.get("code"))
    return _drive(cfg=cfg, run_dir=run_dir, tracker=tracker, state=state, progress=progress,
                  resources=resources, reopened=True,
                  register_model=meta.get("register_model"))


def _same_run(run, meta: dict[str, Any], cfg: ExperimentConfig, meta_path: Path) -> None:
    """The MLflow run run.json names is this run directory's: its identity tag (where it has one) is
    run.json's, and the configuration it logged as params is config.yaml's."""
    from workers.infra.tracking import param_text

    tagged = run.data.tags.get(IDENTITY_TAG)
    if tagged is not None and meta.get("identity") is not None and tagged != meta["identity"]:
        raise RunDirError(f"{meta_path} names MLflow run {meta['run_id']}, whose identity tag {tagged} is not "
                          f"run.json's {meta['identity']}: the run directory and the MLflow run are of two runs")
    logged, now = run.data.params, {k: param_text(v) for k, v in cfg.flat().items()}
    diff = [k for k in now if k in logged and logged[k] != now[k]]
    if diff:
        shown = ", ".join(f"{k} ({logged[k]!r} logged, {now[k]!r} in config.yaml)" for k in diff[:5])
        raise RunDirError(f"{meta_path.parent / 'config.yaml'} differs from the configuration MLflow run "
                          f"{meta['run_id']} logged: {shown}; restore the file the run wrote")


def _resume_unopened(run_dir: Path, meta: dict[str, Any], cfg: ExperimentConfig, uri: str, client,
                     progress: bool, resource_wait_s: float | None = None) -> Summary:
    """A run whose MLflow run was never recorded in run.json: adopt the run tagged with its identity (a
    kill came after its creation), else create it as ``train`` would have; then run it from scratch (no
    checkpoint can exist before the MLflow run)."""
    import json

    exp = client.get_experiment_by_name(meta["experiment"])
    found = [] if exp is None else client.search_runs(
        [exp.experiment_id], f"tags.`{IDENTITY_TAG}` = '{meta['identity']}'", max_results=2)
    init_ray()
    resources = res.plan(cfg.run, res.ready_cluster(cfg.run, seconds=res.wait_seconds(resource_wait_s)))
    check_plan_dtype_here([cfg], resources)
    tracker = Tracker(uri, meta["experiment"])
    if found:
        meta["run_id"] = found[0].info.run_id
        ckpt.atomic_write_text(run_dir / "run.json", json.dumps(meta, indent=2))
        print(f"[tmcl] {run_dir} was stopped as its MLflow run {meta['run_id']} started: starting it from scratch "
              "in that run")
        tracker.start(cfg.run_name, {}, {}, "", run_id=meta["run_id"])
        # killed inside its creation: what the creation logs after the run exists may be missing
        tracker.complete({**meta["tags"], IDENTITY_TAG: meta["identity"]}, cfg.flat(), cfg.to_yaml())
    else:
        print(f"[tmcl] {run_dir} was stopped before its MLflow run existed: starting it from scratch")
        _open_run(tracker, cfg, run_dir, meta)
    return _drive(cfg=cfg, run_dir=run_dir, tracker=tracker, state=None, progress=progress, resources=resources,
                  reopened=bool(found),
                  register_model=meta.get("register_model"))


def _run_identity(path: Path) -> dict[str, Any]:
    """run.json: which MLflow run (tracking URI, experiment, run id) a run directory belongs to."""
    import json

    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise RunDirError(f"{path} cannot be read ({type(e).__name__}: {e}): the run directory has lost its "
                          "identity and cannot be resumed; start a new run with `tmcl train`") from None
    missing = [k for k in ("tracking_uri", "experiment", "run_id")
               if not isinstance(meta, dict) or not isinstance(meta.get(k), str) or not meta[k]]
    if missing == ["run_id"] and meta.get("run_id") is None and isinstance(meta.get("identity"), str) \
            and isinstance(meta.get("tags"), dict) and meta["identity"]:
        _check_meta(meta, path)
        return meta  # written before its MLflow run (train): resume finds or creates that run
    if missing:
        raise RunDirError(f"{path} lacks {', '.join(missing)}: the run directory has lost its identity and cannot "
                          "be resumed; start a new run with `tmcl train`")
    _check_meta(meta, path)
    return meta


def _check_meta(meta: dict[str, Any], path: Path) -> None:
    """run.json's fields as ``train`` writes them, each of its type and form, refused now (one line) rather
    than where the run first reads them (the model's registration: after the last iteration)."""
    import re

    from workers.infra.tracking import check_names, check_uri

    def bad(key: str, why: str) -> RunDirError:
        return RunDirError(f"{path}: {key} {why}; restore the file the run wrote, or start a new run with `tmcl train`")

    if meta.get("run_id") is not None and not re.fullmatch(r"[0-9a-f]{32}", str(meta["run_id"])):
        raise bad("run_id", f"{str(meta['run_id'])[:40]!r} is not an MLflow run id (32 hex digits)")
    for key in ("identity",):
        if key in meta and not (isinstance(meta[key], str) and re.fullmatch(r"[0-9a-f]{32}", meta[key])):
            raise bad(key, "is not a run identity (32 hex digits)")
    if "tags" in meta and not (isinstance(meta["tags"], dict) and all(
            isinstance(k, str) and isinstance(v, str) for k, v in meta["tags"].items())):
        raise bad("tags", "is not a mapping of names to strings")
    for key in ("parent_run_id", "register_model"):
        if meta.get(key) is not None and not isinstance(meta[key], str):
            raise bad(key, "is not a string")
    if not isinstance(meta.get("tracking_password", False), bool):
        raise bad("tracking_password", "is not true or false")
    try:
        check_uri(meta["tracking_uri"], f"{path}'s tracking_uri")
        check_names(meta["experiment"], meta.get("register_model"))
    except TrackingError as e:
        raise RunDirError(f"{path}: {e}") from None


def _run_config(path: Path) -> ExperimentConfig:
    """config.yaml, validated as every configuration is."""
    import yaml
    from pydantic import ValidationError

    from tmcl import envs as tenvs
    from tmcl import methods, presets
    from tmcl.config import ConfigError, explain

    try:
        cfg = ExperimentConfig.model_validate(yaml.safe_load(path.read_text()))
    except (OSError, yaml.YAMLError) as e:
        raise RunDirError(f"{path} cannot be read ({type(e).__name__}): restore the file the run wrote") from None
    except ValidationError as e:
        raise RunDirError(f"{path} is not a valid configuration ({explain(e)}): restore the file the run "
                          "wrote") from None
    # its env, method and preset resolved again as `tmcl train` resolves them: known names, and the
    # method's fixed keys as the method needs them
    try:
        tenvs.spec(cfg.env)
        presets.get(cfg.preset)
        methods.get(cfg.method).check(cfg)
    except (ConfigError, ValueError) as e:
        raise RunDirError(f"{path} is not a configuration this version runs ({e}): restore the file the run "
                          "wrote") from None
    return cfg


def _same_config(saved: dict[str, Any], cfg: ExperimentConfig, path: Path) -> None:
    """Refuse a config.yaml that differs from the configuration the checkpoint was made with: a resume
    continues that experiment, and half a run under other settings would be neither."""
    before, now = ExperimentConfig.model_validate(saved).flat(), cfg.flat()
    diff = [k for k in dict.fromkeys([*before, *now]) if before.get(k) != now.get(k)]
    if diff:
        shown = ", ".join(f"{k} ({before[k]!r} in the checkpoint, {now.get(k)!r} in config.yaml)" for k in diff[:5])
        raise ckpt.CheckpointError(
            f"{path} differs from the configuration its checkpoint was made with: {shown}"
            f"{f' and {len(diff) - 5} more' if len(diff) > 5 else ''}; restore it to resume, or start a new "
            "run with those settings (`tmcl train ... --set KEY=VALUE`)")


def _drive(cfg, run_dir, tracker, state, progress, resources, reopened: bool = False,
           register_model: str | None = None) -> Summary:
    exp = None
    try:
        exp = Experiment(cfg, run_dir, tracker, resources, progress)
        exp.register_model = register_model
        summary = exp.run(state, reopened=reopened)
    except (KeyboardInterrupt, SystemExit):
        tracker.end("KILLED")
        raise
    except BaseException as e:
        if tracker.uri.startswith(("http://", "https://")) and unreachable(e):
            # the server gone for longer than MLflow's retries: the run cannot be marked, it is resumed;
            # never ended at this process's exit either (a server back by then would record FINISHED)
            tracker.detach()
            faults.hit("after_outage", 0)
            raise outage_error(tracker.uri, run_dir, f"tmcl resume {run_dir}") from None
        fault = store_fault(e)
        if fault is not None:  # the store itself failed (locked, full): nothing can be marked; it is resumed
            tracker.detach()
            raise store_fault_error(fault, tracker.uri, run_dir, f"tmcl resume {run_dir}") from None
        tracker.end("FAILED")
        raise
    finally:
        if exp is not None:
            exp.shutdown()
    tracker.end("FINISHED")
    return summary
