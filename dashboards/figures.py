"""The report's figures (matplotlib, headless), one look for all: each function takes frames from
:mod:`dashboards.load` / :mod:`dashboards.tables` and returns a Figure. Nothing here reads MLflow."""

from __future__ import annotations

import functools
import re
import textwrap
from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from tmcl import metric_names as mn  # noqa: E402
from tmcl.sweeps import COMPARE_METHODS  # noqa: E402
from workers.runtime.figures import draw_assignment  # noqa: E402 - one drawing of an assignment table, the run's and the report's

from . import tables  # noqa: E402

STYLE = {
    "figure.dpi": 110,
    "savefig.dpi": 110,
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "legend.fontsize": 8,
    "legend.frameon": False,
}
# one colour per method everywhere, in the registry's order (tab10, then Set2's for the methods past ten: a new
# family's), the variants of a method in a second palette
METHOD_COLORS = dict(zip(COMPARE_METHODS, plt.get_cmap("tab10").colors + plt.get_cmap("Set2").colors, strict=False))
PANEL = (3.6, 2.8)  # inches per panel
ASSIGNMENT_COLUMNS = 5  # one row per variant at the paper's 5 members


def colors(labels: Sequence[str], methods: Mapping[str, str] | None = None) -> dict[str, tuple]:
    """A fixed colour per method. Labels that are not a method: the variants of a known method (``methods``:
    label -> method) in its colour, lighter for the earlier ones (the data-scaling study's smaller amounts);
    any other label takes Dark2 in order."""
    extra = iter(plt.get_cmap("Dark2").colors * 4)
    methods = methods or {}
    siblings: dict[str, list[str]] = {}
    for lab in labels:
        if lab not in METHOD_COLORS and methods.get(lab) in METHOD_COLORS:
            siblings.setdefault(methods[lab], []).append(lab)
    out = {}
    for lab in labels:
        if lab in METHOD_COLORS:
            out[lab] = METHOD_COLORS[lab]
        elif lab in methods and methods[lab] in siblings and len(siblings[methods[lab]]) > 1:
            group = siblings[methods[lab]]
            light = 0.6 * (len(group) - 1 - group.index(lab)) / (len(group) - 1)  # the last: the method's own
            base = np.asarray(matplotlib.colors.to_rgb(METHOD_COLORS[methods[lab]]))
            out[lab] = tuple(base + (1.0 - base) * light)
        elif lab in methods and methods[lab] in siblings:
            out[lab] = METHOD_COLORS[methods[lab]]
        else:
            out[lab] = next(extra)
    return out


def styled(fn):
    """Run a figure function under STYLE (rcParams apply to what is drawn while they are set)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with plt.rc_context(STYLE):
            return fn(*args, **kwargs)

    return wrapper


def _panels(n_rows: int, n_cols: int, scale: tuple[float, float] = PANEL, legend: Sequence[str] = (),
            legend_size: float = 8.0, min_height: float = 0.0):
    """A grid of panels, widened by what a legend of ``legend``'s labels beside them takes (at font size
    ``legend_size``) and at least ``min_height`` inches tall: else constrained layout, finding no room,
    gives up and titles, labels and legend overlap or are cut off."""
    extra = (0.6 + 0.56 * legend_size / 72 * max(len(lab) for lab in legend)) if legend else 0.0
    size = (scale[0] * n_cols + extra, max(scale[1] * n_rows, min_height))
    fig, axes = plt.subplots(n_rows, n_cols, figsize=size, squeeze=False, layout="constrained")
    return fig, axes


def _legend_outside(fig, axes, handles=None, labels=None, **kw) -> None:
    """One legend for the figure, right of its panels (constrained layout makes room for it; ``save``
    crops to what is drawn): an axes' legend placed beside it was cut off at the figure's edge."""
    if handles is None:
        seen: dict[str, object] = {}
        for ax in axes.ravel():
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                seen.setdefault(lab, h)
        labels, handles = list(seen), list(seen.values())
    if handles:
        fig.legend(handles, labels, loc="outside right center", **kw)


def _methods(frame: pd.DataFrame) -> dict[str, str]:
    return dict(frame.drop_duplicates("variant").set_index("variant")["method"])


def _titles(runs_or_history: pd.DataFrame) -> dict[str, str]:
    first = runs_or_history.drop_duplicates("variant").set_index("variant")["method"]
    return {v: tables.variant_title(v, m) for v, m in first.items()}


# the reference returns' lines (``tables.references``)
REFERENCE_STYLE = {"random actions": dict(color="0.45", ls="--", lw=1.1),
                   "MPC with the true dynamics": dict(color="k", ls="-.", lw=1.1)}


def _curve(ax, h: pd.DataFrame, metric: str, color, label: str, final: bool = True, band: str = "std",
           **line) -> None:
    """Mean over seeds of ``metric`` per iteration (x: the seeds' mean env steps), with a band of +- the
    sample std over seeds (``band="std"``) or the seeds' range (``"range"``, for a log scale)."""
    g = h.groupby("iteration")
    x, m = g["env_steps"].mean(), g[metric].mean()
    sd = g[metric].std(ddof=tables.DDOF).fillna(0.0)  # one seed: no band
    lo, hi = (m - sd, m + sd) if band == "std" else (g[metric].min(), g[metric].max())
    ax.plot(x, m, color=color, lw=line.pop("lw", 1.6), label=label, **line)
    ax.fill_between(x, lo, hi, color=color, alpha=0.18 if final else 0.08, lw=0)
    if final:
        ax.axhline(m.iloc[-1], color=color, ls=":", lw=1.0)
        ax.plot(x.iloc[-1], m.iloc[-1], "o", color=color, ms=4)


@styled
def learning_curves(history: pd.DataFrame, metric: str, ylabel: str, title: str,
                    references: Mapping[str, Mapping[str, float]] | None = None) -> Figure:
    """``metric`` vs training env steps, mean and sample std over seeds per method (variant), one panel per env;
    the final mean is marked and drawn dotted across the panel (paper Fig. 3: "performance at
    convergence"). Seeds are aligned by iteration (episodes that terminate early give seeds different
    env-step counts; the x position is their mean). ``references``: env -> {label: value} drawn as
    horizontal lines (REFERENCE_STYLE)."""
    envs = tables.env_order(history["env"].unique())
    labels = tables.label_order(history.drop_duplicates("run_id"))
    col, names = colors(labels, _methods(history)), _titles(history)
    n = history.groupby("variant")["run_id"].nunique()
    fig, axes = _panels(1, len(envs), legend=[f"{names[lab]} (n={n.get(lab, 0)})" for lab in labels],
                        min_height=0.2 * len(labels) + 1.6)
    for ax, env in zip(axes[0], envs, strict=True):
        for lab in labels:
            h = history[(history["env"] == env) & (history["variant"] == lab)].dropna(subset=[metric])
            if not h.empty:
                _curve(ax, h, metric, col[lab], f"{names[lab]} (n={h['run_id'].nunique()})")
        for ref, value in (references or {}).get(env, {}).items():
            if np.isfinite(value):
                ax.axhline(value, **REFERENCE_STYLE.get(ref, {}))
                ax.annotate(f"{ref}: {value:.0f}", xy=(0.99, value), xycoords=("axes fraction", "data"),
                            ha="right", va="bottom", fontsize=7, color=REFERENCE_STYLE.get(ref, {}).get("color"))
        ax.set_title(env)
        ax.set_xlabel("training env steps")
        ax.set_ylabel(ylabel)
    _legend_outside(fig, axes)
    fig.suptitle(title)
    return fig


@styled
def model_errors(history: pd.DataFrame, steps: Sequence[int], stat: str = "_median") -> Figure:
    """The k-step model errors vs training env steps (log scale), one row per k and one column per env,
    summarized over dimensions by ``stat`` (the metrics' suffix: "_median", or "" for the mean; a run that
    logged no median shows its mean):
    on the test groups (mean over groups and seeds, band: the seeds' range), on the exact-dynamics
    references' episodes that every method of a seed shares (solid) and on each method's own evaluation
    episodes (dotted), and on the training parameters (dashed), where runs logged them."""
    envs = tables.env_order(history["env"].unique())
    labels = tables.label_order(history.drop_duplicates("run_id"))
    col, names = colors(labels, _methods(history)), _titles(history)
    fig, axes = _panels(len(steps), len(envs), legend=[names[lab] for lab in labels] + ["unseen, shared episodes"],
                        legend_size=7, min_height=0.18 * (len(labels) + 3) + 1.6)
    for r, k in enumerate(steps):
        for c, env in enumerate(envs):
            ax = axes[r, c]
            for lab in labels:
                h = history[(history["env"] == env) & (history["variant"] == lab)]
                for metric, where, line in ((mn.model_error(k, kind=mn.REFERENCE), "unseen, shared episodes", {}),
                                            (mn.model_error(k), "unseen, own episodes", {"ls": ":", "lw": 1.0}),
                                            (mn.model_error(k, mn.EVAL_TRAIN), "training", {"ls": "--", "lw": 1.0})):
                    if metric + stat in h and h[metric + stat].notna().any():
                        metric += stat
                    if metric in h and h[metric].notna().any():
                        _curve(ax, h.dropna(subset=[metric]), metric, col[lab], f"{names[lab]}: {where}",
                               final=False, band="range", **line)
            ax.set_yscale("log")
            ax.set_title(f"{env}: {k}-step")
            ax.set_xlabel("training env steps")
            ax.set_ylabel(f"{k}-step model error ({'median' if stat else 'mean'} over dims)")
    # a colour per variant and a line style per set of episodes, not every combination (27 entries for 9
    # variants overflowed the figure)
    from matplotlib.lines import Line2D

    drawn = {lab for ax in axes.ravel() for lab in ax.get_legend_handles_labels()[1]}
    shown = [lab for lab in labels if any(d.startswith(f"{names[lab]}: ") for d in drawn)]
    wheres = [(w, st) for w, st in (("unseen, shared episodes", "-"), ("unseen, own episodes", ":"),
                                    ("training", "--")) if any(d.endswith(f": {w}") for d in drawn)]
    handles = [Line2D([], [], color=col[lab], lw=1.6) for lab in shown] + [Line2D([], [], color="0.3", ls=st, lw=1.2)
                                                                           for _, st in wheres]
    _legend_outside(fig, axes, handles, [names[lab] for lab in shown] + [w for w, _ in wheres], fontsize=7)
    fig.suptitle("Open-loop model error")
    return fig


@styled
def assignment_tables(panels: Sequence[tuple[str, pd.DataFrame, pd.DataFrame | None]], title: str) -> Figure:
    """Annotated heatmaps side by side (MCL next to T-MCL, paper Figs. 4-5), at most
    ASSIGNMENT_COLUMNS a row: (panel title, mean table [param x head], std over seeds or None).
    Cell (i, j): fraction of parameter i's training windows assigned to head j."""
    params = max(len(m) for _, m, _ in panels)
    heads = max(m.shape[1] for _, m, _ in panels)
    cols = min(len(panels), ASSIGNMENT_COLUMNS)
    fig, axes = _panels(-(-len(panels) // cols), cols, (1.4 + 0.6 * heads, 1.3 + 0.45 * params))
    for ax in axes.ravel()[len(panels):]:
        ax.set_axis_off()
    for ax, (name, mean, std) in zip(axes.ravel(), panels, strict=False):
        draw_assignment(ax, mean, std, name)
    fig.colorbar(axes[0, 0].images[0], ax=axes.ravel().tolist(), fraction=0.04, label="fraction")
    fig.suptitle(title)
    return fig


def _means(ax, finals: pd.DataFrame, labels: Sequence[str], names: Mapping[str, str], metric: str) -> None:
    """Mean and std over seeds of each label's final ``metric`` (a marker with error bars, the seeds as
    dots beside it): returns are negative in some envs, where bars from zero would hide the differences."""
    col = colors(labels)
    for i, lab in enumerate(labels):
        v = finals.loc[finals["variant"] == lab, metric].to_numpy()
        ax.errorbar(i, v.mean(), yerr=v.std(ddof=tables.DDOF) if len(v) > 1 else 0.0, fmt="s", ms=7, color=col[lab], capsize=4, lw=1.5)
        ax.plot(np.full(len(v), i + 0.15), v, ".", color="0.3", ms=4)
    ax.set_xticks(range(len(labels)), [textwrap.fill(names[lab], 12) + f"\n(n={(finals['variant'] == lab).sum()})"
                                       for lab in labels], fontsize=7)
    ax.set_xlim(-0.5, len(labels) - 0.5)


@styled
def method_ablations(runs: pd.DataFrame, metric: str = tables.METRIC) -> Figure | None:
    """Final unseen return of the methods each of paper Fig. 6 a-c compares (mean and std over seeds,
    dots: seeds), one row per env; None when no panel has two of its methods."""
    envs = tables.env_order(runs["env"].unique())
    present = {p: [m for m in ms if m in set(runs["variant"])] for p, ms in tables.METHOD_ABLATIONS.items()}
    present = {p: ms for p, ms in present.items() if len(ms) >= 2}
    if not present:
        return None
    names = _titles(runs)
    fig, axes = _panels(len(envs), len(present), (3.0, 2.6))
    for r, env in enumerate(envs):
        for c, (panel, ms) in enumerate(present.items()):
            _means(axes[r, c], runs[runs["env"] == env], ms, names, metric)
            axes[r, c].set_title(f"{panel}: {env}")
            axes[r, c].set_ylabel("final unseen-env return")
    fig.suptitle("Method ablations (paper Fig. 6 a-c)")
    return fig


@styled
def hyperparameter_ablations(ablations: Mapping[str, pd.DataFrame], metric: str = tables.METRIC) -> Figure | None:
    """Final unseen return vs the ablated key (paper Fig. 7: H, M, N), mean and std over seeds; one column
    per key, one row per env. ``ablations``: key -> the runs of that ablation (``tables.ablation_runs``)."""
    ablations = {k: a for k, a in ablations.items() if len(a)}
    if not ablations:
        return None
    envs = tables.env_order(pd.concat(ablations.values())["env"].unique())
    names = {"model.num_heads": "prediction heads H", "train.segment_len": "T-MCL horizon M",
             "plan.selection_len": "adaptive planning horizon N"}
    fig, axes = _panels(len(envs), len(ablations))
    for c, (key, runs) in enumerate(ablations.items()):
        for r, env in enumerate(envs):
            ax, e = axes[r, c], runs[runs["env"] == env]
            if e.empty:
                ax.set_axis_off()
                continue
            g = e.groupby(key)[metric]
            x = g.mean().index.to_numpy(dtype=float)
            ax.errorbar(x, g.mean(), yerr=g.std(ddof=tables.DDOF).fillna(0.0), fmt="o-", color=METHOD_COLORS["tmcl"], capsize=3)
            for xv, n in zip(x, g.count(), strict=True):
                ax.annotate(f"n={n}", (xv, g.mean().loc[xv]), textcoords="offset points", xytext=(3, 4),
                            fontsize=7)
            ax.set_xticks(x, [f"{v:g}" for v in x])
            ax.set_xlabel(f"{names.get(key, key)} ({key})")
            ax.set_ylabel("final unseen-env return")
            ax.set_title(env)
    fig.suptitle("Hyperparameter ablations (paper Fig. 7)")
    return fig


@styled
def context_embedding(points: pd.DataFrame, param_name: str, title: str, axes_labels: Sequence[str]) -> Figure:
    """Context vectors of test-env steps in 2-D (columns x1, x2, param; ``context.embed``), coloured by
    the true parameter (paper Fig. 6d)."""
    params = sorted(points["param"].unique())
    cmap = plt.get_cmap("viridis")
    fig, axes = _panels(1, 1, (4.6, 3.6))
    ax = axes[0, 0]
    for i, p in enumerate(params):
        q = points[points["param"] == p]
        ax.scatter(q["x1"], q["x2"], s=6, alpha=0.6, color=cmap(i / max(len(params) - 1, 1)), label=f"{p:g}")
    ax.set_xlabel(axes_labels[0])
    ax.set_ylabel(axes_labels[1])
    ax.legend(title=param_name, loc="center left", bbox_to_anchor=(1.02, 0.5), markerscale=2)
    ax.set_title(title)
    return fig


@styled
def phase_times(times: pd.DataFrame, title: str) -> Figure | None:
    """Stacked bars of ``tables.phase_times``: seconds per phase, a bar per row (iteration, or env and
    variant), the iteration's measured time as a tick above each bar."""
    phases = [p for p in tables.PHASES if p in times]
    if times.empty or not phases:
        return None
    fig, axes = _panels(1, 1, (max(4.0, 0.6 * len(times) + 2.5), 3.2))
    ax = axes[0, 0]
    x = np.arange(len(times))
    bottom = np.zeros(len(times))
    palette = plt.get_cmap("tab10").colors
    for i, phase in enumerate(phases):
        values = times[phase].fillna(0.0).to_numpy()
        ax.bar(x, values, bottom=bottom, color=palette[i % len(palette)], label=phase, width=0.7)
        bottom += values
    ax.scatter(x, times[tables.WALL], marker="_", s=300, color="k", label="iteration (measured)", zorder=3)
    labels = [" / ".join(str(v) for v in k) if isinstance(k, tuple) else str(k) for k in times.index]
    ax.set_xticks(x, labels, rotation=30 if len(times) > 4 else 0, ha="right" if len(times) > 4 else "center")
    ax.set_xlabel(" / ".join(str(n) for n in times.index.names if n))
    ax.set_ylabel("seconds per iteration")
    ax.set_title(title)
    _legend_outside(fig, axes)
    return fig


def save(fig: Figure, path) -> None:
    # cropped to what is drawn, with a margin: no legend or label past the figure's edge is cut off
    fig.savefig(path, format="png", bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)


@styled
def scaling(long: pd.DataFrame, env: str, groups: Mapping[int, str] | None = None) -> Figure | None:
    """One env's data-scaling curve (``tables.scaling``): the final value against the training
    transitions (log scale), mean and std over seeds per method. Top row: the unseen return per test
    group and over groups, and the NMI ratio of the assignment (methods with heads); bottom row: the
    shared-episode model errors (median over dimensions; episodes of MPC with the exact dynamics), per
    k and test group. ``groups``: a title per test group index. None where the env has no such runs."""
    e = long[long["env"] == env]
    if e.empty:
        return None
    groups = dict(groups or {})
    group_ids = sorted({int(m.group(1)) for m in (re.match(mn.group_pattern("return"), x) for x in e["metric"]) if m})
    steps = sorted({int(m.group(1)) for m in (re.match(mn.model_error_pattern(kind=mn.REFERENCE, median=True, groups=True), x)
                                              for x in e["metric"]) if m})

    def title(g: int) -> str:
        return groups.get(g, f"group {g}")

    top = [(mn.group(g, "return"), f"unseen return, {title(g)}") for g in group_ids]
    top += [(tables.METRIC, "unseen return, mean over groups"), (mn.ASSIGNMENT_NMI_RATIO, "NMI / NMI max")]
    bottom = [(mn.model_error(k, mn.group(g, ""), mn.REFERENCE, median=True), f"{k}-step error (median), {title(g)}")
              for k in steps for g in group_ids]
    rows = [r for r in (top, bottom) if any(m in set(e["metric"]) for m, _ in r)]
    fig, axes = _panels(len(rows), max(len(r) for r in rows))
    methods = [m for m in COMPARE_METHODS if m in set(e["method"])] + sorted(set(e["method"]) - set(COMPARE_METHODS))
    col = colors(methods)
    for i, row in enumerate(rows):
        for j in range(axes.shape[1]):
            ax = axes[i, j]
            if j >= len(row):
                ax.set_axis_off()
                continue
            metric, name = row[j]
            for m in methods:
                d = e[(e["method"] == m) & (e["metric"] == metric)].sort_values("env_steps")
                if d.empty:
                    continue
                ax.errorbar(d["env_steps"], d["mean"], yerr=d["std"], fmt="o-", color=col[m], capsize=3, ms=4,
                            label=f"{tables.method_title(m)} (n={int(d['seeds'].max())})")
            ax.set_xscale("log")
            xs = sorted(e["env_steps"].unique())
            ax.set_xticks(xs, [f"{x:,}" for x in xs], fontsize=7)
            ax.minorticks_off()
            ax.set_title(name, fontsize=9)
            ax.set_xlabel("training transitions")
    handles, labels = axes[0, 0].get_legend_handles_labels()  # the first panel has every method
    fig.legend(handles, labels, loc="outside right center", fontsize=8)
    fig.suptitle(f"{env}: final values against the amount of training data (mean ± sample std over seeds)")
    return fig
