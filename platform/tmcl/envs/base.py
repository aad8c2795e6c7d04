"""What every randomized environment shares: the parameter set it draws from, and the draw at reset."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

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
        t = [torch.as_tensor(np.asarray(x, dtype=np.float64)) for x in (obs, act, next_obs)]
        return float(self.spec_data.reward(*t))

    def _terminated(self, obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray) -> bool:
        if self.spec_data.termination is None:
            return False
        t = [torch.as_tensor(np.asarray(x, dtype=np.float64)) for x in (obs, act, next_obs)]
        return bool(self.spec_data.termination(*t))
