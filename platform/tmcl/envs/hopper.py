"""Hopper with a randomized mass scale (docs/paper-and-code.md §2; gymnasium's hopper.xml, frame_skip 4, no termination)."""

from __future__ import annotations

import numpy as np
import torch

from .base import RandomizedMujocoEnv
from .spec import EnvSpec, ModelTransforms

DT, ALIVE_BONUS, CTRL_COST, MAX_QVEL, RESET_NOISE = 0.008, 1.0, 1e-3, 10.0, 0.005


def reward(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Forward velocity + 1 - 1e-3 |a|^2; the alive bonus is paid after a fall too ([C]).

    The forward velocity is next_obs[..., 5], the observation's (clipped) root x velocity qvel[0] after
    the step, so that the planner, which only sees observations, computes the env's own reward.
    """
    return next_obs[..., 5] + ALIVE_BONUS - CTRL_COST * (act.clamp(-1.0, 1.0) ** 2).sum(-1)


SPEC = EnvSpec(
    slug="hopper",
    gym_id="tmcl/Hopper-v0",
    title="Hopper",
    obs_dim=11,
    act_dim=3,
    episode_len=500,
    param_name="mass scale",
    train_params=(0.5, 0.75, 1.0, 1.25, 1.5),
    test_groups=((0.25, 0.375), (1.75, 2.0)),
    reward=reward,
    termination=None,
    transforms=ModelTransforms(obs_dim=11),
)


class HopperEnv(RandomizedMujocoEnv):
    """obs = [qpos[1:] (5), clip(qvel, -10, 10) (6)]."""

    spec_data = SPEC
    xml_file = "hopper.xml"
    frame_skip = 4
    step_dt = DT
    camera_config = {
        "trackbodyid": 2,
        "distance": 3.0,
        "lookat": np.array([0.0, 0.0, 1.15]),
        "elevation": -20.0,
    }

    def observe_states(self, qpos, qvel, prev_qpos):
        return np.concatenate([qpos[..., 1:], np.clip(qvel, -MAX_QVEL, MAX_QVEL)], axis=-1)

    def _reset_noise(self):
        rng = self.np_random
        return (
            self.init_qpos + rng.uniform(-RESET_NOISE, RESET_NOISE, self.model.nq),
            self.init_qvel + rng.uniform(-RESET_NOISE, RESET_NOISE, self.model.nv),
        )
