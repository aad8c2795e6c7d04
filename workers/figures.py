"""Figures and tables a run logs as artifacts (matplotlib, headless)."""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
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
    frame = frame[frame["member"] == member].drop(columns=["member"])
    values = frame.drop(columns=[param_name]).to_numpy()
    fig, ax = plt.subplots(figsize=(1.2 + 0.9 * values.shape[1], 1.0 + 0.5 * values.shape[0]))
    im = ax.imshow(values, vmin=0.0, vmax=1.0, cmap="Blues", aspect="auto")
    ax.set_xticks(range(values.shape[1]), [c.replace("head", "") for c in frame.columns if c.startswith("head")])
    ax.set_yticks(range(values.shape[0]), [f"{p:g}" for p in frame[param_name]])
    ax.set_xlabel("head")
    ax.set_ylabel(param_name)
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            v = values[i, j]
            ax.text(j, i, f"{v:.2f}", ha="center", va="center", color="white" if v > 0.6 else "black", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.05)
    fig.tight_layout()
    return fig


def close(fig) -> None:
    plt.close(fig)
