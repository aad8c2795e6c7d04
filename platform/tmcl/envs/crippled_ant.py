"""CrippledAnt: which of the four legs is crippled (docs/paper-and-code.md §2; gymnasium's ant.xml, frame_skip 5).

gymnasium's ant.xml is the rllab-style ant of [C]: RK4, timestep 0.01, gear 150, ctrl ±1, actuators
[hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3].
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import torch

from .base import RandomizedMujocoEnv
from .spec import EnvSpec, ModelTransforms

DT, SURVIVE_BONUS, RESET_QPOS_NOISE, RESET_QVEL_STD = 0.05, 0.05, 0.1, 0.1
# crippled leg -> its two actuators, whose commands are multiplied by 0 ([C]: no geometry change)
LEG_ACTUATORS = {0: (2, 3), 1: (4, 5), 2: (6, 7), 3: (0, 1)}
# crippled leg -> its upper and lower geoms (the bodies of those actuators' hip and ankle joints), which
# learning_to_adapt's ant (envs/ant_env.py, reset_task) also shrinks
LEG_GEOMS = {0: ("left_leg_geom", "left_ankle_geom"), 1: ("right_leg_geom", "right_ankle_geom"),
             2: ("back_leg_geom", "third_ankle_geom"), 3: ("rightback_leg_geom", "fourth_ankle_geom")}
TORSO_X = 38  # obs index of the torso's x position


def reward(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Torso x velocity over the step + 0.05; no control cost ([C], although [P] mentions one)."""
    return (next_obs[..., TORSO_X] - obs[..., TORSO_X]) / DT + SURVIVE_BONUS


SPEC = EnvSpec(
    slug="crippled_ant",
    gym_id="tmcl/CrippledAnt-v0",
    title="CrippledAnt",
    obs_dim=41,
    act_dim=8,
    episode_len=1000,
    param_name="crippled leg",
    train_params=(0.0, 1.0, 2.0),
    test_groups=((3.0,),),
    reward=reward,
    termination=None,
    transforms=ModelTransforms(obs_dim=41),
)


# learning_to_adapt's reading (a variant: `--env crippled_ant_geoms`), which the paper cites for this env
SPEC_GEOMS = dataclasses.replace(SPEC, slug="crippled_ant_geoms", gym_id="tmcl/CrippledAntGeoms-v0",
                                 title="CrippledAnt (crippled leg shrunk)")


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices, row-major [..., 9], of quaternions (w, x, y, z) [..., 4], normalized first as
    MuJoCo's kinematics does."""
    w, x, y, z = np.moveaxis(quat / np.linalg.norm(quat, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1)


class CrippledAntEnv(RandomizedMujocoEnv):
    """obs = [qpos (15), qvel (14), torso rotation matrix (9), torso position (3)]."""

    spec_data = SPEC
    xml_file = "ant.xml"
    frame_skip = 5
    step_dt = DT
    camera_config = {"distance": 4.0}

    def _check_params(self) -> None:
        bad = [p for p in self.params if p not in LEG_ACTUATORS]
        if bad:
            raise ValueError(f"params contains {bad}: a crippled leg is one of {sorted(LEG_ACTUATORS)}")

    def _apply_param(self) -> None:
        self._crippled = list(LEG_ACTUATORS[int(self.param)])

    def _ctrl(self, act: np.ndarray) -> np.ndarray:
        ctrl = super()._ctrl(act)
        ctrl[..., self._crippled] = 0.0
        return ctrl

    def _step_mujoco_simulation(self, ctrl, n_frames):
        super()._step_mujoco_simulation(ctrl, n_frames)
        # mj_step leaves xpos and xmat at the start of its last substep: bring them to the new qpos (the
        # rendered frame reads them)
        mujoco.mj_kinematics(self.model, self.data)

    def observe_states(self, qpos, qvel, prev_qpos):
        # the torso is the free-jointed root: its position is qpos[0:3] and its rotation the unit
        # quaternion qpos[3:7] (equal to MuJoCo's xpos / xmat to 1e-14, tested)
        return np.concatenate([qpos, qvel, quat_to_mat(qpos[..., 3:7]), qpos[..., :3]], axis=-1)

    def _reset_noise(self):
        rng = self.np_random
        return (
            self.init_qpos + rng.uniform(-RESET_QPOS_NOISE, RESET_QPOS_NOISE, self.model.nq),
            self.init_qvel + RESET_QVEL_STD * rng.standard_normal(self.model.nv),
        )


class CrippledAntGeomsEnv(CrippledAntEnv):
    """CrippledAnt as learning_to_adapt cripples a leg (envs/ant_env.py, ``reset_task``): its actuators off,
    and its two geoms at half their radius and half-length, the lower one moved to the upper one's centre
    (so the leg no longer reaches the floor as it did). Masses and inertias stay as compiled, as there."""

    spec_data = SPEC_GEOMS

    def _apply_param(self) -> None:
        super()._apply_param()
        if not hasattr(self, "_geom_size"):  # the compiled geometry, restored before each leg's change
            self._geom_size, self._geom_pos = self.model.geom_size.copy(), self.model.geom_pos.copy()
        size, pos = self._geom_size.copy(), self._geom_pos.copy()
        upper, lower = (self.model.geom(name).id for name in LEG_GEOMS[int(self.param)])
        size[[upper, lower], :2] /= 2
        pos[lower] = pos[upper]
        self.model.geom_size[:], self.model.geom_pos[:] = size, pos
