"""What a run logs, as numbers and names: the scores of a fit's assignment, the normalized return, the
model errors' metrics, the returns table (one place for the arithmetic behind the tracked metrics)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from tmcl.planning.model_error import ErrorSums, scaled_errors

# ----- the tracked metrics' names: the driver logs them, the CLI, the sweep runner and the reports read them
TEST_RETURN = "test/return"  # the unseen-env return, mean over the test groups: the headline number
TRAIN_RETURN = "train/return"  # the iteration's training episodes
EVAL_TRAIN = "eval_train/"  # the fitted model on training parameters (run.eval_train_episodes): return, errors
RANDOM_RETURN = "ref/random_return"  # uniformly random actions, mean over the test groups (once, at step 0)
NORMALIZED_RETURN = "test/normalized_return"  # 0 random actions, 1 MPC with the exact dynamics
ASSIGNMENT_NMI = "model/assignment_nmi"  # how well the heads' windows follow the parameters (models with heads)


def group(g: int, key: str) -> str:
    """A test group's own metric: ``test/group<g>/<key>`` (``return``, ``model_error_1`` ...)."""
    return f"test/group{g}/{key}"


def ref(g: int, key: str) -> str:
    """A test group's reference, logged once: ``ref/group<g>/<key>`` (``random_return`` ...)."""
    return f"ref/group{g}/{key}"


# what older runs logged under another name (``tmcl report`` reads them under today's): a name, or a prefix
RENAMED = {"test/random_return": RANDOM_RETURN}
RENAMED_PREFIXES = {"train/model_error_": EVAL_TRAIN + "model_error_"}


def current_name(key: str) -> str:
    """``key`` as this version names it (an older run's name mapped, any other unchanged)."""
    if key in RENAMED:
        return RENAMED[key]
    for old, new in RENAMED_PREFIXES.items():
        if key.startswith(old):
            return new + key[len(old):]
    return key


def current_names(values: dict[str, Any]) -> dict[str, Any]:
    """A run's metrics under today's names; where a run has both (resumed across versions), today's wins."""
    out = {current_name(k): v for k, v in values.items() if current_name(k) != k}
    out.update({k: v for k, v in values.items() if current_name(k) == k})
    return out


def assignment_scores(fit: dict[str, Any]) -> dict[str, float]:
    """NMI and purity of a fit's assignment table (``Learner.fit``'s ``assignment``; mean over members), the
    most any assignment of these windows to the heads could reach (``best_nmi``, ``best_purity``: with fewer
    heads than training parameters a perfect 1 is impossible), and the ratio of the two."""
    import torch

    from tmcl.training.metrics import best_nmi, best_purity

    counts = torch.as_tensor(fit["counts"], dtype=torch.float64)  # [E, P, H]
    out = {ASSIGNMENT_NMI: fit["nmi"], "model/assignment_purity": fit["purity"]}
    if counts.numel() and float(counts.sum()) > 0:
        out["model/assignment_nmi_max"] = float(np.mean([best_nmi(c) for c in counts]))
        out["model/assignment_purity_max"] = float(np.mean([best_purity(c) for c in counts]))
        for key in ("nmi", "purity"):
            top = out[f"model/assignment_{key}_max"]
            out[f"model/assignment_{key}_ratio"] = out[f"model/assignment_{key}"] / top if top > 0 else float("nan")
    return out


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
        out[f"{prefix}model_error_{k}"] = float(np.mean(per_dim)) if per_dim.size else float("nan")
        out[f"{prefix}model_error_{k}_median"] = float(np.median(per_dim)) if per_dim.size else float("nan")
    return out


def returns_frame(history: list[dict[str, Any]]) -> pd.DataFrame:
    keep = [
        {k: v for k, v in row.items() if not k.startswith("_") and (k.endswith("return") or "/" not in k)}
        for row in history
    ]
    return pd.DataFrame(keep)
