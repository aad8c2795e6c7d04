"""A run's references, computed once per run and cached on the driver's disk: the returns of random
actions and of MPC with the exact dynamics, the model errors' scale, and the episodes every method of a
seed is scored on (the shared-episode model errors, every iteration).

MPC with the true dynamics depends only on the env, the planner's configuration, the episode length and
the episodes' seeds, not on the method or the model, so the runs of a sweep that share those (every method
of one seed) compute it once. The cache lives in ``$TMCL_CACHE_DIR`` (default ``~/.cache/tmcl``): per key a
JSON file with the returns and a ``.pt`` file with the episodes' observations and actions (tensors, read
with ``weights_only``; the model errors on shared episodes are taken on them), written atomically; delete
the folder to recompute.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from tmcl import metric_names as names
from tmcl.config import ExperimentConfig
from tmcl.durable import atomic_save, atomic_write_text
from tmcl.experiment import stratified, test_params
from tmcl.planning.model_error import delta_scale
from tmcl.seeding import PHASES, chunk_seed, derive_seed, episode_seeds
from workers.runtime.metrics import error_metrics
from workers.runtime.pool import Job, WorkerPool
from workers.runtime.results import ExactEpisodes, References

# raise when the reference planner or the envs' physics change what a cached entry means
VERSION = 1
# random episodes per training parameter (at least) behind the model errors' training scale
SCALE_EPISODES_PER_PARAM = 2


def cache_dir() -> Path:
    root = os.environ.get("TMCL_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "tmcl"
    )
    return Path(root) / "references"


def key(entry: dict[str, Any]) -> str:
    import torch

    text = json.dumps({"version": VERSION, "torch": torch.__version__, **entry}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def load(k: str) -> ExactEpisodes | None:
    """The cached episodes under key ``k`` (their returns, observations and actions, and what computing them
    took), or None (also for an unreadable or incomplete entry, recomputed then)."""
    import torch

    d = cache_dir()
    try:
        meta = json.loads((d / f"{k}.json").read_text())
        returns = [float(x) for x in meta["returns"]]
        episodes = torch.load(d / f"{k}.pt", map_location="cpu", weights_only=True)["episodes"]
        if len(episodes) != len(returns) or not all(
            isinstance(e["obs"], torch.Tensor) and isinstance(e["act"], torch.Tensor) for e in episodes
        ):
            return None
    except Exception:  # noqa: BLE001 - a missing, truncated or foreign entry is recomputed, never trusted
        return None
    return ExactEpisodes(returns=returns, episodes=[{"obs": e["obs"], "act": e["act"]} for e in episodes],
                         seconds=float("nan") if meta.get("seconds") is None else float(meta["seconds"]))


def store(k: str, entry: dict[str, Any], result: ExactEpisodes) -> None:
    """Cache ``result`` (returns and episodes) under key ``k`` (a cache that cannot be written is skipped:
    it only saves time). The episodes go first: an entry is complete once its JSON file exists."""
    try:
        d = cache_dir()
        d.mkdir(parents=True, exist_ok=True)
        atomic_save({"episodes": result.episodes}, d / f"{k}.pt")
        seconds = None if math.isnan(result.seconds) else result.seconds
        atomic_write_text(d / f"{k}.json", json.dumps({**entry, "returns": result.returns, "seconds": seconds},
                                                      indent=1))
    except OSError as e:
        print(f"[tmcl] could not cache a reference return in {cache_dir()}: {e}")


def compute(cfg: ExperimentConfig, spec, pool: WorkerPool) -> References:
    """What a run's results are measured against, per test group: the mean return of uniformly random
    actions, of MPC with the exact dynamics (this run's planner on the env's torch physics, or on the
    MuJoCo simulator itself), the scale of the model errors (the std of each dimension's one-step
    change in the random episodes, on the group's and on the training parameters), and the episodes of
    both references, on which every iteration's model is scored (the shared-episode errors). None of it
    depends on the method: the episodes' seeds come from the run's seed alone."""
    n = max(cfg.run.eval_episodes, cfg.run.reference_episodes)
    groups = range(len(spec.test_groups))
    out = References()
    # the random episodes on the parameters the scored episodes get (``run.test_params``: the group's in
    # turn, a normalized return's denominators on its own parameters), as the exact-dynamics reference's
    for eps, _ in pool.collect_many([Job(phase="random", split="test", group=g, n=n, iteration=0, random_actions=True,
                                         weights_version=-1, params=test_params(cfg, g, n)) for g in groups]):
        out.random.append(float(np.mean([float(np.sum(e["reward"])) for e in eps])))
        out.scale_test.append(delta_scale([e["obs"] for e in eps]).tolist())
        out.episodes["random"].append([_tensors(e) for e in eps])
    # the training scale from every training parameter in turn: a random draw of few episodes can miss
    # one, and the dimensions only it moves then get a near-zero scale (CrippledAnt's legs)
    train = spec.train_params
    params = stratified(train, max(n, SCALE_EPISODES_PER_PARAM * len(train)))
    seeds = episode_seeds(cfg.seed, 0, "reference", 0, len(params))
    eps = pool.on_worker(0, lambda w: w.random_episodes.remote(params, seeds))
    out.scale_train = delta_scale([e["obs"] for e in eps]).tolist()
    for ref in _true_dynamics(cfg, spec, pool, list(groups) if cfg.run.exact_reference else [], n):
        out.true_dynamics.append(float(np.mean(ref.returns)))
        out.true_dynamics_seconds.append(float(ref.seconds))
        out.episodes["reference"].append(ref.episodes)
    return out


def _true_dynamics(cfg: ExperimentConfig, spec, pool: WorkerPool, groups: list[int], n: int) -> list[ExactEpisodes]:
    """MPC with the exact dynamics on each test group of ``groups``: max(n, |group|) episodes, the group's
    parameters in turn (a stratified draw), cached (``workers.runtime.references``): their returns and episodes.
    The groups not cached are computed together, group g on worker g mod num_workers; ``seconds``: its
    own time on its worker."""
    from workers.infra.ray_api import ActorUnavailableError, RayActorError

    found, calls = {}, {}
    for g in groups:
        group = spec.test_groups[g]
        params = stratified(group, max(n, len(group)))
        seeds = episode_seeds(cfg.seed, 1, "reference", g, len(params))
        noise_seed = chunk_seed(cfg.seed, 1, "reference", g, 0)
        plan = cfg.plan.single_particle().model_dump(mode="json")
        entry = {"env": cfg.env, "plan": plan, "episode_len": cfg.run.episode_len, "params": params,
                 "seeds": seeds, "noise_seed": noise_seed}
        k = key(entry)
        found[g] = load(k)
        if found[g] is None:
            calls[g] = (k, entry, lambda w, p=params, s=seeds, ns=noise_seed: w.true_dynamics_returns.remote(p, s, ns))
    workers = len(pool)
    free_at = dict.fromkeys(range(workers), time.perf_counter())  # when each worker's queue reaches a call
    pending = {calls[g][2](pool.actors[g % workers]): g for g in calls}
    while pending:
        (ref,), _ = pool.ray.wait(list(pending), num_returns=1)
        g = pending.pop(ref)
        w = g % workers
        try:
            result = pool.ray.get(ref)
        except (RayActorError, ActorUnavailableError):  # a dead worker: again on its restarted self
            result = pool.on_worker(w, calls[g][2])
        now = time.perf_counter()
        result.seconds, free_at[w] = now - free_at[w], now
        store(calls[g][0], calls[g][1], result)
        found[g] = result
    return [found[g] for g in groups]


def shared_errors(cfg: ExperimentConfig, pool: WorkerPool, refs: References, placed: dict, it: int,
                  weights_ref) -> dict[str, float]:
    """The model of iteration ``it`` scored on the episodes every method of this seed shares (the
    references', ``refs.episodes``): ``test/group<i>/<kind>/model_error_<k>`` for kind ``random``
    (uniformly random actions) and ``reference`` (MPC with the exact dynamics: states a good controller
    visits). One call per (kind, group), spread over the workers. ``placed``: the episodes' handles in Ray's
    object store, filled at the first call of a run and kept by the caller for the next."""
    steps = tuple(cfg.run.model_error_steps)
    shared = refs.episodes
    if not steps or not shared or not cfg.run.eval_episodes:
        return {}
    from workers.infra.ray_api import ActorUnavailableError, RayActorError

    if not placed:  # the episodes go to the object store once per run (``placed`` keeps them)
        placed.update({(kind, g): pool.ray.put(eps) for kind, per_group in shared.items()
                       for g, eps in enumerate(per_group)})
    jobs = sorted(placed)
    calls = [
        (lambda w, key=key, i=i: w.model_errors.remote(
            placed[key], derive_seed(cfg.seed, it, PHASES["shared_errors"], key[1], i), it + 1,
            weights_ref, steps))
        for i, key in enumerate(jobs)
    ]
    pending = {i: calls[i](pool.actors[i % len(pool)]) for i in range(len(jobs))}
    row: dict[str, float] = {}
    for i, (kind, g) in enumerate(jobs):
        try:
            sums = pool.ray.get(pending[i])
        except (RayActorError, ActorUnavailableError):  # a dead worker: again on its restarted self
            sums = pool.on_worker(i % len(pool), calls[i])
        row.update(error_metrics(sums, error_scale(cfg, refs, g), names.group(g, f"{kind}/")))
    return row


def error_scale(cfg: ExperimentConfig, refs: References, g: int | None) -> list[float]:
    """The model errors' per-dimension scale for test group ``g`` (None: the training parameters)."""
    if g is None or cfg.run.error_scale == "train":
        return refs.scale_train
    return refs.scale_test[g]


def reference_metrics(refs: References) -> dict[str, float]:
    out = {names.RANDOM_RETURN: float(np.mean(refs.random))}
    for g, r in enumerate(refs.random):
        out[names.ref(g, "random_return")] = r
        if refs.true_dynamics:
            out[names.ref(g, "true_dynamics_return")] = refs.true_dynamics[g]
        seconds = refs.true_dynamics_seconds[g:g + 1]
        if seconds and math.isfinite(seconds[0]):  # what computing it took (where it was, cached or not)
            out[names.ref(g, "true_dynamics_seconds")] = seconds[0]
    return out


def _tensors(episode: dict[str, Any]) -> dict[str, Any]:
    """An episode's observations and actions as tensors (what a checkpoint holds)."""
    import torch

    return {"obs": torch.tensor(np.asarray(episode["obs"])), "act": torch.tensor(np.asarray(episode["act"]))}
