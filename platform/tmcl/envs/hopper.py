"""Hopper with a randomized mass scale (docs/paper-and-code.md §2; gymnasium's hopper.xml, frame_skip 4, no termination).

The released code's env (``hopper_env.py``) pays the root's displacement over the step, (x' - x) / dt,
which the observation [qpos[1:], clip(qvel)] does not hold: it is put in front of the observation (as
HalfCheetah's), predicted as it is and never a model input. ``hopper_clipped_velocity`` is the reading
this repository had before 2026-12-23: 11 entries, paid the clipped root velocity after the step.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from .base import RandomizedMujocoEnv, StepVelocity
from .spec import EnvSpec, ModelTransforms

DT, ALIVE_BONUS, CTRL_COST, MAX_QVEL, RESET_NOISE = 0.008, 1.0, 1e-3, 10.0, 0.005


def _reward(velocity: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    return velocity + ALIVE_BONUS - CTRL_COST * (act.clamp(-1.0, 1.0) ** 2).sum(-1)


def reward(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """(x' - x) / dt + 1 - 1e-3 |a|^2, the released code's env reward; the alive bonus is paid after a fall
    too ([C]). next_obs[..., 0] is the displacement of the root over the step, over dt."""
    return _reward(next_obs[..., 0], act)


def reward_clipped_velocity(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """clip(qvel[0]', -10, 10) + 1 - 1e-3 |a|^2 on the 11-entry observation (``hopper_clipped_velocity``):
    next_obs[..., 5] is the clipped root x velocity after the step."""
    return _reward(next_obs[..., 5], act)


SPEC = EnvSpec(
    slug="hopper",
    gym_id="tmcl/Hopper-v0",
    title="Hopper",
    obs_dim=12,
    act_dim=3,
    episode_len=500,
    param_name="mass scale",
    train_params=(0.5, 0.75, 1.0, 1.25, 1.5),
    test_groups=((0.25, 0.375), (1.75, 2.0)),
    reward=reward,
    termination=None,
    # the step's displacement is a function of the step, not the state: predicted as is, never an input
    transforms=ModelTransforms(obs_dim=12, not_input=(0,), absolute=(0,)),
)
# the reading before 2026-12-23 (a variant: `--env hopper_clipped_velocity`)
SPEC_CLIPPED_VELOCITY = dataclasses.replace(
    SPEC, slug="hopper_clipped_velocity", gym_id="tmcl/HopperClippedVelocity-v0",
    title="Hopper (clipped velocity after the step)", obs_dim=11, reward=reward_clipped_velocity,
    transforms=ModelTransforms(obs_dim=11))


class HopperEnv(StepVelocity, RandomizedMujocoEnv):
    """obs = [(x - x_prev) / dt, qpos[1:] (5), clip(qvel, -10, 10) (6)]; the first entry is 0 at reset."""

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
        return np.concatenate([(qpos[..., :1] - prev_qpos[..., :1]) / self.dt, qpos[..., 1:],
                               np.clip(qvel, -MAX_QVEL, MAX_QVEL)], axis=-1)

    def _reset_noise(self):
        rng = self.np_random
        return (
            self.init_qpos + rng.uniform(-RESET_NOISE, RESET_NOISE, self.model.nq),
            self.init_qvel + rng.uniform(-RESET_NOISE, RESET_NOISE, self.model.nv),
        )


class HopperClippedVelocityEnv(HopperEnv):
    """obs = [qpos[1:] (5), clip(qvel, -10, 10) (6)], paid the clipped root x velocity after the step."""

    spec_data = SPEC_CLIPPED_VELOCITY

    def observe_states(self, qpos, qvel, prev_qpos):
        return np.concatenate([qpos[..., 1:], np.clip(qvel, -MAX_QVEL, MAX_QVEL)], axis=-1)
