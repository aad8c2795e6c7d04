"""Z-score normalization with dataset statistics kept as buffers (they save and load with the model)."""

from __future__ import annotations

import torch
from torch import nn


class Normalizer(nn.Module):
    """``(x - mean) / std`` over the last dimension; ``std`` is floored at ``eps``.

    Refit on the whole dataset at every model fit (docs/paper-and-code.md §1, [C]). Before the first fit it is the
    identity (mean 0, std 1).
    """

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, x: torch.Tensor) -> None:
        """x [N, dim]: set the statistics (population std) from the rows of x."""
        if x.ndim != 2 or x.shape[1] != self.mean.shape[0]:
            raise ValueError(f"Normalizer.fit expects [N, {self.mean.shape[0]}], got {list(x.shape)}")
        if x.shape[0] == 0:
            raise ValueError("Normalizer.fit got no rows")
        # one pass over the dataset per fit, not the hot path: accumulate in float64 for accuracy
        x64 = x.detach().to(torch.float64)
        self.mean.copy_(x64.mean(0))
        self.std.copy_(x64.std(0, correction=0).clamp_min(self.eps))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[..., dim] -> [..., dim] normalized."""
        return (x - self.mean) / self.std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Inverse of ``forward``: [..., dim] normalized -> raw."""
        return x * self.std + self.mean
