"""The cross-entropy method over action sequences (docs/paper-and-code.md §5), batched over environments.

The optimizer is independent of the model: ``score`` maps candidates [B, M, T, A] to returns [B, M]
(higher is better). Fixed shapes, no host synchronization: the only Python loop is over iterations.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from .config import PlanConfig
from .noise import Noise, truncated_normal_

Score = Callable[[torch.Tensor], torch.Tensor]


def cem(
    score: Score,
    init_mean: torch.Tensor,
    cfg: PlanConfig,
    noise: Noise,
    lower: float = -1.0,
    upper: float = 1.0,
) -> torch.Tensor:
    """Maximize ``score`` over action sequences in [lower, upper]; returns the final mean [B, T, A].

    init_mean [B, T, A]. Each iteration samples ``cfg.candidates`` sequences from a normal truncated at
    +-2 sigma, its variance capped by the distance to the bounds (var <= (dist / 2)^2, as PETS), so every
    sample lies inside the bounds; then mean and variance move to the elites' statistics with smoothing
    ``alpha``. Non-finite returns never become elites; an environment with no finite return keeps its
    sampler unchanged for that iteration.
    """
    b, t, a = init_mean.shape
    mean = init_mean.clone()
    var = torch.full_like(mean, cfg.init_var)
    z = torch.empty(b, cfg.candidates, t, a, dtype=mean.dtype, device=mean.device)
    elite_idx = torch.empty(b, cfg.elites, t, a, dtype=torch.long, device=mean.device)
    for _ in range(cfg.iterations):
        cap = torch.minimum(mean - lower, upper - mean).mul_(0.5).square_()
        std = torch.minimum(var, cap).sqrt_()
        truncated_normal_(z, noise, env_dim=0)
        cand = torch.addcmul(mean.unsqueeze(1), std.unsqueeze(1), z)  # [B, M, T, A]
        returns = score(cand)
        returns = torch.where(torch.isfinite(returns), returns, float("-inf"))
        top, idx = torch.topk(returns, cfg.elites, dim=1)  # [B, K]
        elite = torch.gather(cand, 1, elite_idx.copy_(idx[:, :, None, None].expand_as(elite_idx)))
        w = torch.isfinite(top).to(mean.dtype)[:, :, None, None]  # -inf among the top k: not an elite
        count = w.sum(1)  # [B, 1, 1]
        e_mean = (w * elite).sum(1) / count.clamp(min=1.0)
        e_var = (w * (elite - e_mean.unsqueeze(1)).square()).sum(1) / count.clamp(min=1.0)
        ok = count > 0
        mean = torch.where(ok, cfg.alpha * mean + (1.0 - cfg.alpha) * e_mean, mean)
        var = torch.where(ok, cfg.alpha * var + (1.0 - cfg.alpha) * e_var, var)
    return mean


def random_shooting(
    score: Score,
    init_mean: torch.Tensor,
    cfg: PlanConfig,
    noise: Noise,
    lower: float = -1.0,
    upper: float = 1.0,
) -> torch.Tensor:
    """The best of ``cfg.candidates`` sequences drawn uniformly in [lower, upper] ([L]'s default planner;
    ``plan.optimizer=random_shooting``): [B, T, A]. ``init_mean`` gives only the shape (no warm start)."""
    b, t, a = init_mean.shape
    cand = noise.uniform_(torch.empty(b, cfg.candidates, t, a, dtype=init_mean.dtype, device=init_mean.device),
                          env_dim=0)
    cand.mul_(upper - lower).add_(lower)
    returns = score(cand)
    returns = torch.where(torch.isfinite(returns), returns, float("-inf"))
    best = returns.argmax(1)
    return cand[torch.arange(b, device=cand.device), best]
