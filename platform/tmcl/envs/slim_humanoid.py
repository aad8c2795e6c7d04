"""SlimHumanoid with a randomized mass scale (docs/paper-and-code.md §2; gymnasium's humanoid.xml, frame_skip 5).

"Slim": the observation is only [qpos[2:], qvel], without gym's inertia, velocity and force terms.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from .base import RandomizedMujocoEnv
from .spec import EnvSpec, ModelTransforms

DT, CTRL_RANGE, CTRL_COST, ALIVE_BONUS, RESET_NOISE = 0.015, 0.4, 0.1, 5.0, 0.01
VEL_WEIGHT = 0.25 / DT
HEALTHY_HEIGHT = (1.0, 2.0)


def _reward(velocity: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    ctrl = CTRL_RANGE * act.clamp(-1.0, 1.0)
    height = next_obs[..., 0]
    healthy = ((height > HEALTHY_HEIGHT[0]) & (height < HEALTHY_HEIGHT[1])).to(next_obs.dtype)
    return VEL_WEIGHT * velocity - CTRL_COST * (ctrl**2).sum(-1) + ALIVE_BONUS * healthy


def reward(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """(0.25 / dt) qvel[0] - 0.1 |ctrl|^2 + 5 [1 < torso height' < 2]; ctrl = 0.4 a in actuator units.

    The released code's env reward (``slim_humanoid_env.py``): the root x velocity before the step
    (obs[..., 22] is qvel[0]), the torso height after it (next_obs[..., 0] is qpos[2]).
    """
    return _reward(obs[..., 22], act, next_obs)


def reward_next_velocity(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """As ``reward``, with the root x velocity after the step, next_obs[..., 22] (``slim_humanoid_next_velocity``)."""
    return _reward(next_obs[..., 22], act, next_obs)


SPEC = EnvSpec(
    slug="slim_humanoid",
    gym_id="tmcl/SlimHumanoid-v0",
    title="SlimHumanoid",
    obs_dim=45,
    act_dim=17,
    episode_len=1000,
    param_name="mass scale",
    train_params=(0.8, 0.9, 1.0, 1.15, 1.25),
    test_groups=((0.6, 0.7), (1.5, 1.6)),
    reward=reward,
    termination=None,
    transforms=ModelTransforms(obs_dim=45),
)


# the reward on the velocity after the step (a variant: `--env slim_humanoid_next_velocity`)
SPEC_NEXT_VELOCITY = dataclasses.replace(SPEC, slug="slim_humanoid_next_velocity",
                                         gym_id="tmcl/SlimHumanoidNextVelocity-v0",
                                         title="SlimHumanoid (velocity after the step)", reward=reward_next_velocity)


class SlimHumanoidEnv(RandomizedMujocoEnv):
    """obs = [qpos[2:] (22), qvel (23)]; the 17 actuators' ctrlrange is ±0.4 (= CTRL_RANGE)."""

    spec_data = SPEC
    xml_file = "humanoid.xml"
    frame_skip = 5
    step_dt = DT
    camera_config = {
        "trackbodyid": 1,
        "distance": 4.0,
        "lookat": np.array([0.0, 0.0, 2.0]),
        "elevation": -20.0,
    }

    def observe_states(self, qpos, qvel, prev_qpos):
        return np.concatenate([qpos[..., 2:], qvel], axis=-1)

    def _reset_noise(self):
        rng = self.np_random
        return (
            self.init_qpos + rng.uniform(-RESET_NOISE, RESET_NOISE, self.model.nq),
            self.init_qvel + rng.uniform(-RESET_NOISE, RESET_NOISE, self.model.nv),
        )


class SlimHumanoidNextVelocityEnv(SlimHumanoidEnv):
    """SlimHumanoid paid the root x velocity after the step (this repository's reading before 2026-12-23)."""

    spec_data = SPEC_NEXT_VELOCITY
