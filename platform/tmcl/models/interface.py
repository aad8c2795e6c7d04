"""The prediction interface the planner relies on (docs/paper-and-code.md §3, §5).

Shapes: E ensemble members, H heads, N rows, B environments, K history steps, C context features.
Observations are raw (environment units); actions are the agent's, in [-1, 1]^act_dim.
"""

from __future__ import annotations

from typing import Protocol

import torch


class DynamicsModel(Protocol):
    ensemble_size: int  # E
    num_heads: int  # H
    context_len: int  # K; 0 when the model takes no context

    def encode_context(
        self, hist_delta: torch.Tensor, hist_act: torch.Tensor, hist_mask: torch.Tensor
    ) -> torch.Tensor | None:
        """The context g(tau) of each member from the last K transitions.

        hist_delta [B, K, obs_dim] raw s_{t+1} - s_t, hist_act [B, K, act_dim], hist_mask [B, K] (1 where a
        transition exists; the model zero-fills the rest after normalizing) -> [E, B, C], or None when the
        model has no context. Oldest first: index K - 1 is the newest transition (t - 1), as
        ``TrajectoryStore.history`` lays it out for training.
        """
        ...

    def predict(
        self,
        obs: torch.Tensor,
        act: torch.Tensor,
        context: torch.Tensor | None,
        heads: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Gaussian next-observation predictions in raw units.

        obs [E, N, obs_dim], act [E, N, act_dim], context [E, N, C] or None.
        heads None -> (mean, var) each [E, H, N, obs_dim];
        heads [E, N] long (one head per row) -> (mean, var) each [E, N, obs_dim].
        """
        ...
