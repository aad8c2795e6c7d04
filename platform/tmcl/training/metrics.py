"""The assignment table (true parameter x head, paper Fig. 4-5) and two clustering scores of it."""

from __future__ import annotations

import torch


def assignment_counts(
    param: torch.Tensor, heads: torch.Tensor, num_heads: int
) -> tuple[torch.Tensor, tuple[float, ...]]:
    """Count windows per (true parameter, head) for every member.

    param [W] (the true parameter of each window's episode), heads [E, W] long ->
    (counts [E, P, H] float, the P distinct parameters in increasing order).
    """
    values, which = torch.unique(param, sorted=True, return_inverse=True)
    P, E = len(values), heads.shape[0]
    flat = (torch.arange(E, device=heads.device).unsqueeze(1) * P + which.unsqueeze(0)) * num_heads + heads
    counts = torch.bincount(flat.reshape(-1), minlength=E * P * num_heads).view(E, P, num_heads)
    return counts.to(torch.float64), tuple(float(v) for v in values.tolist())


def normalized_mutual_info(counts: torch.Tensor) -> float:
    """NMI between the row label (parameter) and the column label (head) of a contingency table
    [P, H], normalized by the arithmetic mean of the two entropies (scikit-learn's default).
    Two single-cluster labelings score 1; a single-cluster labeling against a varied one scores 0."""
    c = counts.to(torch.float64)
    n = c.sum()
    if n <= 0:
        raise ValueError("normalized_mutual_info needs a table with at least one count")
    p = c / n
    pr, pc = p.sum(1), p.sum(0)

    def entropy(q: torch.Tensor) -> float:
        q = q[q > 0]
        return float(-(q * q.log()).sum())

    h_r, h_c = entropy(pr), entropy(pc)
    if h_r == 0.0 and h_c == 0.0:
        return 1.0
    nz = p > 0
    mi = float((p[nz] * (p[nz] / (pr.unsqueeze(1) * pc.unsqueeze(0))[nz]).log()).sum())
    return max(0.0, min(1.0, mi / ((h_r + h_c) / 2.0)))


def purity(counts: torch.Tensor) -> float:
    """Clustering purity of a table [P, H]: heads are clusters, parameters classes;
    sum over heads of the largest parameter count, over the total. 1 when no head mixes parameters."""
    c = counts.to(torch.float64)
    n = float(c.sum())
    if n <= 0:
        raise ValueError("purity needs a table with at least one count")
    return float(c.max(0).values.sum()) / n
