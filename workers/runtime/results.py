"""What crosses the Ray boundary between the driver and its actors, typed: a rollout worker's chunk of
episodes, the sums the pool adds up per job, the exact-dynamics reference's episodes, and a run's
references. (The learner's fit is ``tmcl.contracts.FitResult``; an actor's health check is
``workers.infra.resources.DeviceInfo``.) Episodes themselves stay plain dicts of arrays
(``tmcl.collect.Episode.to_dict``): they are data, stored by the learner and in checkpoints as they are.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tmcl.planning.model_error import ErrorSums


@dataclass
class Chunk:
    """One ``RolloutWorker.sample`` call's answer: its episodes and what producing them took."""

    episodes: list[dict[str, Any]]
    steps: int  # env steps of the episodes
    plan_seconds: float  # the planner's time on them
    planned_actions: int  # the actions the planner chose (none for random actions)
    worker_index: int
    threads: int  # torch threads the chunk ran on
    explore_steps: int = 0  # the steps of the episodes an exploring agent ran before the scored ones
    model_error: ErrorSums | None = None  # the model's k-step error sums on them, where the job asked


@dataclass
class ChunkStats:
    """One job's chunks added up (``WorkerPool.collect_many``): steps, the planner's seconds and actions,
    explored steps and the model's k-step error sums (empty where the job asked for none)."""

    steps: int = 0
    plan_seconds: float = 0.0
    planned_actions: int = 0
    explore_steps: int = 0
    model_error: ErrorSums = field(default_factory=ErrorSums)

    @classmethod
    def of(cls, chunks: list[Chunk]) -> ChunkStats:
        out = cls(steps=sum(c.steps for c in chunks), plan_seconds=sum(c.plan_seconds for c in chunks),
                  planned_actions=sum(c.planned_actions for c in chunks),
                  explore_steps=sum(c.explore_steps for c in chunks))
        for c in chunks:
            if c.model_error is not None:
                out.model_error.add(c.model_error)
        return out


@dataclass
class ExactEpisodes:
    """MPC with the exact dynamics on one test group (``RolloutWorker.true_dynamics_returns``, cached by
    ``workers.runtime.references``): each episode's return, its observations and actions (tensors), and
    what computing it took on its worker (NaN: not measured)."""

    returns: list[float]
    episodes: list[dict[str, Any]]  # {"obs": tensor [T + 1, obs_dim], "act": tensor [T, act_dim]}
    seconds: float = float("nan")


@dataclass
class References:
    """What a run's results are measured against (``workers.runtime.references.compute``), per test group:
    the mean return of uniformly random actions and of MPC with the exact dynamics (empty without
    ``run.exact_reference``) and its seconds, the model errors' scale (per group and on the training
    parameters), and the episodes every method of a seed is scored on (``random`` and ``reference``, per
    group). A checkpoint holds ``state()``, the plain layout it always held."""

    random: list[float] = field(default_factory=list)
    true_dynamics: list[float] = field(default_factory=list)
    true_dynamics_seconds: list[float] = field(default_factory=list)
    scale_test: list[list[float]] = field(default_factory=list)
    scale_train: list[float] | None = None
    episodes: dict[str, list[list[dict[str, Any]]]] = field(default_factory=lambda: {"random": [], "reference": []})

    def state(self) -> dict[str, Any]:
        """Plain data (a checkpoint's ``references``, read with ``weights_only``)."""
        return {"random": self.random, "true_dynamics": self.true_dynamics,
                "true_dynamics_seconds": self.true_dynamics_seconds,
                "scale": {"test": self.scale_test, "train": self.scale_train}, "episodes": self.episodes}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> References:
        """``state()`` read back; a checkpoint of an older version may lack the seconds and the episodes."""
        scale = state.get("scale") or {}
        return cls(random=list(state["random"]), true_dynamics=list(state.get("true_dynamics") or []),
                   true_dynamics_seconds=list(state.get("true_dynamics_seconds") or []),
                   scale_test=list(scale.get("test") or []), scale_train=scale.get("train"),
                   episodes=state.get("episodes") or {})
