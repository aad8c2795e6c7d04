"""The driver of one experiment (docs/paper-and-code.md §1): per iteration, collect, fit, evaluate,
checkpoint, log. The commands that drive it, ``train`` and ``resume``, are ``workers.runtime.commands``.

Rollout workers and the learner are Ray actors; the driver alone talks to MLflow and writes the run
directory. Beside it: ``ray_session`` (Ray's start and the job's runtime env), ``pool`` (the rollout
workers and the fault-tolerant scheduler of their chunks), ``references`` (what a run is measured
against, computed once), ``metrics`` (the arithmetic behind the logged numbers).
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tmcl import envs as tenvs
from tmcl import families
from tmcl import metric_names as names
from tmcl.config import ExperimentConfig
from tmcl.contracts import FitResult
from tmcl.experiment import test_params
from tmcl.seeding import episode_seeds
from workers.infra import faults, provenance
from workers.infra import resources as res
from workers.infra.ray_session import job_env_vars
from workers.infra.tracking import Tracker
from workers.runtime import checkpoint as ckpt
from workers.runtime import export, references
from workers.runtime.metrics import assignment_scores, error_metrics, head_selection, normalized_return
from workers.runtime.pool import MAX_WORKER_RESTARTS, Job, WorkerPool, actor_start_timeout
from workers.runtime.results import ChunkStats, References

# the times that include logging itself: logged after the rest of an iteration
LATE_TIMES = (names.LOG_S, names.ITERATION_S)
# the rollout workers' version of the final model's weights (the video's), which no iteration's (it + 1) can be
FINAL_WEIGHTS = -2


class PhaseClock:
    """Where an iteration's wall time goes: seconds per phase (``time/<phase>_s``) and, from the clock's
    start, the whole (``time/iteration_s``), so the phases add up to the iteration but for the loop's own
    bookkeeping between them."""

    PHASES = names.ITERATION_PHASES

    def __init__(self):
        self.start = time.perf_counter()
        self.seconds = dict.fromkeys(self.PHASES, 0.0)
        self.ran: set[str] = set()

    @contextlib.contextmanager
    def phase(self, name: str):
        tic = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - tic
            self.ran.add(name)

    def metrics(self) -> dict[str, float]:
        """The phases that have run so far, and the time since the clock started."""
        return {**{names.seconds(k): v for k, v in self.seconds.items() if k in self.ran},
                names.ITERATION_S: time.perf_counter() - self.start}


@dataclass(frozen=True)
class Iteration:
    """The iteration the steps of ``Experiment.run`` work on: its index, the progress bar it shows on, and
    the clock each step times itself on (``time/<phase>_s``)."""

    it: int
    bar: Any
    clock: PhaseClock = field(default_factory=PhaseClock)

    def status(self, what: str) -> None:
        self.bar.set_description(f"iter {self.it}: {what}")


@dataclass(frozen=True)
class Collected:
    """What ``_collect`` hands on: the iteration's training episodes, what collecting them took, and the
    learner's store size after them."""

    episodes: list[dict]
    stats: ChunkStats
    transitions: int


@dataclass
class Summary:
    run_id: str
    run_dir: Path
    tracking_uri: str
    history: list[dict[str, Any]] = field(default_factory=list)
    random_return: float = float("nan")
    worker_restarts: int = 0
    has_heads: bool = False  # the family's (``Family.has_heads``): the history has the assignment's scores

    @property
    def final(self) -> dict[str, Any]:
        return self.history[-1] if self.history else {}


class Experiment:
    def __init__(
        self,
        cfg: ExperimentConfig,
        run_dir: Path,
        tracker: Tracker,
        resources: res.Resources,
        progress: bool = True,
        placement_group=None,
    ):
        """``resources``: what each actor asks Ray for (``workers.infra.resources.plan``). ``placement_group``:
        a Tune trial's group, laid out as ``Resources.bundles`` makes it (bundle 1 the learner, bundles
        2.. the rollout workers); None schedules the actors anywhere."""
        from workers.infra import ray_api as ray

        setup_tic = time.perf_counter()
        self.ray = ray
        self.cfg, self.run_dir, self.tracker = cfg, Path(run_dir), tracker
        faults.set_config(cfg.flat())
        self.progress = progress
        self.spec = tenvs.spec(cfg.env)
        self.has_heads = families.get(cfg.algo).has_heads
        cfg_dict = cfg.model_dump(mode="json")
        def place(bundle: int) -> dict[str, Any]:
            if placement_group is None:
                return {}
            from workers.infra.ray_api import PlacementGroupSchedulingStrategy

            return {"scheduling_strategy": PlacementGroupSchedulingStrategy(placement_group, bundle)}

        r = self.resources = resources
        from workers.runtime.learner import Learner
        from workers.runtime.rollout import RolloutWorker

        # what the actors must see as this process does (ray_session.job_env_vars): the job's runtime env has
        # it already where this process started Ray; given again for a process whose Ray someone else started
        passed = job_env_vars()
        extra = {"runtime_env": {"env_vars": passed}} if passed else {}
        self.learner = (
            ray.remote(Learner)
            .options(num_cpus=r.learner_cpus, num_gpus=r.learner_gpus, max_restarts=0, **place(1), **extra)
            .remote(cfg_dict, r.learner_threads)
        )
        self.pool = WorkerPool(ray, [
            ray.remote(RolloutWorker)
            .options(num_cpus=r.worker_cpus, num_gpus=r.worker_gpus, max_restarts=MAX_WORKER_RESTARTS,
                     **place(2 + i), **extra)
            .remote(cfg_dict, i, r.worker_threads)
            for i in range(cfg.run.num_workers)
        ], cfg)
        self._logged: dict[str, set[int]] = {}
        self._shared_refs: dict[tuple[str, int], Any] = {}  # the references' episodes, in Ray's store
        self._last_test_episode: dict[str, Any] | None = None  # the latest evaluation's first on test group 0
        # every saved checkpoint also as an artifact of the MLflow run; a sweep's trial leaves them to Tune's
        # storage (uploaded once), its final checkpoint and model still logged
        self.checkpoint_artifacts = True
        self.register_model: str | None = None  # a model-registry name for the final model (tmcl train)
        try:
            self.devices = self._started()
            self.setup_seconds = time.perf_counter() - setup_tic
        except BaseException:
            self.shutdown()
            raise

    def _started(self) -> dict[str, Any]:
        """Wait for every actor's constructor; tag the run with where each computes. An actor that
        cannot use ``run.device`` (e.g. ``cuda`` under a CPU build of torch) raises DeviceError."""
        from tmcl.experiment import DeviceError
        from workers.infra.ray_api import GetTimeoutError

        r, timeout = self.resources, actor_start_timeout()
        try:
            learner, *workers = self.ray.get(
                [self.learner.info.remote()] + [w.ping.remote() for w in self.pool.actors], timeout=timeout
            )
        except GetTimeoutError:
            raise res.ResourceError(
                f"the learner and rollout workers were not all scheduled within {timeout:g} s "
                f"({r.learner_cpus:g} CPU + {r.learner_gpus:g} GPU for the learner, {r.worker_cpus:g} CPU + "
                f"{r.worker_gpus:g} GPU for each of {len(self.pool)} workers): free those resources, lower "
                "run.*_cpus / run.*_gpus, or raise TMCL_ACTOR_START_TIMEOUT"
            ) from None
        except DeviceError as e:  # an actor's own check (its info or ping raised it: Ray's task error is one)
            raise DeviceError(str(getattr(e, "cause", None) or e).strip().splitlines()[-1]) from None

        # a job of fewer chunks than workers plans on the idle actors' threads too, where they are on one node
        nodes = {info.node_id for info in [learner, *workers]}
        if len(nodes) == 1 and None not in nodes and not self.cfg.run.torch_threads:
            self.pool.spare_threads = (r.learner_threads, r.worker_threads)
        alone = self.pool.chunk_threads(1)
        tags = {"device.learner": learner.describe(), "device.workers": "; ".join(sorted({w.describe() for w in workers}))}
        tags["resources"] = (f"learner {r.learner_cpus:g} CPU {r.learner_gpus:g} GPU; each of "
                             f"{len(workers)} workers {r.worker_cpus:g} CPU {r.worker_gpus:g} GPU"
                             + (f"; a chunk planned alone takes {alone} threads" if alone else ""))
        for key, value in tags.items():
            self.tracker.tag(key, value)
        for name, info, share in [("learner", learner, r.learner_gpus)] + [
            (f"worker {i}", w, r.worker_gpus) for i, w in enumerate(workers)
        ]:
            if share and not info.device.startswith("cuda") and self.cfg.run.device == "auto":
                print(f"[tmcl] {name} holds a GPU share ({share:g}) but torch sees no CUDA device there: "
                      "it computes on the CPU (install a CUDA build of torch on that node)")
        return {"learner": learner, "workers": workers}

    # ----- the protocol ----------------------------------------------------------------------------
    def run(self, start: dict[str, Any] | None, on_iteration=None, reopened: bool = False) -> Summary:
        """Iterations from ``start`` (a checkpoint's state; None: from scratch) to the end.
        ``on_iteration(row, checkpoint_dir)`` is called after each iteration is logged, with the directory
        of the checkpoint saved at that iteration, or None where ``run.checkpoint_every`` saved none.
        ``reopened``: the MLflow run existed before (a resume from scratch: killed before its first
        checkpoint). In a reopened run, a metric is logged only at the steps it lacks: iterations redone
        after an older checkpoint, or half logged before a kill, end up logged exactly once."""
        ray, cfg, tracker = self.ray, self.cfg, self.tracker
        if start is not None or reopened:
            self._logged = tracker.all_logged_steps()
        history: list[dict[str, Any]] = list(start["history"]) if start else []
        first = start["iteration"] + 1 if start else 0
        total_steps = start["total_steps"] if start else 0
        tic = time.perf_counter()
        # the references: the checkpoint's, else computed (a checkpoint of an older version may lack them)
        kept = (start or {}).get("references")
        refs = References.from_state(kept) if kept else references.compute(self.cfg, self.spec, self.pool)
        setup = {names.SETUP_S: self.setup_seconds, names.REFERENCES_S: time.perf_counter() - tic}
        random_return = float(np.mean(refs.random))
        self._metrics({**references.reference_metrics(refs), **(setup if start is None else {})},
                      step=0)  # once
        if start:
            ray.get(self.learner.set_state.remote(start["learner"]))
            # a kill may have cut the checkpointed iteration's logging short: logged again (each metric once),
            # its logging timed as it is now, so that a resumed run has every time/* metric at every step
            last, tic = start["history"][-1], time.perf_counter()
            self._log_iteration(last, start["history"], saved=True, later=LATE_TIMES)
            log_s = time.perf_counter() - tic
            self._metrics({names.LOG_S: log_s, names.ITERATION_S: last.get(names.ITERATION_S, 0.0) + log_s},
                          step=last["env_steps"])
        weights_ref = self.learner.get_weights.remote()
        bar = _progress(cfg.run.iterations, first, self.progress)
        for it in range(first, cfg.run.iterations):
            i = Iteration(it, bar)
            collected = self._collect(i, weights_ref)  # fault points: after_collect, worker_mid_chunk (in the workers)
            total_steps += collected.stats.steps
            fit, weights_ref = self._fit(i)  # after_fit (and learner_fit, in the learner): the fitted weights
            history.append(self._evaluate(i, collected, fit, total_steps, weights_ref, refs))
            saved = self._checkpoint(i, history, total_steps, refs, random_return)  # mid_checkpoint, after_checkpoint
            self._log(i, history, saved, refs, on_iteration)  # after_metrics, after_artifacts
        bar.close()
        tic = time.perf_counter()
        self._finish(history)
        if history:  # the final model, its video and export: once, after the last iteration
            self._metrics({names.FINISH_S: time.perf_counter() - tic}, step=history[-1]["env_steps"])
        return Summary(run_id=tracker.run_id, run_dir=self.run_dir, tracking_uri=tracker.uri, history=history,
                       random_return=random_return, worker_restarts=self.pool.restarts, has_heads=self.has_heads)

    # ----- one iteration, step by step (``run``): each step ends at its fault point -------------------
    def _collect(self, i: Iteration, weights_ref) -> Collected:
        """The iteration's training episodes (at random in the first ``run.random_iterations``), planned with
        ``weights_ref``, into the learner's store."""
        cfg = self.cfg
        i.status("collect")
        with i.clock.phase("collect"):
            episodes, stats = self.pool.collect(
                phase="train", split="train", group=None, n=cfg.run.train_episodes, iteration=i.it,
                random_actions=i.it < cfg.run.random_iterations, weights_version=i.it, weights_ref=weights_ref)
            transitions = self.ray.get(self.learner.add.remote(episodes))
        faults.hit("after_collect", i.it)
        return Collected(episodes, stats, transitions)

    def _fit(self, i: Iteration) -> tuple[FitResult, Any]:
        """The learner's fit on everything collected so far, and its fitted weights (an object ref)."""
        i.status("fit")
        with i.clock.phase("fit"):
            fit = self.ray.get(self.learner.fit.remote(i.it))
            weights_ref = self.learner.get_weights.remote()
        faults.hit("after_fit", i.it)
        return fit, weights_ref

    def _evaluate(self, i: Iteration, collected: Collected, fit: FitResult, env_steps: int, weights_ref,
                  refs: References) -> dict[str, Any]:
        """The iteration's row: its training episodes, the evaluation of the fitted model (``weights_ref``),
        the fit's losses and assignment."""
        i.status("evaluate")
        st = collected.stats
        row: dict[str, Any] = {
            "iteration": i.it,
            "env_steps": env_steps,
            "transitions": collected.transitions,
            names.TRAIN_RETURN: float(np.mean([np.sum(e["reward"]) for e in collected.episodes])),
        }
        evaluation, plan_s, planned = self.evaluate(i.it, refs, weights_ref, i.clock)
        plan_s, planned = plan_s + st.plan_seconds, planned + st.planned_actions
        row.update(evaluation)
        row.update({names.model(k): v for k, v in fit.losses.items()})
        with i.clock.phase("scores"):
            if self.has_heads:
                row.update(assignment_scores(fit.assignment))
        if planned:
            row[names.PLAN_MS_PER_ACTION] = 1000.0 * plan_s / planned
        row[names.WORKER_RESTARTS] = self.pool.restarts
        if self.has_heads:
            row["_assignment"] = fit.assignment.plain()
            if "_selection" in row:
                row.update(head_selection(row["_selection"], row["_assignment"])[1])
        return row

    def _checkpoint(self, i: Iteration, history: list[dict[str, Any]], total_steps: int, refs: References,
                    random_return: float) -> bool:
        """Every ``run.checkpoint_every`` iterations and at the last: the run's whole state, the learner's
        (store included), saved before anything of the iteration (the history's last row) is logged (a
        driver killed in between logs the iteration on resume, with the phases timed so far). Whether it
        saved one."""
        cfg, it, row = self.cfg, i.it, history[-1]
        saved = (it + 1) % cfg.run.checkpoint_every == 0 or it == cfg.run.iterations - 1
        row.update(i.clock.metrics())
        with i.clock.phase("checkpoint"):
            if saved:
                state = {
                    "iteration": it,
                    "total_steps": total_steps,
                    "history": history,
                    "random_return": random_return,
                    "references": refs.state(),
                    "mlflow_run_id": self.tracker.run_id,
                    "config": cfg.model_dump(mode="json"),
                    "code": provenance.code_identity(),  # a resume with other code is refused (unless allowed)
                    "learner": self.ray.get(self.learner.get_state.remote()),
                }
                ckpt.save(ckpt.checkpoint_dir(self.run_dir) / ckpt.LATEST, state,
                          before_rename=lambda _tmp, it=it: faults.hit("mid_checkpoint", it))
                faults.hit("after_checkpoint", it)
        row.update(i.clock.metrics())
        return saved

    def _log(self, i: Iteration, history: list[dict[str, Any]], saved: bool, refs: References,
             on_iteration) -> None:
        """The iteration's metrics and artifacts in MLflow (the history's last row), its description, then its
        own logging time: ``time/iteration_s`` is the wall time from its first step to here, the phases' sum
        plus the loop's own bookkeeping between them (milliseconds)."""
        row = history[-1]
        with i.clock.phase("log"):
            self._log_iteration(row, history, saved, later=LATE_TIMES)
            self.tracker.describe(export.run_description(self.cfg, row, refs, self._run_tags()))
        row.update(i.clock.metrics())
        self._metrics({k: row[k] for k in LATE_TIMES}, step=row["env_steps"])
        if on_iteration is not None:
            on_iteration(row, ckpt.checkpoint_dir(self.run_dir) if saved else None)
        i.bar.set_postfix_str(_postfix(row, self.has_heads))
        i.bar.update(1)

    def evaluate(self, it: int, refs: References, weights_ref,
                 clock: PhaseClock | None = None) -> tuple[dict[str, float], float, int]:
        """The model of iteration ``it`` on each test group (returns, normalized returns, k-step model
        errors; their means over groups) and, with ``run.eval_train_episodes``, on training parameters.
        Returns (metrics, planning seconds, planned actions). ``clock``: times the phases ``evaluate``
        (the test episodes, their own model errors with them) and ``model_error`` (the shared episodes')."""
        clock = clock or PhaseClock()
        with clock.phase("evaluate"):
            row, plan_s, planned = self._evaluate_episodes(it, refs, weights_ref)
        with clock.phase("model_error"):
            row.update(references.shared_errors(cfg=self.cfg, pool=self.pool, refs=refs, placed=self._shared_refs,
                                                it=it, weights_ref=weights_ref))
        self._group_means(row)
        return row, plan_s, planned

    def _evaluate_episodes(self, it: int, refs: References, weights_ref) -> tuple[dict[str, float], float, int]:
        cfg, row = self.cfg, {}
        plan_s, planned, group_returns, explored = 0.0, 0, [], 0
        groups = range(len(self.spec.test_groups) if cfg.run.eval_episodes else 0)
        per_group = self.pool.collect_many([Job(phase="test", split="test", group=g, n=cfg.run.eval_episodes, iteration=it,
                                           random_actions=False, weights_version=it + 1, weights_ref=weights_ref,
                                           model_error=True, params=test_params(cfg, g, cfg.run.eval_episodes))
                                            for g in groups])
        selection = []
        for g, (teps, tst) in zip(groups, per_group, strict=True):
            if self.has_heads:
                selection += _head_counts(g, teps)
            if g == 0:
                self._last_test_episode = teps[0]  # the final model's episode is the run's video
            plan_s, planned = plan_s + tst.plan_seconds, planned + tst.planned_actions
            explored += tst.explore_steps
            group_returns.append(float(np.mean([np.sum(e["reward"]) for e in teps])))
            row[names.group(g, "return")] = group_returns[-1]
            row.update(error_metrics(tst.model_error, references.error_scale(self.cfg, refs, g),
                                     names.group(g, "")))
            if refs.true_dynamics:
                row[names.group(g, "normalized_return")] = normalized_return(
                    group_returns[-1], refs.random[g], refs.true_dynamics[g])
        if selection:  # which head each member planned with, per test parameter (read against the fit's assignment)
            row["_selection"] = selection
        if explored:  # a family whose agent explores before it is scored (Family.explores): not training steps
            row[names.TEST_EXPLORE_STEPS] = explored
        if group_returns:
            row[names.TEST_RETURN] = float(np.mean(group_returns))
        if cfg.run.eval_train_episodes:
            eteps, etst = self.pool.collect(phase="eval_train", split="train", group=None,
                                            n=cfg.run.eval_train_episodes,
                                       iteration=it, random_actions=False, weights_version=it + 1,
                                       weights_ref=weights_ref, model_error=True)
            row[names.EVAL_TRAIN_RETURN] = float(np.mean([np.sum(e["reward"]) for e in eteps]))
            if etst.explore_steps:
                row[names.EVAL_TRAIN + "explore_steps"] = etst.explore_steps
            row.update(error_metrics(etst.model_error, references.error_scale(self.cfg, refs, None),
                                     names.EVAL_TRAIN))
        return row, plan_s, planned

    def _group_means(self, row: dict[str, float]) -> None:
        """``test/<key>``: the mean over the test groups of each per-group key every group has."""
        groups = len(self.spec.test_groups) if self.cfg.run.eval_episodes else 0
        if not groups:
            return
        errors = [names.model_error(k, "", kind, median) for kind in names.ERROR_KINDS
                  for k in self.cfg.run.model_error_steps for median in (False, True)]
        for key in ["normalized_return"] + errors:
            values = [row.get(names.group(g, key)) for g in range(groups)]
            if all(v is not None for v in values):
                row[names.TEST + key] = float(np.mean(values))

    # ----- logging ---------------------------------------------------------------------------------
    def _metrics(self, values: dict[str, float], step: int) -> None:
        """Log the metrics that this run does not have at ``step`` yet."""
        new = {k: v for k, v in values.items() if step not in self._logged.get(k, ())}
        if new:
            self.tracker.metrics(new, step=step)
        for k in new:
            self._logged.setdefault(k, set()).add(step)

    def _log_iteration(self, row: dict[str, Any], history: list[dict[str, Any]], saved: bool,
                       later: tuple[str, ...] = ()) -> None:
        """The iteration's metrics (each once; those in ``later`` left for the caller), its assignment table
        and figure, the returns so far, and the checkpoint where one was saved at this iteration. Artifacts
        are rewritten whole, so logging an iteration again (on resume) completes what a kill cut short."""
        it = row["iteration"]
        metrics = {k: v for k, v in row.items()
                   if "/" in k and k not in later and isinstance(v, int | float) and math.isfinite(v)}
        metrics["iteration"] = it
        self._metrics(metrics, step=row["env_steps"])
        faults.hit("after_metrics", it)
        export.iteration_artifacts(tracker=self.tracker, cfg=self.cfg, param_name=self.spec.param_name, row=row,
                                   history=history, run_dir=self.run_dir,
                                   saved=saved and self.checkpoint_artifacts)
        faults.hit("after_artifacts", it)

    def _run_tags(self) -> dict[str, str]:
        """The MLflow run's tags (a sweep's trial names its sweep and variant there), read once."""
        if getattr(self, "_tags", None) is None:
            self._tags = dict(self.tracker.client.get_run(self.tracker.run_id).data.tags)
        return self._tags

    def _finish(self, history: list[dict[str, Any]]) -> None:
        """The final checkpoint, model and returns table, and the episode's video (``workers.runtime.export``)."""
        state = self.ray.get(self.learner.model_state.remote())
        export.final(self.tracker, state, self.run_dir, history, self.register_model)
        worker = self.pool.actors[0]
        last = self._last_test_episode
        if last is not None:  # the final model's first test episode replayed: no planning again
            record = functools.partial(worker.record.remote, test_group=0, seed=int(last["seed"]), noise_seed=0,
                                       weights_version=FINAL_WEIGHTS, weights=None, actions=np.asarray(last["act"]),
                                       param=float(last["param"]))
        else:  # a resume after the last iteration: a fresh episode with the final model
            seed = episode_seeds(self.cfg.seed, self.cfg.run.iterations, "test", 0, 1)[0]
            first = test_params(self.cfg, 0, 1)
            record = functools.partial(worker.record.remote, test_group=0, seed=seed, noise_seed=seed,
                                       weights_version=FINAL_WEIGHTS, weights=self.learner.get_weights.remote(),
                                       param=None if first is None else first[0])
        export.video(self.tracker, self.ray, record, self.run_dir)

    def shutdown(self) -> None:
        for a in [*self.pool.actors, self.learner]:
            self.ray.kill(a, no_restart=True)


def _head_counts(g: int, episodes: list[dict]) -> list[dict[str, Any]]:
    """Test group ``g``'s planning steps per member and head, summed over its episodes of each parameter
    (``tmcl.collect.Episode.head_counts``); [] where the agent chose no heads (the averaged ablation)."""
    by_param: dict[float, np.ndarray] = {}
    for ep in episodes:
        if ep.get("head_counts") is not None:
            p = float(ep["param"])
            by_param[p] = by_param.get(p, 0) + np.asarray(ep["head_counts"])
    if not by_param:
        return []
    params = sorted(by_param)
    return [{"group": g, "params": params, "counts": [by_param[p].tolist() for p in params]}]


def _postfix(row: dict[str, Any], has_heads: bool) -> str:
    parts = [f"train {row[names.TRAIN_RETURN]:.1f}"]
    if names.TEST_RETURN in row:
        parts.append(f"test {row[names.TEST_RETURN]:.1f}")
    if has_heads:
        parts.append(f"nmi {row[names.ASSIGNMENT_NMI]:.2f}")
    return ", ".join(parts)


def _progress(total: int, initial: int, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, unit="iter", dynamic_ncols=True)

