"""What every randomized environment shares: the parameter set it draws from, and the draw at reset.

``RandomizedMujocoEnv`` adds what the four MuJoCo environments share: the action mapping, the mass
scale, the reset and the step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from gymnasium.envs.mujoco import MujocoEnv
from gymnasium.spaces import Box

from .spec import EnvSpec


def resolve_params(
    spec: EnvSpec, split: str = "train", test_group: int | None = None, params: Sequence[float] | None = None
) -> tuple[float, ...]:
    """The set of physical parameters an env draws from; ``params`` overrides the split."""
    if params is None:
        return spec.params_for(split, test_group)
    spec.params_for(split, test_group)  # still validate the other arguments
    try:
        values = tuple(float(p) for p in params)
    except TypeError as e:
        raise ValueError(f"params={params!r} must be a sequence of numbers or None") from e
    if not values:
        raise ValueError("params=() is empty: give at least one value, or None to use the split's set")
    bad = [p for p in values if not math.isfinite(p)]
    if bad:
        raise ValueError(f"params contains non-finite values {bad}")
    return values


def canvas(size: int):
    """A white square image and its drawing context, for the classic envs' ``rgb_array`` frames."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (size, size), (255, 255, 255))
    return img, ImageDraw.Draw(img)


class RandomizedParam:
    """Mixin for a gymnasium env whose physical parameter is re-drawn at every reset.

    Subclasses call ``_init_params`` in ``__init__`` and ``_draw_param`` in ``reset`` (after
    ``super().reset(seed=...)`` has seeded ``self.np_random``), then apply ``self.param``.
    """

    spec_data: EnvSpec  # set by each subclass
    param: float

    def _init_params(self, split: str, test_group: int | None, params: Sequence[float] | None) -> None:
        self.params = resolve_params(self.spec_data, split, test_group, params)
        self.split = split
        self.test_group = test_group
        self.param = self.params[0]

    def _draw_param(self) -> float:
        self.param = float(self.params[int(self.np_random.integers(len(self.params)))])
        return self.param

    def _reward(self, obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray) -> float:
        """The spec's reward on one transition: the one source of truth for rewards."""
        t = [torch.from_numpy(np.asarray(x, dtype=np.float64)) for x in (obs, act, next_obs)]
        return float(self.spec_data.reward(*t))

    def _terminated(self, obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray) -> bool:
        if self.spec_data.termination is None:
            return False
        t = [torch.from_numpy(np.asarray(x, dtype=np.float64)) for x in (obs, act, next_obs)]
        return bool(self.spec_data.termination(*t))


class RandomizedMujocoEnv(RandomizedParam, MujocoEnv):
    """A gymnasium MuJoCo env whose parameter is re-drawn and applied at every reset (docs/paper-and-code.md §2).

    The agent's action in [-1, 1]^nu is clipped and mapped linearly to the actuators' ctrlrange; a step
    runs ``frame_skip`` simulator steps and its reward is the spec's. The default parameter is a mass
    scale: ``model.body_mass = original body_mass * param`` (inertia untouched, as in [C]). Subclasses set
    ``xml_file``, ``frame_skip`` and ``step_dt`` (docs/paper-and-code.md's dt, checked against the model) and implement
    ``_obs`` and ``_reset_noise``; they override ``_apply_param`` (and ``_check_params``) for another kind
    of parameter.
    """

    metadata = {"render_modes": ["rgb_array"]}
    xml_file: str
    frame_skip: int
    step_dt: float
    camera_config: dict | None = None

    def __init__(self, split="train", test_group=None, params=None, render_mode=None, width=480, height=480):
        self._init_params(split, test_group, params)
        self._check_params()
        self.metadata = {**type(self).metadata, "render_fps": round(1.0 / self.step_dt)}
        obs_space = Box(-np.inf, np.inf, (self.spec_data.obs_dim,), dtype=np.float64)
        MujocoEnv.__init__(
            self,
            self.xml_file,
            self.frame_skip,
            obs_space,
            render_mode=render_mode,
            width=width,
            height=height,
            default_camera_config=self.camera_config,
        )
        if not math.isclose(self.dt, self.step_dt):
            raise RuntimeError(
                f"{self.xml_file} with frame_skip {self.frame_skip} gives dt {self.dt}, not {self.step_dt}"
            )
        low, high = self.model.actuator_ctrlrange.T
        self._ctrl_mid, self._ctrl_half = (high + low) / 2, (high - low) / 2
        self._body_mass = self.model.body_mass.copy()
        self._apply_param()

    def _set_action_space(self) -> Box:
        self.action_space = Box(-1.0, 1.0, (self.model.nu,), dtype=np.float32)
        return self.action_space

    def _check_params(self) -> None:
        bad = [p for p in self.params if p <= 0]
        if bad:
            raise ValueError(f"params contains {bad}: a {self.spec_data.param_name} must be > 0")

    def _apply_param(self) -> None:
        self.model.body_mass[:] = self._body_mass * self.param

    def _ctrl(self, act: np.ndarray) -> np.ndarray:
        """Actuator commands for actions in [-1, 1]^nu, batched over any leading dimensions."""
        return self._ctrl_mid + self._ctrl_half * act

    def _obs(self) -> np.ndarray:
        return self.observe_states(self.data.qpos, self.data.qvel, self._prev_qpos())

    def _prev_qpos(self) -> np.ndarray:
        """qpos at the start of the last step (only HalfCheetah's observation reads it)."""
        return self.data.qpos

    def observe_states(self, qpos: np.ndarray, qvel: np.ndarray, prev_qpos: np.ndarray) -> np.ndarray:
        """The observation of physics states, batched over any leading dimensions: qpos [..., nq], qvel
        [..., nv], and ``prev_qpos`` [..., nq], qpos one step (``frame_skip`` substeps) earlier -> [...,
        obs_dim]. The env's own observation is this function of its state; the exact-simulator planner
        (:mod:`tmcl.planning.simulator`) applies it to rolled-out states."""
        raise NotImplementedError

    def physics_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The full physics state (MuJoCo's ``mjSTATE_FULLPHYSICS``: time, qpos, qvel, act, ...) and the
        solver's warm start ``qacc_warmstart``: what a rollout needs to continue this episode exactly."""
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, state, spec)
        return state, self.data.qacc_warmstart.copy()

    def _reset_noise(self) -> tuple[np.ndarray, np.ndarray]:
        """(qpos, qvel) to reset to, drawn with ``self.np_random`` around ``init_qpos``, ``init_qvel``."""
        raise NotImplementedError

    def reset_model(self) -> np.ndarray:
        self._draw_param()
        self._apply_param()
        self.set_state(*self._reset_noise())
        return self._obs()

    def _get_reset_info(self) -> dict:
        return {"param": self.param}

    def step(self, action):
        act = np.clip(np.asarray(action, dtype=np.float64).reshape(self.model.nu), -1.0, 1.0)
        obs = self._obs()
        self.do_simulation(self._ctrl(act), self.frame_skip)
        next_obs = self._obs()
        terminated = self._terminated(obs, act, next_obs)
        return next_obs, self._reward(obs, act, next_obs), terminated, False, {"param": self.param}


class StepVelocity:
    """Mixin for a MuJoCo env whose observation starts with the forward velocity over the last step,
    (x - x_prev) / dt from the root's x position qpos[0] (0 at reset): what the released code's rewards pay
    where they difference positions (HalfCheetah, Hopper). The env's ``observe_states`` reads it from
    ``prev_qpos``, qpos one step earlier; its spec predicts the entry as it is and never takes it as input."""

    def set_state(self, qpos, qvel):
        super().set_state(qpos, qvel)
        self._x_prev = float(self.data.qpos[0])

    def do_simulation(self, ctrl, n_frames):
        self._x_prev = float(self.data.qpos[0])
        super().do_simulation(ctrl, n_frames)

    def _prev_qpos(self) -> np.ndarray:
        prev = self.data.qpos.copy()
        prev[0] = self._x_prev
        return prev
