"""The exact-simulator reference of the MuJoCo envs (tmcl.planning.simulator): rollouts from a saved physics
state reproduce the env's own steps, and MPC with the simulator as its model acts far better than random."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tmcl import envs as tenvs
from tmcl.collect import collect
from tmcl.planning import Noise, PlanConfig
from tmcl.planning.simulator import SimulatorAgent, SimulatorRollout

MUJOCO = ["hopper", "slim_humanoid", "halfcheetah", "crippled_ant"]


def stepped(slug: str, seed: int, steps: int, **kw):
    """An env of ``slug`` after ``steps`` random steps from reset seed ``seed``."""
    env = tenvs.make(slug, **kw).unwrapped
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, env.action_space.shape))
    return env


@pytest.mark.parametrize("slug", MUJOCO)
def test_rollout_from_a_saved_state_reproduces_env_step(slug):
    spec = tenvs.spec(slug)
    # test group 1 (or CrippledAnt's leg 3): a drawn mass scale or a crippled leg the rollout must honour
    env = stepped(slug, seed=3, steps=9, split="test", test_group=len(spec.test_groups) - 1)
    ro = SimulatorRollout([env], spec)
    ro.prepare()
    rng = np.random.default_rng(1)
    cand = rng.uniform(-1.2, 1.2, (1, 3, 15, spec.act_dim)).clip(-1, 1)  # M = 3 candidates of 15 steps
    obs, nxt = ro.trajectories(cand)
    returns = ro.returns(torch.from_numpy(cand))
    # candidate 1, then stepped by the env itself from the same state
    real_obs, real_next, rewards = [], [], []
    for t in range(15):
        real_obs.append(env._obs())
        o, r, *_ = env.step(cand[0, 1, t])
        real_next.append(o)
        rewards.append(r)
    np.testing.assert_allclose(obs[0, 1], np.stack(real_obs), rtol=0, atol=1e-9)
    np.testing.assert_allclose(nxt[0, 1], np.stack(real_next), rtol=0, atol=1e-9)
    assert float(returns[0, 1]) == pytest.approx(sum(rewards), abs=1e-9)
    assert not np.allclose(nxt[0, 0], nxt[0, 1])  # the candidates' own actions, not one shared sequence


def test_rollout_holds_each_env_to_its_own_parameter():
    spec = tenvs.spec("halfcheetah")
    light, heavy = (stepped("halfcheetah", 0, 0, params=(p,)) for p in (0.1, 3.0))
    ro = SimulatorRollout([light, heavy], spec)
    ro.prepare()
    cand = np.ones((2, 1, 10, spec.act_dim))
    obs, nxt = ro.trajectories(cand)
    for i, env in enumerate((light, heavy)):
        for t in range(10):
            np.testing.assert_allclose(nxt[i, 0, t], env.step(cand[i, 0, t])[0], rtol=0, atol=1e-9)
    assert not np.allclose(nxt[0, 0], nxt[1, 0])


def test_rewards_after_a_termination_are_not_counted():
    spec = tenvs.spec("hopper")
    # a termination the envs do not have ([C] runs every episode to its end): the torso below 1.22 m
    falls = dataclasses.replace(spec, termination=lambda obs, act, nxt: nxt[..., 0] < 1.22)
    env = stepped("hopper", 0, 0)
    ro, ro_falls = SimulatorRollout([env], spec), SimulatorRollout([env], falls)
    ro.prepare()
    ro_falls.prepare()
    cand = torch.full((1, 1, 40, 3), -1.0, dtype=torch.float64)
    obs, nxt = ro.trajectories(cand.numpy())
    r = spec.reward(*(torch.from_numpy(x) for x in (obs, cand.numpy(), nxt)))[0, 0]
    done = (torch.from_numpy(nxt[0, 0, :, 0]) < 1.22).nonzero()
    assert len(done), "the hopper should fall under full negative torques"
    first = int(done[0])
    assert float(ro_falls.returns(cand)[0, 0]) == pytest.approx(float(r[: first + 1].sum()))
    assert float(ro.returns(cand)[0, 0]) == pytest.approx(float(r.sum()))


@pytest.mark.slow  # ~25 s: the default suite's 20 minutes are nearly spent
@pytest.mark.parametrize("slug, steps, candidates, horizon, margin", [
    ("halfcheetah", 60, 50, 10, 50.0),
    ("crippled_ant", 60, 32, 8, 100.0),
])
def test_exact_simulator_mpc_beats_random_actions_on_every_test_group(slug, steps, candidates, horizon, margin):
    """Every test parameter of the env, planned in one batch with a small CEM (2 threads)."""
    spec = tenvs.spec(slug)
    cfg = PlanConfig(candidates=candidates, elites=candidates // 5, iterations=3, horizon=horizon,
                     particles_per_member=1)
    for g, group in enumerate(spec.test_groups):
        envs = [tenvs.make(slug, split="test", test_group=g) for _ in group]
        seeds = list(range(len(group)))
        agent = SimulatorAgent(envs, spec, cfg, Noise(torch.Generator().manual_seed(0)), threads=2)
        planned, _ = collect(envs, seeds, agent, episode_len=steps)
        random, _ = collect(envs, seeds, None, episode_len=steps)
        for p, r in zip(planned, random, strict=True):
            assert p.ret > r.ret + margin, (slug, g, p.param, p.ret, r.ret)


def test_simulator_agent_refuses_an_env_without_mujoco_state():
    envs = [tenvs.make("pendulum")]
    with pytest.raises(ValueError, match="not a MuJoCo env"):
        SimulatorAgent(envs, tenvs.spec("pendulum"), PlanConfig(), Noise())
