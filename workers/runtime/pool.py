"""The rollout workers of one experiment and the scheduler of their chunks.

A job is ``n`` episodes of one phase of the protocol; its episodes are dealt to the workers in chunks of
``run.envs_per_worker`` (planned together in one batched call). Every chunk's seeds are derived from the
run's seed, so a chunk whose worker died, or hung past ``run.chunk_timeout_s``, is collected again,
identically, on the worker Ray restarts: a run ends with exactly the planned transitions.

A job of fewer chunks than workers leaves workers (and the learner) idle while it runs: where all of the
experiment's actors share one node, its chunks plan on the idle ones' threads too (``spare_threads``;
e.g. the main job's four training episodes, one chunk, on both of a 2-core machine's cores instead of
one). The thread count follows from the job's chunk count alone, so a chunk redone runs as it first ran;
the planner's results do not depend on it (tests/test_devices.py checks a chunk on 1 and 2 threads).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from tmcl.config import ExperimentConfig
from tmcl.seeding import chunk_seed, episode_seeds
from workers.runtime.results import Chunk, ChunkStats

MAX_WORKER_RESTARTS = 5
# how long the actors may wait to be scheduled (an autoscaling cluster starts nodes on demand)
ACTOR_START_ENV = "TMCL_ACTOR_START_TIMEOUT"


def actor_start_timeout() -> float:
    """``TMCL_ACTOR_START_TIMEOUT`` seconds (default 900), read when used; a bad value is refused naming it
    (the commands read it once before Ray starts)."""
    from workers.infra.resources import env_seconds

    return env_seconds(ACTOR_START_ENV, 900.0, 1.0, 7 * 86400.0)


@dataclass(frozen=True, kw_only=True)  # built by name: a job is eight fields, several of them flags
class Job:
    """``n`` episodes of one phase of the protocol (``WorkerPool.collect_many``): on ``split`` (test group
    ``group``) at ``iteration``, at random or planned with the weights ``weights_ref`` (version
    ``weights_version``), with the model's errors on them when ``model_error``. ``params``: episode i's
    physical parameter (``tmcl.experiment.test_params``); None: each draws its own at reset."""

    phase: str
    split: str
    group: int | None
    n: int
    iteration: int
    random_actions: bool
    weights_version: int
    weights_ref: Any = None
    model_error: bool = False
    params: tuple[float, ...] | None = None


class WorkerPool:
    """The rollout worker actors (``actors``, Ray restarts each up to MAX_WORKER_RESTARTS times) and what
    runs on them: jobs' chunks (``collect_many``), single calls retried where a worker died (``on_worker``).
    ``restarts``: the chunks and calls redone so far."""

    def __init__(self, ray, actors: list, cfg: ExperimentConfig):
        self.ray, self.actors, self.cfg = ray, actors, cfg
        self.restarts = 0
        # (threads of the whole experiment, each worker's own): set where the actors share a node
        self.spare_threads: tuple[int, int] | None = None

    def chunk_threads(self, chunks: int) -> int | None:
        """The torch threads of each chunk of a job of ``chunks`` chunks: the experiment's threads shared by
        the chunks that run at once, never fewer than a worker's own; None (as the worker started) where
        threads are not shared (``spare_threads`` unset) or there is nothing spare."""
        if self.spare_threads is None:
            return None
        return chunk_threads(chunks, len(self.actors), *self.spare_threads)

    def __len__(self) -> int:
        return len(self.actors)

    def collect(self, **job: Any) -> tuple[list[dict], dict[str, Any]]:
        """The episodes of one job (``Job``'s fields, by name): ``collect_many`` of that job alone."""
        return self.collect_many([Job(**job)])[0]

    def collect_many(self, jobs: list[Job]) -> list[tuple[list[dict], ChunkStats]]:
        """The episodes of several jobs (e.g. every test group's), their chunks dealt to the workers
        together, so that a free worker takes the next job's chunk rather than waiting for the last one of
        this job. A chunk's result depends on its seeds alone, never on the worker or on what ran beside it.
        A dead worker's chunk is redone on the worker Ray restarts; so is the chunk of a worker that has
        not answered in ``run.chunk_timeout_s`` (it is killed first). Per job: its episodes and stats,
        (``ChunkStats``), whose ``model_error`` holds the model's k-step errors on them when the job asks
        for them (``run.model_error_steps``)."""
        from workers.infra.ray_api import ActorUnavailableError, RayActorError

        ray, b = self.ray, self.cfg.run.envs_per_worker
        limit = self.cfg.run.chunk_timeout_s
        chunks: list[tuple[int, int, list[int], list[float] | None]] = []  # (job, chunk index, seeds, params)
        for j, job in enumerate(jobs):
            seeds = episode_seeds(self.cfg.seed, job.iteration, job.phase, job.group or 0, job.n)
            chunks += [(j, c, seeds[i : i + b], None if job.params is None else list(job.params[i : i + b]))
                       for c, i in enumerate(range(0, job.n, b))]
        results: list[Chunk | None] = [None] * len(chunks)
        threads = self.chunk_threads(len(chunks))
        queue, free = list(range(len(chunks))), list(range(len(self.actors)))
        pending: dict[Any, tuple[int, int, float]] = {}
        while queue or pending:
            while queue and free:
                k, w = queue.pop(0), free.pop(0)
                j, c, seeds, params = chunks[k]
                job = jobs[j]
                ref = self.actors[w].sample.remote(
                    split=job.split, test_group=job.group, seeds=seeds, params=params,
                    noise_seed=chunk_seed(self.cfg.seed, job.iteration, job.phase, job.group or 0, c),
                    random_actions=job.random_actions, weights_version=job.weights_version,
                    weights=None if job.random_actions else job.weights_ref, phase=job.phase, iteration=job.iteration,
                    model_error_steps=tuple(self.cfg.run.model_error_steps) if job.model_error else (),
                    **({"threads": threads} if threads is not None else {}),
                )
                pending[ref] = (k, w, time.monotonic())
            wait = None
            if limit is not None:
                wait = max(0.0, min(t for _, _, t in pending.values()) + limit - time.monotonic())
            done, _ = ray.wait(list(pending), num_returns=1, timeout=wait)
            if not done:  # the oldest chunk is overdue: its worker hangs
                ref = min(pending, key=lambda r: pending[r][2])
                k, w, _ = pending.pop(ref)
                self.retry(w, f"did not answer within run.chunk_timeout_s={limit:g} s; killed it")
                ray.kill(self.actors[w], no_restart=False)  # Ray restarts it (max_restarts)
                self.wait_restarted(w)
                queue.insert(0, k)
                free.append(w)
                continue
            k, w, _ = pending.pop(done[0])
            try:
                results[k] = ray.get(done[0])
            except (RayActorError, ActorUnavailableError) as e:
                self.retry(w, f"died ({type(e).__name__})", e)
                self.wait_restarted(w)
                queue.insert(0, k)
            free.append(w)
        out = []
        for j in range(len(jobs)):
            mine = [results[k] for k in range(len(chunks)) if chunks[k][0] == j]
            out.append(([ep for r in mine for ep in r.episodes], ChunkStats.of(mine)))
        return out

    def retry(self, w: int, what: str, cause: BaseException | None = None) -> None:
        self.restarts += 1
        if self.restarts > MAX_WORKER_RESTARTS * len(self.actors):
            raise RuntimeError(f"rollout workers failed {self.restarts} times; giving up (last: worker {w} "
                               f"{what})") from cause
        print(f"[tmcl] rollout worker {w} {what}; collecting its chunk again", flush=True)

    def wait_restarted(self, w: int, timeout: float | None = None) -> None:
        """Block until Ray has restarted worker ``w`` (its constructor has run again). Its node may be gone
        with it (a lost node takes every worker on it): Ray restarts it where there is room, which on an
        autoscaling cluster can be a node that is still starting; so the wait is the actors' start timeout
        (``TMCL_ACTOR_START_TIMEOUT``, 900 s) rather than a restart's few seconds."""
        from workers.infra.ray_api import ActorUnavailableError, GetTimeoutError

        timeout = actor_start_timeout() if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.ray.get(self.actors[w].ping.remote(), timeout=max(1.0, deadline - time.monotonic()))
                return
            except (ActorUnavailableError, GetTimeoutError):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"rollout worker {w} did not come back within {timeout:.0f} s: no node has room "
                                       "for it (`ray status` shows the cluster; TMCL_ACTOR_START_TIMEOUT sets "
                                       "this wait)") from None
                time.sleep(0.5)

    def on_worker(self, w: int, call):
        """``ray.get(call(worker w))``, again on the restarted worker where it died."""
        from workers.infra.ray_api import ActorUnavailableError, RayActorError

        while True:
            try:
                return self.ray.get(call(self.actors[w]))
            except (RayActorError, ActorUnavailableError) as e:
                self.retry(w, f"died ({type(e).__name__})", e)
                self.wait_restarted(w)


def chunk_threads(chunks: int, workers: int, total: int, own: int) -> int | None:
    """Threads per chunk when ``chunks`` chunks go to ``workers`` workers of an experiment of ``total``
    threads (each worker's own: ``own``): ``total`` shared by the chunks that run at once; None where that
    is no more than ``own``."""
    running = max(1, min(chunks, workers))
    threads = total // running
    return threads if threads > own else None
