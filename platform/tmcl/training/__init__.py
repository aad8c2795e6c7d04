"""Fitting the dynamics model: the trajectory-wise oracle loss (paper eq. 2) and its trainer."""

from .config import TrainConfig
from .metrics import assignment_counts, normalized_mutual_info, purity
from .oracle import all_heads_loss, gaussian_nll, head_usage, oracle_loss, segment_heads
from .trainer import Assignment, Trainer

__all__ = [
    "Assignment",
    "TrainConfig",
    "Trainer",
    "all_heads_loss",
    "assignment_counts",
    "gaussian_nll",
    "head_usage",
    "normalized_mutual_info",
    "oracle_loss",
    "purity",
    "segment_heads",
]
