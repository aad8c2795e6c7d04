"""The six randomized environments (docs/paper-and-code.md §2) and their specs.

``import tmcl`` registers the gymnasium ids (``tmcl/Pendulum-v0`` ...), each taking ``split``,
``test_group`` and ``params``. ``spec(slug)`` returns the immutable :class:`EnvSpec`.
"""

from __future__ import annotations

import gymnasium as gym

from . import cartpole_swingup, crippled_ant, halfcheetah, hopper, pendulum, slim_humanoid
from .base import resolve_params
from .spec import EnvSpec, ModelTransforms

# slug -> (module with SPEC, env class name); order is the paper's
_ENVS = {
    "cartpole_swingup": (cartpole_swingup, "CartPoleSwingUpEnv"),
    "pendulum": (pendulum, "PendulumEnv"),
    "hopper": (hopper, "HopperEnv"),
    "slim_humanoid": (slim_humanoid, "SlimHumanoidEnv"),
    "halfcheetah": (halfcheetah, "HalfCheetahEnv"),
    "crippled_ant": (crippled_ant, "CrippledAntEnv"),
}

SPECS: dict[str, EnvSpec] = {slug: mod.SPEC for slug, (mod, _) in _ENVS.items()}


def spec(name: str) -> EnvSpec:
    """The spec of an env by slug (``pendulum``, ``halfcheetah`` ...)."""
    try:
        return SPECS[name]
    except KeyError:
        raise ValueError(f"unknown env {name!r}: use one of {', '.join(SPECS)}") from None


def make(name: str, **kwargs) -> gym.Env:
    """``gym.make`` by slug, with the spec's episode length as the time limit."""
    return gym.make(spec(name).gym_id, **kwargs)


def _register() -> None:
    for slug, (mod, cls) in _ENVS.items():
        s = SPECS[slug]
        if s.gym_id not in gym.registry:
            gym.register(id=s.gym_id, entry_point=f"{mod.__name__}:{cls}", max_episode_steps=s.episode_len)


_register()

__all__ = ["EnvSpec", "ModelTransforms", "SPECS", "make", "resolve_params", "spec"]
