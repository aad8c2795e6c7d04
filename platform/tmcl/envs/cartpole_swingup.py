"""CartPoleSwingUp with randomized cart and pole mass (docs/paper-and-code.md §2; gym-cartpole-swingup physics).

The package (gym-cartpole-swingup 0.1.4) registers two rewards over the same physics, 500-step episodes:
``CartPoleSwingUp-v0`` pays cos theta' (-1 hanging down, 1 upright) and ``-v1`` (1 + cos theta') / 2 (0 to
1). The paper does not say which it used. v0's is the only one the package had until 0.0.5 (2020-05-01,
five weeks before the paper's submission), and the one its README's example names: ``cartpole_swingup``
(the default) takes it. ``cartpole_swingup_v1`` is the same env with v1's. Both end the episode when the
cart leaves the track (|x| > 2.4), and that interacts with the reward: under v1 every step pays >= 0, so
leaving early only loses reward; under v0 a step with the pole below the horizontal pays < 0, so leaving
the track early while hanging *avoids* negative reward, and a planner may learn to do just that.
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import torch

from .base import RandomizedParam, canvas
from .spec import EnvSpec, ModelTransforms

DT, G, FRICTION, POLE_LEN, FORCE_MAG, X_LIMIT = 0.01, 9.82, 0.1, 0.6, 10.0, 2.4


def reward(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """cos theta': 1 upright, -1 hanging down (the package's CartPoleSwingUp-v0)."""
    return next_obs[..., 2]


def reward_v1(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """(1 + cos theta') / 2: 1 upright, 0 hanging down (the package's CartPoleSwingUp-v1)."""
    return (1.0 + next_obs[..., 2]) / 2.0


def termination(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """The cart left the track: |x'| > 2.4."""
    return next_obs[..., 0].abs() > X_LIMIT


def dynamics(obs: torch.Tensor, act: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
    """The true next observation (``CartPoleSwingUpEnv.step`` in torch, batched): obs [..., 5], act [..., 1],
    cart and pole mass [...] -> [..., 5]."""
    x, x_dot, c, s, th_dot = obs.unbind(-1)
    th = torch.atan2(s, c)
    m_p = m_c = mass
    total, length, force = m_c + m_p, POLE_LEN, FORCE_MAG * act[..., 0].clamp(-1.0, 1.0)
    x_acc = (-2 * m_p * length * th_dot**2 * s + 3 * m_p * G * s * c + 4 * force - 4 * FRICTION * x_dot) / (
        4 * total - 3 * m_p * c**2
    )
    th_acc = (
        -3 * m_p * length * th_dot**2 * s * c + 6 * total * G * s + 6 * (force - FRICTION * x_dot) * c
    ) / (4 * length * total - 3 * m_p * length * c**2)
    th_new = th + DT * th_dot
    return torch.stack(
        [x + DT * x_dot, x_dot + DT * x_acc, torch.cos(th_new), torch.sin(th_new), th_dot + DT * th_acc], -1
    )


SPEC = EnvSpec(
    slug="cartpole_swingup",
    gym_id="tmcl/CartPoleSwingUp-v0",
    title="CartPoleSwingUp",
    obs_dim=5,
    act_dim=1,
    episode_len=500,
    param_name="cart and pole mass (kg)",
    train_params=(0.25, 0.5, 1.5, 2.5),
    test_groups=((0.1, 0.15), (2.75, 3.0)),
    reward=reward,
    termination=termination,
    transforms=ModelTransforms(obs_dim=5),
    true_dynamics=dynamics,
    frame_size_keys=("size",),
)
# the same env with the package's v1 reward (a variant: `tmcl train --env cartpole_swingup_v1`)
SPEC_V1 = dataclasses.replace(SPEC, slug="cartpole_swingup_v1", gym_id="tmcl/CartPoleSwingUpV1-v0",
                              title="CartPoleSwingUp ((1 + cos) / 2 reward)", reward=reward_v1)


class CartPoleSwingUpEnv(RandomizedParam, gym.Env):
    """obs = [x, x_dot, cos theta, sin theta, theta_dot] (theta = 0 upright); force = 10 a."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / DT)}
    spec_data = SPEC

    def __init__(self, split="train", test_group=None, params=None, render_mode=None, size=200):
        self._init_params(split, test_group, params)
        self.render_mode, self.size = render_mode, size
        high = np.full(5, np.inf)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self._state = np.zeros(4)

    def _obs(self) -> np.ndarray:
        x, x_dot, th, th_dot = self._state
        return np.array([x, x_dot, math.cos(th), math.sin(th), th_dot])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._draw_param()
        self._state = self.np_random.normal(loc=[0.0, 0.0, math.pi, 0.0], scale=0.2)
        return self._obs(), {"param": self.param}

    def step(self, action):
        act = np.clip(np.asarray(action, dtype=np.float64).reshape(1), -1.0, 1.0)
        obs = self._obs()
        x, x_dot, th, th_dot = self._state
        m_p = m_c = self.param
        total, length, force = m_c + m_p, POLE_LEN, FORCE_MAG * act[0]
        s, c = math.sin(th), math.cos(th)
        x_acc = (
            -2 * m_p * length * th_dot**2 * s + 3 * m_p * G * s * c + 4 * force - 4 * FRICTION * x_dot
        ) / (4 * total - 3 * m_p * c**2)
        th_acc = (
            -3 * m_p * length * th_dot**2 * s * c + 6 * total * G * s + 6 * (force - FRICTION * x_dot) * c
        ) / (4 * length * total - 3 * m_p * length * c**2)
        # explicit Euler: positions move with the old velocities
        self._state = np.array([x + DT * x_dot, x_dot + DT * x_acc, th + DT * th_dot, th_dot + DT * th_acc])
        next_obs = self._obs()
        terminated = self._terminated(obs, act, next_obs)
        return next_obs, self._reward(obs, act, next_obs), terminated, False, {"param": self.param}

    def render(self):
        """An ``rgb_array`` frame: the track (|x| <= 2.4), the cart and the pole."""
        if self.render_mode != "rgb_array":
            return None
        img, draw = canvas(self.size)
        scale = self.size / (2 * X_LIMIT + 2 * POLE_LEN)
        x0, y0 = self.size / 2 + scale * self._state[0], self.size * 0.6
        draw.line([(self.size / 2 - scale * X_LIMIT, y0), (self.size / 2 + scale * X_LIMIT, y0)], fill=(0, 0, 0))
        w, h = scale * 0.4, scale * 0.2
        draw.rectangle([x0 - w / 2, y0 - h / 2, x0 + w / 2, y0 + h / 2], fill=(77, 77, 204))
        th = self._state[2]
        tip = (x0 + scale * POLE_LEN * math.sin(th), y0 - scale * POLE_LEN * math.cos(th))
        draw.line([(x0, y0), tip], fill=(204, 77, 77), width=max(2, self.size // 40))
        return np.asarray(img)


class CartPoleSwingUpV1Env(CartPoleSwingUpEnv):
    """CartPoleSwingUp with reward (1 + cos theta') / 2 (the package's CartPoleSwingUp-v1)."""

    spec_data = SPEC_V1
