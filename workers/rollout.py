"""The rollout worker: B environments and an MPC agent in one Ray actor (RLlib's EnvRunner shape).

Stateless between calls apart from caches: every ``sample`` names the weights (an object ref put once
per iteration by the driver) and the seeds of its episodes, so a restarted worker (Ray reruns the
constructor) answers a repeated call exactly as the first one would have.
"""

from __future__ import annotations

import os

import torch

from tmcl.collect import collect
from tmcl.config import ExperimentConfig
from tmcl.experiment import make_agent, make_envs, make_model, set_threads


class RolloutWorker:
    def __init__(self, config: dict, worker_index: int):
        self.cfg = ExperimentConfig.model_validate(config)
        self.worker_index = worker_index
        self.threads = set_threads(self.cfg, self.cfg.run.num_workers)
        self.device = torch.device(self.cfg.run.device)
        self.model = make_model(self.cfg).to(self.device)
        self.model.eval()
        self.num_envs = self.cfg.run.envs_per_worker
        self.agent = make_agent(self.cfg, self.model, self.num_envs)
        self._envs: dict[tuple[str, int | None], list] = {}
        self._weights_version: int | None = None

    def ping(self) -> dict:
        """Health check: who and where this worker is."""
        return {"worker_index": self.worker_index, "pid": os.getpid(), "threads": self.threads}

    def _set_weights(self, version: int, weights: dict | None) -> None:
        if weights is None or version == self._weights_version:
            return
        self.model.load_state_dict({k: v.to(self.device) for k, v in weights.items()})
        self._weights_version = version

    def sample(
        self,
        split: str,
        test_group: int | None,
        seeds: list[int],
        noise_seed: int,
        random_actions: bool,
        weights_version: int,
        weights: dict | None,
    ) -> dict:
        """Run one episode per seed (in rounds of B envs) and return them as plain arrays.

        ``weights``: the model state (Ray resolves the driver's object ref; the worker loads it once
        per version). ``random_actions``: uniform actions in [-1, 1] (the protocol's iteration 0).
        """
        key = (split, test_group)
        if key not in self._envs:
            self._envs[key] = make_envs(self.cfg, split, test_group, self.num_envs)
        agent = None
        if not random_actions:
            self._set_weights(weights_version, weights)
            self.agent.noise.generator.manual_seed(noise_seed)
            agent = self.agent
        episodes, stats = collect(self._envs[key], seeds, agent, episode_len=self.cfg.run.episode_len)
        return {
            "episodes": [ep.to_dict() for ep in episodes],
            "steps": stats.steps,
            "plan_seconds": stats.plan_seconds,
            "planned_actions": stats.planned_actions,
            "worker_index": self.worker_index,
        }
