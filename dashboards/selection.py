"""Which head planned on the unseen parameters (a run's ``selection/iter_NNN.csv``, ``workers.runtime.metrics.head_selection``):
per test group, each member's share of planning steps on each head beside the head the nearest training
parameter's windows went to, and the share of steps on that head over seeds. Plain pandas."""

from __future__ import annotations

from collections.abc import Mapping

import pandas as pd

from tmcl import metric_names as names


def group_table(selection: pd.DataFrame, group: int) -> pd.DataFrame:
    """One run's test group ``group``: a row per member, its share of planning steps on each head (the
    group's test parameters together), the nearest training parameter(s), the head their windows went to
    most in that member, and the share of steps on it. Head numbers mean different things in different
    members, so a row is read on its own, against the member's assignment table."""
    g = selection[selection["group"] == group]
    rows = []
    for member, m in g.groupby("member", sort=True):
        steps = m.groupby("head")["steps"].sum()
        total = steps.sum()
        assigned = m[m["assigned"] == 1]
        nearest = sorted(set(assigned["nearest_train_param"]))
        heads = sorted(set(assigned["head"]))
        on_it = assigned["steps"].sum()
        rows.append({"member": member,
                     **{f"head{h}": (steps.get(h, 0) / total if total else float("nan")) for h in sorted(steps.index)},
                     "nearest training": ", ".join(f"{p:g}" for p in nearest),
                     "its head": ", ".join(str(h) for h in heads),
                     "on its head": on_it / total if total else float("nan")})
    return pd.DataFrame(rows).set_index("member") if rows else pd.DataFrame()


def tables(selection: pd.DataFrame, digits: int = 2) -> dict[int, pd.DataFrame]:
    """``group_table`` of every test group the run's table has, rounded."""
    return {int(g): group_table(selection, int(g)).round(digits) for g in sorted(selection["group"].unique())}


def summary(runs: pd.DataFrame, history: pd.DataFrame, iterations: tuple[int, int] | None = None,
            ddof: int = 1) -> pd.DataFrame:
    """``test/group<g>/selection_nearest`` (and over the groups) per env and variant: mean and std (``ddof``)
    over seeds of each run's final value, or of its mean over ``iterations`` (first, last; inclusive)."""
    keys = [k for k in history.columns if k == names.TEST + names.SELECTION_NEAREST
            or (k.startswith(names.TEST + "group") and k.endswith("/" + names.SELECTION_NEAREST))]
    if not keys:
        return pd.DataFrame()
    h = history[["run_id", "iteration", *keys]].dropna(how="all", subset=keys)
    if iterations is not None:  # a run's mean over the window, where it has every iteration of it
        a, b = iterations
        h = h[h["iteration"].between(a, b)]
        h = h[h.groupby("run_id")["iteration"].transform("nunique") == b - a + 1]
    else:
        h = h[h["iteration"] == h.groupby("run_id")["iteration"].transform("max")]
    if "model.num_heads" in runs:  # one head has nothing to choose (runs from before collect left it out)
        runs = runs[pd.to_numeric(runs["model.num_heads"], errors="coerce") > 1]
    per_run = h.groupby("run_id")[keys].mean().join(runs.set_index("run_id")[["env", "variant", "seed"]], how="inner")
    rows = []
    for (env, variant), g in per_run.groupby(["env", "variant"], sort=False):
        for k in sorted(keys):
            rows.append({"env": env, "variant": variant, "metric": k, "mean": g[k].mean(), "std": g[k].std(ddof=ddof),
                         "seeds": int(g[k].count())})
    return pd.DataFrame(rows)


def markdown(per_group: Mapping[int, pd.DataFrame], title: str) -> str:
    """The run's group tables as Markdown sections."""
    from .tables import markdown as md

    return "".join(f"#### {title}: test group {g}\n\n" + md(t) + "\n" for g, t in per_group.items() if not t.empty)
