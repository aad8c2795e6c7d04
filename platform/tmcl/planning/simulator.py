"""MPC with the simulator itself as the model: the exact-dynamics reference of the MuJoCo environments.

At every step the agent reads each environment's full physics state (MuJoCo's ``mjSTATE_FULLPHYSICS`` and
the solver's warm start, not the observation) and runs the run's CEM (``plan.*``, warm-started and
bounded as :func:`~tmcl.planning.cem.cem` always is) with the candidates' returns computed by the
simulator: every candidate action sequence of every environment is rolled out from that state in C by
``mujoco.rollout`` (all B x M candidates in one call, on ``threads`` threads), each action held for the
env's ``frame_skip`` substeps with the env's own action-to-control mapping (CrippledAnt's disabled leg
included) on the env's own ``MjModel`` (its drawn mass scale included). The rolled-out states become
observations through the env's own :meth:`~tmcl.envs.base.RandomizedMujocoEnv.observe_states`, and the
returns are the spec's reward (and termination) on them, exactly as the env scores a step. So the only
differences to stepping the env are the planner's: this is the ceiling the learned models plan against.

No particles: the simulator is deterministic.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout

from ..envs.base import RandomizedMujocoEnv
from ..envs.spec import EnvSpec
from .cem import cem, random_shooting
from .config import PlanConfig
from .noise import Noise


class SimulatorRollout:
    """Returns of candidate action sequences [B, M, T, A] -> [B, M] for B MuJoCo envs, from their state
    now, by the simulator."""

    def __init__(self, envs: Sequence[RandomizedMujocoEnv], spec: EnvSpec, threads: int = 1):
        self.envs, self.spec = list(envs), spec
        first = self.envs[0]
        self.frame_skip = first.frame_skip
        self.nq, self.nv = first.model.nq, first.model.nv
        self.datas = [mujoco.MjData(first.model) for _ in range(max(1, int(threads)))]
        spec_bits = mujoco.mjtState
        # where qpos and qvel sit in a full physics state: after the time
        self.q0 = mujoco.mj_stateSize(first.model, spec_bits.mjSTATE_TIME)
        self.states: np.ndarray | None = None
        self.warm: np.ndarray | None = None
        self.obs0: np.ndarray | None = None

    def prepare(self) -> None:
        """Read every env's physics state and current observation (float64) as the plan's start."""
        got = [env.physics_state() for env in self.envs]
        self.states = np.stack([s for s, _ in got])
        self.warm = np.stack([w for _, w in got])
        self.obs0 = np.stack([env._obs() for env in self.envs])

    def trajectories(self, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Roll candidates [B, M, T, A] (actions in [-1, 1]) out from the prepared states: the observations
        before and after every step, (obs, next_obs) [B, M, T, obs_dim] each, float64."""
        b, m, t, _ = cand.shape
        ctrl = np.stack([env._ctrl(cand[i]) for i, env in enumerate(self.envs)])  # [B, M, T, nu]
        ctrl = np.repeat(ctrl.reshape(b * m, t, -1), self.frame_skip, axis=1)  # each action held frame_skip substeps
        models = [env.model for env in self.envs for _ in range(m)]
        state, _ = mj_rollout.rollout(
            models, self.datas, np.repeat(self.states, m, axis=0), ctrl,
            initial_warmstart=np.repeat(self.warm, m, axis=0), persistent_pool=len(self.datas) > 1,
        )
        # the state after every env step: substeps frame_skip - 1, 2 frame_skip - 1, ...
        state = state[:, self.frame_skip - 1 :: self.frame_skip].reshape(b, m, t, -1)
        qpos = state[..., self.q0 : self.q0 + self.nq]
        qvel = state[..., self.q0 + self.nq : self.q0 + self.nq + self.nv]
        start_qpos = self.states[:, None, None, self.q0 : self.q0 + self.nq]
        prev_qpos = np.concatenate([np.broadcast_to(start_qpos, (b, m, 1, self.nq)), qpos[:, :, :-1]], axis=2)
        nxt = np.stack([env.observe_states(qpos[i], qvel[i], prev_qpos[i]) for i, env in enumerate(self.envs)])
        obs = np.concatenate([np.broadcast_to(self.obs0[:, None, None], (b, m, 1, nxt.shape[-1])), nxt[:, :, :-1]], 2)
        return obs, nxt

    def returns(self, cand: torch.Tensor) -> torch.Tensor:
        """cand [B, M, T, A] -> the undiscounted return of every candidate [B, M], rewards after a
        termination not counted."""
        act = cand.detach().to(torch.float64).clamp(-1.0, 1.0).cpu().numpy()
        obs, nxt = (torch.from_numpy(x) for x in self.trajectories(act))
        a = torch.from_numpy(act)
        r = self.spec.reward(obs, a, nxt)  # [B, M, T]
        if self.spec.termination is not None:
            done = self.spec.termination(obs, a, nxt).to(torch.bool)
            alive = torch.cat([torch.ones_like(done[..., :1]), ~done[..., :-1]], -1).long().cumprod(-1).bool()
            r = torch.where(alive, r, 0.0)
        return r.sum(-1).to(device=cand.device, dtype=cand.dtype)


class SimulatorAgent:
    """The MPC agent of :mod:`tmcl.planning.simulator` for B MuJoCo envs: ``reset`` / ``act`` / ``observe``
    like :class:`~tmcl.planning.MPCAgent`, but ``act`` reads the envs' physics, so it plans for exactly the
    envs it was given (their ``unwrapped`` MuJoCo envs), in order."""

    def __init__(self, envs: Sequence, spec: EnvSpec, cfg: PlanConfig, noise: Noise, threads: int = 1):
        raw = [getattr(env, "unwrapped", env) for env in envs]
        if not all(isinstance(env, RandomizedMujocoEnv) for env in raw):
            raise ValueError(f"{spec.slug} is not a MuJoCo env: the exact-simulator planner needs MuJoCo's state")
        self.spec, self.cfg, self.noise = spec, cfg, noise
        self.num_envs = len(raw)
        self.rollout = SimulatorRollout(raw, spec, threads)
        self.prev_plan = torch.zeros(self.num_envs, cfg.horizon, spec.act_dim)

    def reset(self, env_ids=None) -> None:
        """Start a new episode in the given envs (all when None): plan from zero."""
        idx = slice(None) if env_ids is None else torch.as_tensor(env_ids, dtype=torch.long)
        self.prev_plan[idx] = 0

    def observe(self, obs, action, next_obs) -> None:
        """Nothing: the simulator's state is all the agent reads."""

    @torch.no_grad()
    def act(self, obs) -> np.ndarray:
        """The first planned action of every env [B, act_dim] (``obs`` is not read: the state is)."""
        self.rollout.prepare()
        optimize = random_shooting if self.cfg.optimizer == "random_shooting" else cem
        plan = optimize(self.rollout.returns, self.prev_plan, self.cfg, self.noise)
        self.prev_plan = torch.cat([plan[:, 1:], torch.zeros_like(plan[:, :1])], 1)
        return plan[:, 0].clamp(-1.0, 1.0).numpy()
