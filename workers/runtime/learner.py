"""The learner: the trajectory store, the model and its trainer in one Ray actor.

The model, its optimizer and each fit run on ``run.device`` ("auto": CUDA when Ray gave the actor a GPU
share); the store stays on the CPU and is copied to the device once per fit. Everything the learner
hands out (weights, model state, checkpoint state) is CPU tensors, so a GPU-less driver reads it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from tmcl import families
from tmcl.config import ExperimentConfig
from tmcl.contracts import FitResult
from tmcl.data import TrajectoryStore
from tmcl.durable import to_cpu
from tmcl.envs import spec as env_spec
from tmcl.errors import DeviceError
from tmcl.experiment import make_model, make_trainer, resolve_device, set_threads
from workers.errors import DivergedError
from workers.infra import faults
from workers.infra.resources import DeviceInfo, device_info, given_gpu


class Learner:
    def __init__(self, config: dict, threads: int | None = None):
        """``threads``: torch threads unless ``run.torch_threads`` says otherwise; the driver derives them
        from the CPUs it reserved (``workers.infra.resources``); None leaves them as they are."""
        self.cfg = ExperimentConfig.model_validate(config)
        self.threads = set_threads(self.cfg, threads)
        self.unusable: DeviceError | None = None  # answered by info, as the rollout workers' by ping
        try:
            self.device = resolve_device(self.cfg.run.device, given_gpu())
        except DeviceError as e:
            self.unusable = e
            return
        spec = env_spec(self.cfg.env)
        self.model = make_model(self.cfg)
        self.trainer = make_trainer(self.cfg, self.model, self.device)
        self.store = TrajectoryStore(spec.obs_dim, spec.act_dim)
        self.has_heads = families.get(self.cfg.algo).has_heads

    def info(self) -> DeviceInfo:
        """Health check: where the learner computes (DeviceError where it cannot)."""
        if self.unusable is not None:
            raise self.unusable
        return device_info(self.device, self.threads)

    def add(self, episodes: list[dict]) -> int:
        """Append episodes (dicts of ``tmcl.collect.Episode``); returns the store's transition count."""
        for ep in episodes:
            self.store.add(np.array(ep["obs"]), np.array(ep["act"]), np.array(ep["reward"]), ep["param"],
                           bool(ep.get("terminated", False)), int(ep.get("seed", -1)))
        return len(self.store)

    def fit(self, iteration: int) -> FitResult:
        """One fit on everything collected so far (``tmcl.contracts.FitResult``, what crosses to the driver):
        its losses and, for a family with heads (``Family.has_heads``), its ``assignment`` (the assignment
        table, its counts and clustering scores)."""
        if faults.due("learner_fit", iteration):  # TMCL_FAULT=learner_fit:<i>:diverge, for tests
            for group in self.trainer.optimizer.param_groups:
                group["lr"] = 1e12
        result = self.trainer.fit(self.store, iteration)
        bad = {k: v for k, v in result.losses.items() if not math.isfinite(v) or abs(v) > 1e12}
        if bad or not all(math.isfinite(v) for v in result.epoch_losses):
            raise DivergedError(
                f"model loss diverged at iteration {iteration}: {bad or result.epoch_losses}; "
                "lower train.lr or check the data (nothing was checkpointed for this iteration)"
            )
        if self.has_heads and result.assignment is None:
            raise TypeError(f"the {self.cfg.algo!r} family declares has_heads but its fit reported no assignment")
        if not self.has_heads and result.assignment is not None:
            result = dataclasses.replace(result, assignment=None)
        return dataclasses.replace(result, losses=dict(result.losses),
                                   assignment=None if result.assignment is None else result.assignment.cpu())

    def get_weights(self) -> dict:
        return to_cpu(self.model.state_dict())

    def get_state(self) -> dict:
        """Everything a checkpoint needs: the trainer's state (model with normalizer, optimizer,
        generator, backward model) and the trajectory store. Tensors and plain data only."""
        return to_cpu({"trainer": self.trainer.state_dict(), "store": self.store.state_dict()})

    def model_state(self) -> dict:
        """The model alone, as its class's ``from_state`` (``tmcl.experiment.model_from_state``) reads it."""
        return to_cpu(self.model.get_state())

    def set_state(self, state: dict) -> int:
        self.trainer.load_state_dict(state["trainer"])
        self.store = TrajectoryStore.from_state_dict(state["store"])
        return len(self.store)

