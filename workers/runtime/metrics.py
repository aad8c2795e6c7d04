"""What a run logs, as numbers: the scores of a fit's assignment, the normalized return, the model errors'
metrics, the returns table (one place for the arithmetic behind the tracked metrics; their names:
``tmcl.metric_names``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from tmcl import metric_names as names
from tmcl.assignment import Assignment
from tmcl.planning.model_error import ErrorSums, scaled_errors

RATIO_FLOOR = 1e-9  # a maximum below this is rounding of 0: no assignment can score at all


def assignment_scores(a: Assignment) -> dict[str, float]:
    """NMI and purity of a fit's assignment table (``FitResult.assignment``; mean over members), the
    most any assignment of these windows to the heads could reach (``best_nmi``, ``best_purity``: with fewer
    heads than training parameters a perfect 1 is impossible), and the ratio of the two. With one head
    every window goes to it: the maximum is 0 (up to rounding, ~1e-16) and the ratio undefined (NaN, not
    1 = 1e-16 / 1e-16)."""
    import torch

    from tmcl.assignment import best_nmi, best_purity

    counts = a.counts.to(torch.float64)  # [E, P, H]
    out = {names.ASSIGNMENT_NMI: a.nmi, names.ASSIGNMENT_PURITY: a.purity}
    if counts.numel() and float(counts.sum()) > 0:
        out[names.ASSIGNMENT_NMI_MAX] = float(np.mean([best_nmi(c) for c in counts]))
        out[names.ASSIGNMENT_PURITY_MAX] = float(np.mean([best_purity(c) for c in counts]))
        for value, top, ratio in ((names.ASSIGNMENT_NMI, names.ASSIGNMENT_NMI_MAX, names.ASSIGNMENT_NMI_RATIO),
                                  (names.ASSIGNMENT_PURITY, names.ASSIGNMENT_PURITY_MAX, names.ASSIGNMENT_PURITY_RATIO)):
            defined = counts.shape[-1] > 1 and out[top] > RATIO_FLOOR
            out[ratio] = out[value] / out[top] if defined else float("nan")
    return out


def head_selection(groups: list[dict[str, Any]], assignment: dict[str, Any]) -> tuple[pd.DataFrame, dict[str, float]]:
    """Which head planned on the unseen parameters, against the head the nearest training parameter's
    windows went to. ``groups``: per test group ``{"group": g, "params": [p], "counts": [[E][H]] per p}``
    (planning steps of each member with each head, summed over the group's episodes of that parameter);
    ``assignment``: the same iteration's fit's table as plain data (``Assignment.plain``: params, [E, P, H] tables).

    Returns the table (one row per group, test parameter, member and head: its steps and their
    fraction; the nearest training parameter; ``assigned``: 1 for the head that parameter's windows went
    to most in this member, and that share) and ``test/group<g>/selection_nearest``: the fraction of the
    group's (member, planning step) pairs that chose the nearest training parameter's head (and
    ``test/selection_nearest`` over every group's pairs). Head numbers
    mean different things in different members, so every comparison is within a member."""
    train = np.asarray(assignment["params"], dtype=float)
    table = np.asarray(assignment["table"], dtype=float)  # [E, P, H]
    rows, metrics, all_hits, all_steps = [], {}, 0.0, 0.0
    for grp in groups:
        g, hits, steps = grp["group"], 0.0, 0.0
        for p, counts in zip(grp["params"], grp["counts"], strict=True):
            counts = np.asarray(counts, dtype=float)  # [E, H]
            near = int(np.argmin(np.abs(train - p)))
            for e, member in enumerate(counts):
                assigned = int(np.argmax(table[e, near]))
                total = member.sum()
                hits, steps = hits + float(member[assigned]), steps + float(total)
                for h, n in enumerate(member):
                    rows.append({"group": g, "param": float(p), "member": e, "head": h, "steps": int(n),
                                 "fraction": float(n / total) if total else float("nan"),
                                 "nearest_train_param": float(train[near]), "assigned": int(h == assigned),
                                 "nearest_share": float(table[e, near, h])})
        metrics[names.group(g, names.SELECTION_NEAREST)] = hits / steps if steps else float("nan")
        all_hits, all_steps = all_hits + hits, all_steps + steps
    metrics[names.TEST + names.SELECTION_NEAREST] = all_hits / all_steps if all_steps else float("nan")
    return pd.DataFrame(rows), metrics


def normalized_return(ret: float, random: float, true_dynamics: float) -> float:
    """(R - random) / (true dynamics - random): 0 at random actions, 1 at MPC with the exact model; NaN
    where the reference does not beat random actions."""
    span = true_dynamics - random
    return float((ret - random) / span) if span > 0 else float("nan")


def error_metrics(sums: ErrorSums, scale: list[float], prefix: str) -> dict[str, float]:
    """``<prefix>model_error_<k>``: the mean over dimensions of the scaled error, and ``..._median``: the
    median over dimensions (robust to the few dimensions a test parameter makes hard to predict)."""
    out = {}
    for k in sorted(sums.sq):
        per_dim = scaled_errors(sums.sq[k], sums.count[k], np.asarray(scale))
        out[names.model_error(k, prefix)] = float(np.mean(per_dim)) if per_dim.size else float("nan")
        out[names.model_error(k, prefix, median=True)] = float(np.median(per_dim)) if per_dim.size else float("nan")
    return out


def returns_frame(history: list[dict[str, Any]]) -> pd.DataFrame:
    keep = [
        {k: v for k, v in row.items() if not k.startswith("_") and (k.endswith("return") or "/" not in k)}
        for row in history
    ]
    return pd.DataFrame(keep)
