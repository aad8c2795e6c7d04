"""Model-predictive control with CEM, TS-inf particles and adaptive head selection (docs/paper-and-code.md §5).

- :class:`PlanConfig`: the planner's knobs (``plan.*``).
- :func:`cem`: the optimizer core, any score over candidates [B, M, T, A] -> [B, M].
- :class:`Planner`: CEM over TS-inf rollouts of a :class:`~tmcl.models.interface.DynamicsModel`.
- :func:`select_heads`: eq. 3, each member's most accurate head over the recent real transitions.
- :class:`MPCAgent`: per-environment history and warm start; ``act``, ``observe``, ``reset``.
"""

from .agent import MPCAgent
from .cem import cem
from .config import PlanConfig
from .noise import Noise, truncated_normal_
from .rollout import Planner, ProtocolStep, Rollout, native_bfloat16
from .selection import select_heads

__all__ = [
    "MPCAgent",
    "Noise",
    "PlanConfig",
    "Planner",
    "ProtocolStep",
    "Rollout",
    "cem",
    "native_bfloat16",
    "select_heads",
    "truncated_normal_",
]
