"""Test-time head selection as a run logs it (issue: which head plans on unseen parameters): each
episode's planning steps per member and head (``tmcl.collect``), and the share of them that planned with
the head the nearest training parameter's windows went to (``workers.runtime.metrics.head_selection``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import tmcl  # noqa: F401  (registers the gymnasium ids)
from tmcl import envs as tenvs
from tmcl import metric_names as names
from tmcl.collect import collect
from tmcl.envs import spec as env_spec
from tmcl.families.ensemble.config import ModelConfig
from tmcl.families.ensemble.model import DynamicsEnsemble
from tmcl.families.ensemble.planning import make_agent
from tmcl.planning import PlanConfig
from workers.runtime.driver import _head_counts
from workers.runtime.metrics import head_selection


class ScriptedHeads:
    """An agent whose members plan with scripted heads: member e, env b, call t -> script(e, b, t)."""

    def __init__(self, num_envs: int, members: int, num_heads: int, script):
        self.num_envs, self.num_heads, self.script, self.members = num_envs, num_heads, script, members
        self.t, self.last_heads = 0, None

    def reset(self, env_ids=None):
        self.t = 0

    def act(self, obs):
        self.last_heads = torch.tensor([[self.script(e, b, self.t) for b in range(self.num_envs)]
                                        for e in range(self.members)])
        self.t += 1
        return np.zeros((self.num_envs, 1), dtype=np.float32)

    def observe(self, obs, action, next_obs):
        pass


def test_each_episode_counts_the_heads_its_members_planned_with_on_its_own_steps():
    # three episodes on two envs (a second round of one episode: its padded row is not counted), 7 steps each
    envs = [tenvs.make("pendulum", split="test", test_group=1) for _ in range(2)]
    agent = ScriptedHeads(2, members=2, num_heads=3, script=lambda e, b, t: (e + b + (t >= 5)) % 3)
    episodes, _ = collect(envs, [1, 2, 3], agent, episode_len=7)
    assert [ep.head_counts.tolist() for ep in episodes] == [
        [[5, 2, 0], [0, 5, 2]],  # env 0: member 0 head 0 then 1 (t >= 5); member 1 head 1 then 2
        [[0, 5, 2], [2, 0, 5]],  # env 1
        [[5, 2, 0], [0, 5, 2]],  # env 0 again; env 1's row idles and counts nothing
    ]
    assert all(ep.head_counts.sum() == 2 * ep.length for ep in episodes)


def test_random_actions_and_an_averaging_agent_count_nothing():
    envs = [tenvs.make("pendulum") for _ in range(2)]
    random, _ = collect(envs, [1, 2], None, episode_len=3)
    assert all(ep.head_counts is None for ep in random)
    agent = ScriptedHeads(2, 2, 3, lambda e, b, t: 0)
    agent.act = lambda obs: np.zeros((2, 1), dtype=np.float32)  # last_heads stays None: heads averaged
    averaged, _ = collect(envs, [1, 2], agent, episode_len=3)
    assert all(ep.head_counts is None for ep in averaged)


def test_the_mpc_agent_reports_the_heads_of_its_plans():
    cheetah = env_spec("pendulum")
    model = DynamicsEnsemble(cheetah.transforms, cheetah.act_dim,
                             ModelConfig(num_heads=3, hidden_sizes=(16, 16), hidden_decays=(0.0, 0.0)), seed=0)
    agent = make_agent(model, cheetah, PlanConfig(candidates=8, elites=2, iterations=1, horizon=3, particles_per_member=1), num_envs=2, seed=0)
    envs = [tenvs.make("pendulum", split="test", test_group=0) for _ in range(2)]
    episodes, _ = collect(envs, [5, 6], agent, episode_len=6)
    for ep in episodes:
        assert ep.head_counts.shape == (model.ensemble_size, 3)
        assert (ep.head_counts.sum(-1) == 6).all()  # every member, every planning step, one head


def test_selection_is_read_against_the_nearest_training_parameters_head_in_each_member():
    # training masses 0.25 and 2.5; member 0 assigns 0.25 -> head 2 and 2.5 -> head 0, member 1 the reverse
    assignment = {"params": [0.25, 2.5],
                  "table": [[[0.1, 0.0, 0.9], [0.8, 0.2, 0.0]],
                            [[0.7, 0.3, 0.0], [0.0, 0.0, 1.0]]]}
    groups = [
        {"group": 0, "params": [0.1], "counts": [[[0, 0, 10], [10, 0, 0]]]},  # both members pick 0.25's head
        {"group": 1, "params": [2.75, 3.0], "counts": [[[4, 6, 0], [5, 0, 5]], [[0, 10, 0], [0, 0, 10]]]},
    ]
    table, metrics = head_selection(groups, assignment)
    assert metrics[names.group(0, names.SELECTION_NEAREST)] == 1.0
    # group 1: member 0 chose 2.5's head (0) 4 of 10 and 0 of 10; member 1 chose its head (2) 5 and 10 of 10
    assert metrics[names.group(1, names.SELECTION_NEAREST)] == pytest.approx((4 + 0 + 5 + 10) / 40)
    assert metrics[names.TEST + names.SELECTION_NEAREST] == pytest.approx((20 + 19) / 60)
    row = table[(table.group == 1) & (table.param == 2.75) & (table.member == 0) & (table["head"] == 1)].iloc[0]
    assert (row.steps, row.fraction, row.nearest_train_param, row.assigned) == (6, 0.6, 2.5, 0)
    assigned = table[(table.assigned == 1)].set_index(["group", "param", "member"])["head"].to_dict()
    assert assigned == {(0, 0.1, 0): 2, (0, 0.1, 1): 0, (1, 2.75, 0): 0, (1, 2.75, 1): 2,
                        (1, 3.0, 0): 0, (1, 3.0, 1): 2}


def test_a_groups_counts_are_summed_per_test_parameter():
    eps = [{"param": 3.0, "head_counts": np.array([[1, 2]])}, {"param": 2.75, "head_counts": np.array([[3, 0]])},
           {"param": 3.0, "head_counts": np.array([[0, 4]])}]
    assert _head_counts(1, eps) == [{"group": 1, "params": [2.75, 3.0], "counts": [[[3, 0]], [[1, 6]]]}]
    assert _head_counts(0, [{"param": 0.1, "head_counts": None}]) == []


def test_the_logged_numbers_are_plain_floats_a_checkpoint_loads_as_weights():
    _, metrics = head_selection([{"group": 0, "params": [0.1], "counts": [[[0, 0, 10], [10, 0, 0]]]}],
                                {"params": [0.25], "table": [[[0.1, 0.0, 0.9]], [[0.7, 0.3, 0.0]]]})
    assert all(type(v) is float for v in metrics.values())


def test_one_head_has_no_choice_to_count():
    envs = [tenvs.make("pendulum") for _ in range(2)]
    episodes, _ = collect(envs, [1, 2], ScriptedHeads(2, 2, 1, lambda e, b, t: 0), episode_len=3)
    assert all(ep.head_counts is None for ep in episodes)
