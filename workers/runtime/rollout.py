"""The rollout worker: B environments and an MPC agent in one Ray actor (RLlib's EnvRunner shape).

Stateless between calls apart from caches: every ``sample`` names the weights (an object ref put once
per iteration by the driver) and the seeds of its episodes, so a restarted worker (Ray reruns the
constructor) answers a repeated call exactly as the first one would have.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from tmcl import envs as tenvs
from tmcl import families
from tmcl.collect import collect, collect_explored
from tmcl.config import ExperimentConfig
from tmcl.errors import DeviceError
from tmcl.experiment import (
    check_plan_dtype,
    make_agent,
    make_envs,
    make_model,
    model_errors,
    reference_agent,
    resolve_device,
    set_threads,
)
from tmcl.planning import Noise
from tmcl.planning.model_error import ErrorSums
from tmcl.seeding import derive_seed
from workers.infra import faults
from workers.infra.resources import DeviceInfo, device_info, given_gpu
from workers.runtime.results import Chunk, ExactEpisodes


class RolloutWorker:
    def __init__(self, config: dict, worker_index: int, threads: int | None = None):
        """``threads``: torch threads unless ``run.torch_threads`` says otherwise (None: as they are).
        The model, the planner's workspace, histories, warm start and noise all live on ``run.device``."""
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering for the episode video
        self.cfg = ExperimentConfig.model_validate(config)
        self.family = families.get(self.cfg.algo)  # what its agent does beyond act/observe: its capabilities
        self.worker_index = worker_index
        self.threads = set_threads(self.cfg, threads)
        # a device this node cannot use is answered by ping (DeviceError, which the driver reads as such),
        # not raised here: a constructor's error reaches the driver as text only, and restarts the actor
        self.unusable: DeviceError | None = None
        try:
            self.device = resolve_device(self.cfg.run.device, given_gpu())
            check_plan_dtype(self.cfg, self.device)  # bf16 without kernels of its own: refused
        except DeviceError as e:
            self.unusable = e
            return
        self.model = make_model(self.cfg).to(self.device)
        self.model.eval()
        self.num_envs = self.cfg.run.envs_per_worker
        self.agent = make_agent(self.cfg, self.model, self.num_envs, self.device)
        # a chunk of fewer episodes than envs (e.g. one eval_train episode) plans only its own rows
        self._agents = {self.num_envs: self.agent}
        self._envs: dict[tuple[str, int | None], list] = {}
        self._weights_version: int | None = None

    def ping(self) -> DeviceInfo:
        """Health check: where this worker computes (DeviceError where it cannot)."""
        if self.unusable is not None:
            raise self.unusable
        return device_info(self.device, self.threads)

    def _set_weights(self, version: int, weights: dict | None) -> None:
        if weights is None or version == self._weights_version:
            return
        self.model.load_state_dict({k: v.to(self.device) for k, v in weights.items()})
        self._weights_version = version

    def sample(
        self,
        *,
        split: str,
        test_group: int | None,
        seeds: list[int],
        noise_seed: int,
        random_actions: bool,
        weights_version: int,
        weights: dict | None,
        params: list[float] | None = None,
        phase: str = "",
        iteration: int = -1,
        model_error_steps: tuple[int, ...] = (),
        threads: int | None = None,
    ) -> Chunk:
        """Run one episode per seed (in rounds of B envs): the episodes as plain arrays, in a ``Chunk``.

        ``weights``: the model state (Ray resolves the driver's object ref; the worker loads it once
        per version). ``random_actions``: uniform actions in [-1, 1] (the protocol's iteration 0).
        ``params``: episode i's physical parameter (the envs pinned to it); None: drawn at each reset.
        ``phase``, ``iteration``: which part of the protocol this is (for the fault point
        ``worker_mid_chunk``, which fires in the training chunks of its iteration).
        ``model_error_steps``: also return the model's k-step prediction errors on these episodes
        (``tmcl.planning.model_error``; sums, added up by the pool), from a generator seeded by
        ``noise_seed`` after the episodes. ``threads``: torch threads for this chunk alone (the pool's
        ``chunk_threads``: the threads of idle actors beside it); None: the worker's own.
        """
        if threads is not None and threads != self.threads:
            torch.set_num_threads(threads)
        try:
            return self._sample(split=split, test_group=test_group, seeds=seeds, params=params,
                                noise_seed=noise_seed, random_actions=random_actions, weights_version=weights_version,
                                weights=weights, phase=phase, iteration=iteration, model_error_steps=model_error_steps)
        finally:
            torch.set_num_threads(self.threads)

    def _sample(self, split, test_group, seeds, params, noise_seed, random_actions, weights_version, weights,
                phase, iteration, model_error_steps) -> Chunk:
        n = min(len(seeds), self.num_envs)
        if params is None:
            key = (split, test_group)
            if key not in self._envs:
                self._envs[key] = make_envs(self.cfg, split, test_group, self.num_envs)
        else:  # env i pinned to params[i] (a stratified test group: a few distinct lists per run)
            key = (split, test_group, tuple(float(p) for p in params[:n]))
            if key not in self._envs:
                self._envs[key] = [tenvs.make(self.cfg.env, params=(p,)) for p in key[2]]
        envs = self._envs[key][:n]
        agent = None
        if not random_actions:
            self._set_weights(weights_version, weights)
            if n not in self._agents:
                self._agents[n] = make_agent(self.cfg, self.model, n, self.device)
            agent = self._agents[n]
            agent.noise.generator.manual_seed(noise_seed)
        on_episode = None
        if phase == "train" and faults.active() is not None:
            # halfway through the chunk's steps when planning; after its episodes when acting at random
            steps = self.cfg.episode_steps
            if agent is not None:
                agent = _FaultAfter(agent, max(1, steps // 2), iteration)
            else:
                on_episode = lambda _ep: faults.hit("worker_mid_chunk", iteration)  # noqa: E731
        explored = 0
        hooks = agent is not None and self.family.episode_hooks
        if agent is not None and self.family.explores and phase in ("test", "eval_train"):
            # an agent that explores before it is scored (Family.explores): episodes on the same parameter first
            episodes, stats, explored = collect_explored(
                envs, seeds, agent, agent.explore_episodes, lambda p: tenvs.make(self.cfg.env, params=(p,)),
                lambda s, j: derive_seed(s, 977, j), episode_len=self.cfg.run.episode_len, episode_hooks=hooks)
        else:
            episodes, stats = collect(envs, seeds, agent, episode_len=self.cfg.run.episode_len,
                                      on_episode=on_episode,
                                      episode_hooks=hooks)
        errors = None
        if model_error_steps and not random_actions:
            noise = Noise(torch.Generator(device=self.device).manual_seed(noise_seed))
            errors = model_errors(self.cfg, self.model, [(ep.obs, ep.act) for ep in episodes],
                                  model_error_steps, noise, self.device)
        return Chunk(episodes=[ep.to_dict() for ep in episodes], steps=stats.steps, plan_seconds=stats.plan_seconds,
                     planned_actions=stats.planned_actions, worker_index=self.worker_index,
                     threads=torch.get_num_threads(), explore_steps=explored, model_error=errors)

    def true_dynamics_returns(self, params: list[float], seeds: list[int], noise_seed: int) -> ExactEpisodes:
        """Episodes of MPC with the exact dynamics and this run's planner (``tmcl.experiment.reference_agent``:
        the env's torch physics, or the MuJoCo simulator on this worker's threads): episode i on parameter
        ``params[i]`` from reset seed ``seeds[i]``, all planned in one batch: their returns, observations and
        actions."""
        episodes = self._pinned(params, seeds, lambda envs: reference_agent(
            self.cfg, envs, params, noise_seed, self.device, self.threads))
        return ExactEpisodes(returns=[ep.ret for ep in episodes],
                             episodes=[{"obs": torch.from_numpy(ep.obs), "act": torch.from_numpy(ep.act)}
                                       for ep in episodes])

    def random_episodes(self, params: list[float], seeds: list[int]) -> list[dict]:
        """Uniformly random episodes, episode i on parameter ``params[i]`` from reset seed ``seeds[i]``."""
        return [ep.to_dict() for ep in self._pinned(params, seeds, lambda envs: None)]

    def _pinned(self, params: list[float], seeds: list[int], make_agent_for) -> list:
        """One episode per parameter, each on an env pinned to it, all in one batch; the agent is
        ``make_agent_for(envs)`` (None: uniformly random actions)."""
        envs = [tenvs.make(self.cfg.env, params=(p,)) for p in params]
        try:
            episodes, _ = collect(envs, seeds, make_agent_for(envs), episode_len=self.cfg.run.episode_len)
        finally:
            for env in envs:
                env.close()
        return episodes

    def model_errors(self, episodes: list[dict], noise_seed: int, weights_version: int, weights: dict | None,
                     steps: tuple[int, ...]) -> ErrorSums:
        """The model's k-step errors (``tmcl.planning.model_error``, as sums) on given episodes ({"obs",
        "act"} each): the episodes every method of a seed shares (the references'), not its own."""
        self._set_weights(weights_version, weights)
        noise = Noise(torch.Generator(device=self.device).manual_seed(noise_seed))
        return model_errors(self.cfg, self.model, [(e["obs"], e["act"]) for e in episodes], steps, noise,
                            self.device)

    def record(
        self, test_group: int, seed: int, noise_seed: int, weights_version: int, weights: dict | None, every: int = 2,
        size: int = 160, actions: np.ndarray | None = None, param: float | None = None,
    ) -> dict:
        """One test episode planned alone (B = 1), rendered every ``every`` steps as ``size`` x ``size`` RGB
        frames; ``{"frames": uint8 [T, size, size, 3], "return": float}``, or ``{"error": why}`` where
        rendering does not work (MuJoCo needs ``MUJOCO_GL=egl`` and an EGL library). ``actions``: replay an
        episode already played from reset seed ``seed`` (the env is deterministic) instead of planning one.
        ``param``: the episode's physical parameter (None: drawn from the test group at reset)."""
        self._set_weights(weights_version, weights)
        try:
            kw = dict.fromkeys(tenvs.spec(self.cfg.env).frame_size_keys, size)
            where = {"params": (param,)} if param is not None else {"split": "test", "test_group": test_group}
            env = tenvs.make(self.cfg.env, render_mode="rgb_array", **where, **kw)
            env.reset(seed=seed)
            env.render()  # the renderer works here (collect resets the env again, to the same state)
        except Exception as e:  # no GL context, no EGL: a reason, not a failed run
            return {"error": f"{type(e).__name__}: {e}"}
        frames = []

        def frame(t: int) -> None:
            if t % every == 0:
                frames.append(env.render())

        try:
            if actions is None:
                agent = make_agent(self.cfg, self.model, 1, self.device)
                agent.noise.generator.manual_seed(noise_seed)
                limit, hooks = self.cfg.run.episode_len, self.family.episode_hooks
            else:
                agent = _Replay(actions)
                limit, hooks = min(self.cfg.run.episode_len or len(actions), len(actions)), False
            (episode,), _ = collect([env], [seed], agent, episode_len=limit, episode_hooks=hooks, on_step=frame)
        finally:  # on an error too: a renderer's GL context is not left behind
            env.close()
        return {"frames": np.stack(frames), "return": episode.ret, "fps": env.metadata.get("render_fps", 30) / every}


class _Replay:
    """An agent of one env that acts a played episode's actions again, in order (the env is deterministic)."""

    num_envs = 1

    def __init__(self, actions: np.ndarray):
        self.actions, self.t = np.asarray(actions, dtype=np.float32), 0

    def reset(self, env_ids=None) -> None:
        self.t = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.t += 1
        return self.actions[self.t - 1][None]

    def observe(self, obs, action, next_obs) -> None:
        pass


class _FaultAfter:
    """The agent, with the fault point ``worker_mid_chunk`` after its ``n``-th planning call; everything
    else is the agent's own (its episode hooks, ``begin_episodes`` / ``set_active``, included)."""

    def __init__(self, agent, n: int, iteration: int):
        self.agent, self.n, self.iteration, self.calls = agent, n, iteration, 0

    def __getattr__(self, name: str):  # only for what this class does not define
        return getattr(self.agent, name)

    def act(self, obs):
        self.calls += 1
        if self.calls == self.n:
            faults.hit("worker_mid_chunk", self.iteration)
        return self.agent.act(obs)
