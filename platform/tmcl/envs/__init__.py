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
# variants of the paper's envs that another reading of the sources gives (same physics and parameters):
# slug -> (spec, module, env class name, what differs). They run like any env (`--env SLUG`); SPECS stays
# the paper's six
_VARIANTS = {
    "cartpole_swingup_v1": (
        cartpole_swingup.SPEC_V1, cartpole_swingup, "CartPoleSwingUpV1Env",
        "cartpole_swingup with reward (1 + cos theta') / 2 (gym-cartpole-swingup's CartPoleSwingUp-v1, from "
        "its 0.0.5 of 2020-05-01 on); the default cartpole_swingup pays cos theta' (its -v0). Both end when "
        "|x| > 2.4: with cos theta', leaving the track while hanging avoids negative reward",
    ),
    "hopper_clipped_velocity": (
        hopper.SPEC_CLIPPED_VELOCITY, hopper, "HopperClippedVelocityEnv",
        "hopper observed as [qpos[1:], clip(qvel)] (11 entries) and paid the clipped root x velocity after the "
        "step; the default pays the displacement over the step, (x' - x) / dt, as the released code's env "
        "does (hopper_env.py), and observes it as its first entry",
    ),
    "slim_humanoid_next_velocity": (
        slim_humanoid.SPEC_NEXT_VELOCITY, slim_humanoid, "SlimHumanoidNextVelocityEnv",
        "slim_humanoid paid the root x velocity after the step; the default pays the velocity before it, as "
        "the released code's env does (slim_humanoid_env.py: old_obs[22])",
    ),
    "crippled_ant_geoms": (
        crippled_ant.SPEC_GEOMS, crippled_ant, "CrippledAntGeomsEnv",
        "crippled_ant with learning_to_adapt's crippling (the paper cites it): the leg's actuators off and its "
        "two geoms halved in radius and length; the default, as the released code, only turns the actuators off",
    ),
}
VARIANTS: dict[str, EnvSpec] = {slug: v[0] for slug, v in _VARIANTS.items()}
VARIANT_NOTES: dict[str, str] = {slug: v[3] for slug, v in _VARIANTS.items()}


def spec(name: str) -> EnvSpec:
    """The spec of an env by slug (``pendulum``, ``halfcheetah`` ..., or a variant in ``VARIANTS``)."""
    try:
        return SPECS[name] if name in SPECS else VARIANTS[name]
    except KeyError:
        raise ValueError(f"unknown env {name!r}: use one of {', '.join([*SPECS, *VARIANTS])}") from None


def make(name: str, **kwargs) -> gym.Env:
    """``gym.make`` by slug, with the spec's episode length as the time limit."""
    return gym.make(spec(name).gym_id, **kwargs)


def _register() -> None:
    entries = [(SPECS[slug], mod, cls) for slug, (mod, cls) in _ENVS.items()] + [v[:3] for v in _VARIANTS.values()]
    for s, mod, cls in entries:
        if s.gym_id not in gym.registry:
            gym.register(id=s.gym_id, entry_point=f"{mod.__name__}:{cls}", max_episode_steps=s.episode_len)


_register()

__all__ = ["EnvSpec", "ModelTransforms", "SPECS", "VARIANTS", "VARIANT_NOTES", "make", "resolve_params", "spec"]
