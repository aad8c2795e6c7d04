"""The environment's own physics as a :class:`~tmcl.models.interface.DynamicsModel`: the reference
planner's exact model (MPC with the true dynamics), and the zero of the model-error diagnostics."""

from __future__ import annotations

import torch

from ..envs.spec import EnvSpec


class TrueDynamics:
    """One member, one head, no context, zero variance; environment b has parameter ``params[b]``.

    ``predict`` takes rows ordered environment-major (B equal blocks of rows, as the planner and the
    model-error rollouts lay them out) and steps each with its environment's parameter.
    """

    ensemble_size, num_heads, context_len = 1, 1, 0

    def __init__(self, spec: EnvSpec, params, device: torch.device | str = "cpu"):
        if spec.true_dynamics is None:
            raise ValueError(f"{spec.slug} has no true dynamics in torch (only Pendulum and CartPoleSwingUp do)")
        self.spec = spec
        self.params = torch.as_tensor(params, dtype=torch.float32, device=device).reshape(-1)

    def parameters(self):
        return iter(())

    def encode_context(self, hist_delta, hist_act, hist_mask):
        return None

    def predict(self, obs, act, context, heads=None):
        e, n, d = obs.shape
        b = len(self.params)
        if n % b:
            raise ValueError(f"{n} rows do not split into the {b} environments' blocks")
        param = self.params.repeat_interleave(n // b)[None].expand(e, n)
        mean = self.spec.true_dynamics(obs, act, param)
        if heads is None:
            mean = mean[:, None]
        return mean, torch.zeros_like(mean)
