"""Figures and tables a run logs as artifacts (matplotlib, headless)."""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402


def assignment_frame(
    params: Sequence[float], tables: Sequence[Sequence[Sequence[float]]], param_name: str
) -> pd.DataFrame:
    """One row per ensemble member and true training parameter: the fraction of that parameter's
    windows the member assigns to each head. ``tables`` is [E, P, H]."""
    rows = [
        {"member": e, param_name: p, **{f"head{h}": v for h, v in enumerate(row)}}
        for e, table in enumerate(tables)
        for p, row in zip(params, table, strict=True)
    ]
    return pd.DataFrame(rows)


def assignment_heatmap(frame: pd.DataFrame, title: str, param_name: str, member: int = 0):
    """One member's assignment table as an annotated heatmap (paper Figs. 4-5)."""
    mean = frame[frame["member"] == member].drop(columns=["member"]).set_index(param_name)
    fig, ax = plt.subplots(figsize=(1.2 + 0.9 * mean.shape[1], 1.0 + 0.5 * mean.shape[0]))
    draw_assignment(ax, mean, None, title)
    ax.title.set_fontsize(9)
    fig.colorbar(ax.images[0], ax=ax, fraction=0.05)
    fig.tight_layout()
    return fig


def draw_assignment(ax, mean: pd.DataFrame, std: pd.DataFrame | None, title: str) -> None:
    """An assignment table on ``ax`` (the run's figure above; a report's panels, ``dashboards.figures``):
    ``mean`` [parameter x head] (index named after the parameter) the fraction of each training
    parameter's windows given to each head, annotated, with ``std`` over seeds below each value where
    given; NaN cells show a dash."""
    values = mean.to_numpy()
    ax.imshow(values, vmin=0.0, vmax=1.0, cmap="Blues", aspect="auto")
    ax.set_xticks(range(values.shape[1]), [str(c).replace("head", "") for c in mean.columns])
    ax.set_yticks(range(values.shape[0]), [f"{p:g}" for p in mean.index])
    ax.set_xlabel("head")
    ax.set_ylabel(mean.index.name)
    ax.grid(False)
    for i, j in np.ndindex(values.shape):
        v = values[i, j]
        if np.isnan(v):
            ax.text(j, i, "–", ha="center", va="center", fontsize=8)
            continue
        text = f"{v:.2f}" if std is None else f"{v:.2f}\n±{std.iat[i, j]:.2f}"
        ax.text(j, i, text, ha="center", va="center", fontsize=7 if std is not None else 8,
                color="white" if v > 0.6 else "black")
    ax.set_title(title)


def close(fig) -> None:
    plt.close(fig)
