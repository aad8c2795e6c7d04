"""HalfCheetah with a randomized mass scale (docs/paper-and-code.md §2; gymnasium's half_cheetah.xml, frame_skip 5)."""

from __future__ import annotations

import re

import mujoco
import numpy as np
import torch

from .base import RandomizedMujocoEnv, StepVelocity
from .spec import EnvSpec, ModelTransforms

DT, CTRL_COST, RESET_STD = 0.05, 0.1, 0.001


def reward(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Forward velocity over the step, next_obs[..., 0] = (x' - x) / dt, minus 0.1 |a|^2."""
    return next_obs[..., 0] - CTRL_COST * (act.clamp(-1.0, 1.0) ** 2).sum(-1)


SPEC = EnvSpec(
    slug="halfcheetah",
    gym_id="tmcl/HalfCheetah-v0",
    title="HalfCheetah",
    obs_dim=18,
    act_dim=6,
    episode_len=1000,
    param_name="mass scale",
    train_params=(0.25, 0.5, 1.5, 2.5),
    test_groups=((0.1, 0.15), (2.75, 3.0)),
    reward=reward,
    termination=None,
    # the step velocity is a function of the step, not the state: predicted as is, never an input;
    # obs[2] is rooty, given to the model as (sin, cos)
    transforms=ModelTransforms(obs_dim=18, not_input=(0,), absolute=(0,), angles=(2,)),
)


class HalfCheetahEnv(StepVelocity, RandomizedMujocoEnv):
    """obs = [(x - x_prev) / dt, qpos[1:] (8), qvel (9)]; the first entry is 0 at reset."""

    spec_data = SPEC
    xml_file = "half_cheetah.xml"
    frame_skip = 5
    step_dt = DT
    camera_config = {"distance": 4.0}

    def _initialize_simulation(self):
        # half_cheetah.xml sets its total mass with the compiler attribute settotalmass, which MuJoCo
        # deprecates with a warning written to MUJOCO_LOG.TXT. Scaling the compiled model instead, as the
        # warning says, gives the same model to the bit (masses, inertias and derived constants).
        with open(self.fullpath) as f:
            xml = f.read()
        found = re.search(r'\s+settotalmass="([^"]*)"', xml)
        model = mujoco.MjModel.from_xml_string(xml[: found.start()] + xml[found.end() :])
        mujoco.mj_setTotalmass(model, float(found.group(1)))
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        data = mujoco.MjData(model)
        mujoco.mj_setConst(model, data)
        return model, data

    def observe_states(self, qpos, qvel, prev_qpos):
        return np.concatenate([(qpos[..., :1] - prev_qpos[..., :1]) / self.dt, qpos[..., 1:], qvel], axis=-1)

    def _reset_noise(self):
        rng = self.np_random
        return (
            self.init_qpos + RESET_STD * rng.standard_normal(self.model.nq),
            self.init_qvel + RESET_STD * rng.standard_normal(self.model.nv),
        )
