"""Tables computed from the loaded frames: results, seed-averaged assignment tables, config differences,
and which runs form an ablation. Plain pandas and numpy; nothing here reads MLflow."""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from tmcl import metric_names as names
from tmcl.envs import SPECS
from tmcl.methods import all_methods
from tmcl.metric_names import TEST_RETURN
from tmcl.sweeps import ABLATION_VALUES, COMPARE_METHODS, SWEEPS

from .load import DATA_KEYS, RUN_KEYS

METRIC = TEST_RETURN  # the unseen-env return (mean over test groups)
# every spread over seeds the report gives is the sample std (ddof = 1: n - 1 in the denominator); the
# sweep's own summary.csv (sweeps/) keeps the population std
DDOF = 1
STD_NAME = "sample std"
ABLATION_KEYS = tuple(ABLATION_VALUES)  # H, M, N (paper Fig. 7)
# paper Fig. 6 a-c: the methods each panel compares
METHOD_ABLATIONS = {
    "(a) multi-head architecture": ("pets", "mh_pets"),
    "(b) adaptive planning": ("tmcl", "tmcl_non_adaptive"),
    "(c) context learning": ("pets", "tmcl_no_context", "tmcl"),
}


def method_title(method: str) -> str:
    known = all_methods()
    return known[method].title if method in known else method


def env_order(envs: Sequence[str]) -> list[str]:
    known = [e for e in SPECS if e in set(envs)]
    return known + sorted(set(envs) - set(known))


def method_rank(method: str) -> int:
    """A method's place in the registry's order (the paper's rows, then the other families'); any other name
    after them."""
    return COMPARE_METHODS.index(method) if method in COMPARE_METHODS else len(COMPARE_METHODS)


def label_order(runs: pd.DataFrame) -> list[str]:
    """Variant labels in the registry's method order (:func:`method_rank`: tmcl, pets, mh_pets, mcl, cadm,
    tmcl_no_context, tmcl_non_adaptive, grbal, rebal, pearl, then any other), the variants of one method by
    their ablation values."""
    keys = [k for k in ABLATION_KEYS if k in runs.columns]
    registered = _registered_order()
    firsts = [row for _, row in runs.drop_duplicates("variant").iterrows()]
    firsts.sort(key=lambda r: (method_rank(r["method"]), r["method"], tuple(r[k] for k in keys),
                               registered.get(r["variant"], len(registered)), r["variant"]))
    return [r["variant"] for r in firsts]


def _registered_order() -> dict[str, int]:
    """Each registered variant's first position in the registry (the dtype sweep: float32, then bfloat16)."""
    order: dict[str, int] = {}
    for sweep in SWEEPS.values():
        for v in sweep.variants:
            order.setdefault(v.label, len(order))
    return order


def variant_title(variant: str, method: str) -> str:
    """"T-MCL" for the method itself, "T-MCL (model.num_heads=5)" for a variant of it."""
    if variant == method:
        return method_title(method)
    rest = variant[len(method):].strip() if variant.startswith(method + " ") else variant
    return f"{method_title(method)} ({rest})"


# ----- results -----------------------------------------------------------------------------------
def results(runs: pd.DataFrame, metric: str = METRIC) -> pd.DataFrame:
    """Final ``metric`` per variant and env over seeds: variant, method, env, mean, std, seeds (the
    sample std over seeds, ddof = ``DDOF``: NaN for one seed). Rows in the paper's order."""
    if metric not in runs:  # no run logged it (run.eval_episodes = 0): the table says nan, n=0
        runs = runs.assign(**{metric: float("nan")})
    g = runs.groupby(["variant", "env"], sort=False)[metric]
    out = pd.DataFrame({"mean": g.mean(), "std": g.std(ddof=DDOF), "seeds": g.count()}).reset_index()
    out["method"] = out["variant"].map(runs.drop_duplicates("variant").set_index("variant")["method"])
    rows, envs = label_order(runs), env_order(runs["env"].unique())
    out["_r"], out["_e"] = out["variant"].map(rows.index), out["env"].map(envs.index)
    return out.sort_values(["_r", "_e"]).drop(columns=["_r", "_e"])[["variant", "method", "env", "mean", "std", "seeds"]]


def results_wide(long: pd.DataFrame, digits: int = 1) -> pd.DataFrame:
    """The paper's layout: rows methods (variants), columns envs, cells "mean ± sample std (n=seeds)" ("mean
    (n=1)" for one seed, whose spread is unknown, not zero)."""

    def cell_text(r) -> str:
        spread = f" ± {r['std']:.{digits}f}" if r["seeds"] > 1 else ""
        return f"{r['mean']:.{digits}f}{spread} (n={int(r['seeds'])})"

    cell = long.apply(cell_text, axis=1)
    wide = long.assign(cell=cell).pivot(index="variant", columns="env", values="cell")
    wide = wide.reindex(index=list(dict.fromkeys(long["variant"])), columns=env_order(long["env"].unique()))
    methods = long.drop_duplicates("variant").set_index("variant")["method"]
    wide.index = [variant_title(v, methods[v]) for v in wide.index]
    wide.index.name, wide.columns.name = "method", None
    return wide.fillna("–")


# ----- paired differences (one amount of data, one variant against another, on the seeds both ran) ------
def data_amount(frame: pd.DataFrame) -> pd.Series:
    """Each row's amount of training data as its config set it: "run.iterations=10, run.train_episodes=8"
    (the ``DATA_KEYS`` the frame has; "" where it has none, so all its runs count as one amount)."""
    keys = [k for k in DATA_KEYS if k in frame]
    if not keys:
        return pd.Series("", index=frame.index, dtype=object)
    return frame[keys].apply(lambda r: ", ".join(f"{k}={_plain(v)}" for k, v in r.items() if pd.notna(v)), axis=1)


def _plain(v) -> str:
    """A config value as a label shows it: 8, not 8.0 (a column with a missing value reads as floats)."""
    return str(int(v)) if isinstance(v, float) and v.is_integer() else str(v)


def t_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float, float]:
    """(mean, sample std, low, high) of ``values``: the two-sided Student t-interval of the mean at
    ``level`` (``scipy.stats.t``, n - 1 degrees of freedom); std and interval NaN for one value."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    n = len(x)
    if n == 0:
        return (float("nan"),) * 4
    mean = float(x.mean())
    if n < 2:
        return mean, float("nan"), float("nan"), float("nan")
    std = float(x.std(ddof=1))
    half = float(stats.t.ppf(0.5 + level / 2, n - 1)) * std / np.sqrt(n)
    return mean, std, mean - half, mean + half


def iteration_window(text: str | None) -> tuple[int, int] | None:
    """``--paired-iterations``: "7-9" -> (7, 9), "9" -> (9, 9), None or "final" -> None (each run's last)."""
    if text is None or text.strip() in ("", "final"):
        return None
    m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+))?\s*", text)
    if not m:
        raise ValueError(f"iterations {text!r}: give A-B (inclusive, e.g. 7-9), one iteration, or 'final'")
    a, b = int(m.group(1)), int(m.group(2) or m.group(1))
    if b < a:
        raise ValueError(f"iterations {text!r}: the window's end comes before its start")
    return a, b


def window_label(iterations: tuple[int, int] | None) -> str:
    if iterations is None:
        return "final"
    a, b = iterations
    return f"{a}" if a == b else f"{a}-{b}"


def run_values(frame: pd.DataFrame, metric: str, iterations: tuple[int, int] | None = None) -> pd.DataFrame:
    """One row per run: run_id, env, method, variant, seed, data (``data_amount``), transitions (its final
    env_steps) and ``value``: ``metric`` at the run's last iteration (``iterations`` None) or its mean over
    iterations a..b inclusive, NaN for a run that lacks one of them. ``frame``: the history (one row per run
    and iteration) or, for the final value only, the runs frame."""
    ident = ["run_id", "env", "method", "variant", "seed"]
    if metric not in frame:
        frame = frame.assign(**{metric: float("nan")})
    if "iteration" not in frame:  # the runs frame: final values
        if iterations is not None:
            raise ValueError("a window of iterations needs the history frame (one row per run and iteration)")
        out = frame[ident].copy()
        out["data"], out["transitions"], out["value"] = data_amount(frame), frame.get("env_steps"), frame[metric]
        return out.reset_index(drop=True)
    h = frame.sort_values(["run_id", "iteration"])
    order = pd.unique(frame["run_id"])  # the runs in the frame's order
    first = h.groupby("run_id", sort=False).tail(1).set_index("run_id").reindex(order)
    out = first.reset_index()[ident].copy()
    out["data"] = data_amount(first).to_numpy()
    out["transitions"] = first["env_steps"].to_numpy()
    if iterations is None:
        out["value"] = first[metric].to_numpy(dtype=float)
    else:
        a, b = iterations
        w = h[h["iteration"].between(a, b)].dropna(subset=[metric])
        g = w.groupby("run_id")[metric]
        full = g.count() == b - a + 1
        out["value"] = out["run_id"].map(g.mean().where(full))
    return out


def _matches(values: pd.DataFrame, name: str) -> pd.Series:
    return (values["variant"] == name) | (values["method"] == name)


PAIRED_COLUMNS = ["env", "data", "transitions", "variant", "method", "baseline", "baseline_method", "metric",
                  "iterations", "seeds", "per_seed", "n", "mean", "std", "ci_low", "ci_high", "higher", "ahead"]


def paired_values(frame: pd.DataFrame, baseline: str, metric: str = METRIC,
                  iterations: tuple[int, int] | None = None, variants: Sequence[str] | None = None) -> pd.DataFrame:
    """Per env, amount of data (``data_amount``), variant and seed: ``metric`` (``run_values``: final, or
    the mean over ``iterations``) of the variant minus that of ``baseline`` on the same seed, only within
    one env and one amount of data. ``baseline`` and ``variants`` name a method or a variant label; without
    ``variants`` every other variant of the group is set against the baseline. A seed that only one side
    ran (or whose window is incomplete) is left out. Long: env, data, transitions (the baseline runs' mean
    final env_steps), variant, method, baseline, baseline_method, metric, iterations, seed, value,
    baseline_value, diff."""
    cols = ["env", "data", "transitions", "variant", "method", "baseline", "baseline_method", "metric",
            "iterations", "seed", "value", "baseline_value", "diff"]
    v = run_values(frame, metric, iterations).dropna(subset=["value"])
    rows = []
    for (env, data), g in v.groupby(["env", "data"], sort=False):
        base = g[_matches(g, baseline)]
        if base.empty:
            continue
        if base["variant"].nunique() > 1:
            raise ValueError(f"baseline {baseline!r} matches several variants in {env} ({data or 'one amount'}): "
                             f"{', '.join(sorted(base['variant'].unique()))}; name one variant")
        ref = base.drop_duplicates("seed").set_index("seed")
        others = g[~g["variant"].isin(base["variant"])]
        if variants is not None:
            others = others[np.logical_or.reduce([_matches(others, n) for n in variants])] if len(variants) else others.iloc[0:0]
        for variant, mine in others.groupby("variant", sort=False):
            mine = mine.drop_duplicates("seed").set_index("seed")
            for seed in sorted(set(ref.index) & set(mine.index)):
                rows.append({"env": env, "data": data, "transitions": float(ref["transitions"].mean()),
                             "variant": variant, "method": mine.at[seed, "method"], "baseline": ref.at[seed, "variant"],
                             "baseline_method": ref.at[seed, "method"], "metric": metric,
                             "iterations": window_label(iterations), "seed": int(seed),
                             "value": float(mine.at[seed, "value"]), "baseline_value": float(ref.at[seed, "value"]),
                             "diff": float(mine.at[seed, "value"] - ref.at[seed, "value"])})
    return pd.DataFrame(rows, columns=cols)


def paired_intervals(frame: pd.DataFrame, baseline: str, metric: str = METRIC,
                     iterations: tuple[int, int] | None = None, variants: Sequence[str] | None = None,
                     level: float = 0.95) -> pd.DataFrame:
    """The paired difference "variant - ``baseline``" of ``metric`` (``paired_values``: per seed, within one
    env and one amount of data; the final iteration, or the mean over ``iterations`` a..b inclusive) over
    seeds: the per-seed values, their mean, sample std and two-sided ``level`` Student t-interval
    (``t_interval``), on how many seeds the variant is higher, and ``ahead``: the interval lies above 0.
    Long: ``PAIRED_COLUMNS`` (seeds "0,1,2"; per_seed the differences in the seeds' order)."""
    p = paired_values(frame, baseline, metric, iterations, variants)
    rows = []
    for _, g in p.groupby(["env", "data", "variant"], sort=False):
        g = g.sort_values("seed")
        d = g["diff"].to_numpy()
        mean, std, lo, hi = t_interval(d, level)
        first = g.iloc[0]
        rows.append({**{k: first[k] for k in ("env", "data", "transitions", "variant", "method", "baseline",
                                               "baseline_method", "metric", "iterations")},
                     "seeds": ",".join(str(s) for s in g["seed"]), "per_seed": ",".join(f"{x:.4g}" for x in d),
                     "n": len(d), "mean": mean, "std": std, "ci_low": lo, "ci_high": hi,
                     "higher": int((d > 0).sum()), "ahead": bool(np.isfinite(lo) and lo > 0)})
    return pd.DataFrame(rows, columns=PAIRED_COLUMNS)


PLAN_MS = names.PLAN_MS_PER_ACTION


def paired_metrics(frame: pd.DataFrame) -> list[str]:
    """What the report pairs: the unseen return over groups, then each test group's."""
    groups = sorted({int(m.group(1)) for m in (re.match(names.group_pattern("return"), c) for c in frame.columns) if m})
    keys = [METRIC, *[names.group(g, "return") for g in groups]]
    return [k for k in keys if k in frame and frame[k].notna().any()]


def paired(runs: pd.DataFrame, history: pd.DataFrame | None = None, metric: str | Sequence[str] = METRIC,
           iterations: tuple[int, int] | None = None, level: float = 0.95) -> pd.DataFrame:
    """Within each env and amount of data (``data_amount``: never across amounts), each variant against the
    group's first (``label_order``: T-MCL in a comparison, float32 in the ``dtype`` sweep) on the seeds both
    ran: ``paired_intervals`` of each ``metric`` (the final value from ``runs``, or its mean over
    ``iterations`` from ``history``), and (from ``history``, where it has ``plan/ms_per_action``) each one's
    planning time per action (median over a run's iterations, mean over the seeds) and the speed-up
    (reference's time / variant's). Long: ``PAIRED_COLUMNS`` with reference, reference_method (= baseline's),
    ms_per_action, reference_ms_per_action, speedup; empty where no group has two variants with a seed in
    common."""
    metrics = [metric] if isinstance(metric, str) else list(metric)
    extra = ["reference", "reference_method", "ms_per_action", "reference_ms_per_action", "speedup"]
    cols = PAIRED_COLUMNS + extra
    if runs.empty or not any(m in runs for m in metrics):
        return pd.DataFrame(columns=cols)
    source = runs if iterations is None else history
    if source is None:
        raise ValueError("paired over a window of iterations needs the history frame")
    ms = pd.Series(dtype=float)
    if history is not None and PLAN_MS in history and history[PLAN_MS].notna().any():
        ms = history.groupby("run_id")[PLAN_MS].median()
    amounts = runs.assign(_data=data_amount(runs))
    parts = []
    for env in env_order(runs["env"].unique()):
        for _, g in amounts[amounts["env"] == env].groupby("_data", sort=False):
            present = label_order(g)
            if len(present) < 2:
                continue
            sel = source[source["run_id"].isin(g["run_id"])]
            for m in metrics:
                part = paired_intervals(sel, present[0], m, iterations, level=level)
                if part.empty:
                    continue
                part = part.sort_values("variant", key=lambda v: v.map(present.index), kind="stable")
                base_ids = g.loc[g["variant"] == present[0]].set_index("seed")["run_id"]
                mine_ms, ref_ms = [], []
                for _, r in part.iterrows():
                    seeds = [int(s) for s in r["seeds"].split(",")]
                    mine = g[(g["variant"] == r["variant"]) & g["seed"].isin(seeds)]["run_id"]
                    mine_ms.append(float(ms.reindex(mine).mean()) if len(ms) else float("nan"))
                    ref_ms.append(float(ms.reindex(base_ids.reindex(seeds)).mean()) if len(ms) else float("nan"))
                parts.append(part.assign(ms_per_action=mine_ms, reference_ms_per_action=ref_ms))
    if not parts:
        return pd.DataFrame(columns=cols)
    out = pd.concat(parts, ignore_index=True)
    out["reference"], out["reference_method"] = out["baseline"], out["baseline_method"]
    out["speedup"] = out["reference_ms_per_action"] / out["ms_per_action"].where(out["ms_per_action"] > 0)
    return out[cols]


def _interval_text(r, digits: int) -> str:
    if r["n"] < 2:
        return "–"
    return f"[{r['ci_low']:+.{digits}f}, {r['ci_high']:+.{digits}f}]"


def paired_wide(long: pd.DataFrame, digits: int = 1) -> dict[str, pd.DataFrame]:
    """``paired`` per env as a table: rows "variant - reference" (one amount of data each; its training
    transitions in a column), per metric the per-seed differences, "mean ± sample std", the 95 %
    t-interval and "higher in k of n", then the planning times per action."""
    out: dict[str, pd.DataFrame] = {}
    for env in env_order(long["env"].unique()):
        e = long[long["env"] == env]
        cells: dict[str, dict[str, str]] = {}
        for _, r in e.iterrows():
            row = f"{variant_title(r['variant'], r['method'])} - {variant_title(r['reference'], r['reference_method'])}"
            short = "return" if r["metric"] == METRIC else r["metric"].removeprefix(names.TEST).replace("/", " ")
            c = cells.setdefault(row, {"transitions": f"{r['transitions']:,.0f}", "seeds": r["seeds"]})
            n = int(r["n"])
            spread = f" ± {r['std']:.{digits}f}" if n > 1 else ""
            per_seed = ", ".join(f"{float(x):+.{digits}f}" for x in str(r["per_seed"]).split(","))
            c[f"{short}: per seed"] = per_seed
            c[f"{short}: mean ± {STD_NAME}"] = f"{r['mean']:+.{digits}f}{spread}"
            c[f"{short}: 95 % t-interval"] = _interval_text(r, digits)
            c[f"{short}: higher"] = f"{int(r['higher'])} of {n}"
            if np.isfinite(r["ms_per_action"]) and np.isfinite(r["reference_ms_per_action"]):
                c["ms/action"] = f"{r['ms_per_action']:.1f} vs {r['reference_ms_per_action']:.1f} ({r['speedup']:.2f}x)"
        frame = pd.DataFrame.from_dict(cells, orient="index")
        frame = frame[[c for c in frame.columns if c != "ms/action"] + [c for c in frame.columns if c == "ms/action"]]
        frame.index.name = "paired by seed"
        out[env] = frame.fillna("–")
    return out


def side_by_side(wide: pd.DataFrame, other: pd.DataFrame, name: str) -> pd.DataFrame:
    """Two wide tables of the same rows, each env's column of ``other`` (as "<env> <name>") right after
    the env's column of ``wide``; rows ``other`` lacks show "–"."""
    cols = {}
    for env in wide.columns:
        cols[env] = wide[env]
        if env in other.columns:
            cols[f"{env} {name}"] = other[env].reindex(wide.index).fillna("–")
    return pd.DataFrame(cols, index=wide.index)


def markdown(frame: pd.DataFrame) -> str:
    """A GitHub markdown table of ``frame`` (its index as the first column)."""
    frame = frame.reset_index()
    head = [str(c) for c in frame.columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join(lines) + "\n"


# ----- assignment tables (paper Figs. 4-5) --------------------------------------------------------
def param_column(table: pd.DataFrame) -> str:
    return next(c for c in table.columns if c != "member" and not c.startswith("head"))


def member_table(table: pd.DataFrame, member: int = 0) -> pd.DataFrame:
    """One member's table: index the true parameter, columns head0..; rows sum to 1."""
    p = param_column(table)
    t = table[table["member"] == member].drop(columns=["member"]).set_index(p).sort_index()
    t.index.name = p
    return t


def best_permutation(table: np.ndarray, reference: np.ndarray) -> tuple[int, ...]:
    """The order of ``table``'s heads that best matches ``reference``'s (max sum of products), both
    [P, H]: an optimal matching of heads (``scipy.optimize.linear_sum_assignment``), for any H."""
    from scipy.optimize import linear_sum_assignment

    score = reference.T @ table  # [H_ref, H]: overlap of reference head i with head j
    rows, cols = linear_sum_assignment(score, maximize=True)
    return tuple(int(c) for _, c in sorted(zip(rows, cols, strict=True)))


def average_assignments(tables: Sequence[pd.DataFrame], member: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Member ``member``'s tables of several seeds, heads aligned to the first seed's, averaged.

    Heads carry no identity across members or seeds, so each table's heads are permuted to best match
    the reference before averaging. A parameter a seed never saw (short runs) is left out of that seed's
    mean. Returns (mean, sample std) over seeds, indexed by the parameter."""
    mts = [member_table(t, member) for t in tables]
    params = sorted(set().union(*(m.index for m in mts)))
    ref = mts[0].reindex(params).fillna(0.0)
    aligned = []
    for m in mts:
        m = m.reindex(params)
        perm = best_permutation(m.fillna(0.0).to_numpy(), ref.to_numpy())
        aligned.append(pd.DataFrame(m.to_numpy()[:, list(perm)], index=m.index, columns=ref.columns))
    stack = np.stack([a.to_numpy() for a in aligned])
    mean = pd.DataFrame(np.nanmean(stack, 0), index=ref.index, columns=ref.columns)
    # the sample std over the seeds that saw the parameter (NaN where one did)
    count = np.sum(~np.isnan(stack), 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        spread = np.where(count > DDOF, np.nanstd(stack, 0) * np.sqrt(count / np.maximum(count - DDOF, 1)), np.nan)
    std = pd.DataFrame(spread, index=ref.index, columns=ref.columns)
    return mean, std


# ----- configs -----------------------------------------------------------------------------------
def config_diff(params: Mapping[str, Mapping[str, str]], names: Mapping[str, str]) -> tuple[pd.DataFrame, dict[str, str]]:
    """The config keys whose value differs between runs (one row per run, named by ``names``) and the
    keys all runs share with their common value."""
    keys = sorted(set().union(*(p.keys() for p in params.values())))
    differ = [k for k in keys if len({p.get(k) for p in params.values()}) > 1]
    common = {k: next(iter(params.values())).get(k) for k in keys if k not in differ}
    table = pd.DataFrame([{"run": names[r], **{k: p.get(k, "–") for k in differ}} for r, p in params.items()])
    return table.set_index("run"), common


# ----- ablations ---------------------------------------------------------------------------------
def ablation_runs(runs: pd.DataFrame, params: Mapping[str, Mapping[str, str]], key: str) -> pd.DataFrame:
    """Per env, the largest set of runs whose configs differ only in ``key`` (and the seed), with at
    least two values of it: the runs of Fig. 7's panel for ``key``. MCL is T-MCL with
    train.segment_len = 1, so it joins the M panel; a paper sweep's default T-MCL run joins all three."""
    skip = set(RUN_KEYS) | {key}
    found = []
    for _, env_runs in runs.groupby("env", sort=False):
        groups: dict[tuple, list[str]] = {}
        for rid in env_runs["run_id"]:
            rest = tuple(sorted((k, v) for k, v in params[rid].items() if k not in skip))
            groups.setdefault(rest, []).append(rid)
        sel = env_runs.set_index("run_id")
        best = max(groups.values(), key=lambda ids: (sel.loc[ids, key].nunique(), len(ids)))
        if sel.loc[best, key].nunique() >= 2:
            found.append(env_runs[env_runs["run_id"].isin(best)])
    return pd.concat(found, ignore_index=True) if found else runs.iloc[0:0]


# ----- references, groups, model errors ------------------------------------------------------------
def references(runs: pd.DataFrame) -> dict[str, dict[str, float]]:
    """Per env, the reference returns (mean over the test groups, then over runs): uniformly random
    actions and MPC with the true dynamics (where the env has them)."""
    out: dict[str, dict[str, float]] = {}
    true_cols = [c for c in runs.columns if c.startswith(names.REF_GROUP) and c.endswith("/true_dynamics_return")]
    for env, r in runs.groupby("env", sort=False):
        refs = {}
        if "random_return" in r and r["random_return"].notna().any():
            refs["random actions"] = float(r["random_return"].mean())
        if true_cols and r[true_cols].notna().any().any():
            refs["MPC with the true dynamics"] = float(r[true_cols].mean(axis=1).mean())
        out[env] = refs
    return out


GROUP_METRICS = ("return", "normalized_return")


def group_results(runs: pd.DataFrame) -> pd.DataFrame:
    """Per variant, env and test group: the final return, normalized return and k-step model errors
    (mean and sample std over seeds), and the group's references (mean over seeds). Long: variant, method, env,
    group, metric, mean, std, seeds."""
    rows = []
    pattern = re.compile(names.group_pattern())
    for col in runs.columns:
        m = pattern.match(col)
        if not m:
            continue
        g, metric = int(m.group(1)), m.group(2)
        part = results(runs, col).assign(group=g, metric=metric)
        rows.append(part)
    for col in runs.columns:
        m = re.match(names.ref_group_pattern(), col)
        if m:
            rows.append(results(runs, col).assign(group=int(m.group(1)), metric=names.REF + m.group(2)))
    if not rows:
        return pd.DataFrame(columns=["variant", "method", "env", "group", "metric", "mean", "std", "seeds"])
    out = pd.concat(rows, ignore_index=True).dropna(subset=["mean"])
    return out[["variant", "method", "env", "group", "metric", "mean", "std", "seeds"]]


def group_table(long: pd.DataFrame, env: str, metrics: Sequence[str], digits: Mapping[str, int]) -> pd.DataFrame:
    """One env's group results (``group_results``) as rows methods, columns (metric, group), cells
    "mean ± std"; the references as extra rows."""
    e = long[long["env"] == env]
    cells, order = {}, []
    for _, r in e.iterrows():
        if r["metric"] not in metrics:
            continue
        d = digits.get(r["metric"], 2)
        text = f"{r['mean']:.{d}f}" + (f" ± {r['std']:.{d}f}" if r["seeds"] > 1 else "")
        row = variant_title(r["variant"], r["method"])
        if row not in order:
            order.append(row)
        cells.setdefault(row, {})[f"{r['metric']} g{int(r['group'])}"] = text
    refs = e[e["metric"].str.startswith(names.REF)]
    for name, key in (("random actions", names.RANDOM_RETURN), ("true dynamics", names.TRUE_DYNAMICS_RETURN)):
        part = refs[refs["metric"] == key].groupby("group")["mean"].mean()
        if len(part) and "return" in metrics:
            order.append(name)
            cells[name] = {f"return g{g}": f"{v:.1f}" for g, v in part.items()}
    cols = [f"{m} g{g}" for m in metrics for g in sorted(e["group"].unique())]
    frame = pd.DataFrame([cells[r] for r in order], index=order).reindex(columns=cols)
    frame.index.name = "method"
    return frame.dropna(axis=1, how="all").fillna("–")


ASSIGNMENT_SCORES = (names.ASSIGNMENT_NMI, names.ASSIGNMENT_NMI_MAX, names.ASSIGNMENT_PURITY,
                     names.ASSIGNMENT_PURITY_MAX)


def assignment_scores(runs: pd.DataFrame) -> pd.DataFrame:
    """Final NMI and purity of the assignment tables next to the most any assignment could reach with
    these heads and training parameters: rows variants with several heads, columns (env, score), cells
    mean ± std over seeds."""
    multi = runs[runs["model.num_heads"] > 1] if "model.num_heads" in runs else runs.iloc[0:0]
    present = [m for m in ASSIGNMENT_SCORES if m in multi]
    if multi.empty or not present:
        return pd.DataFrame()
    parts = []
    for m in present:
        w = results_wide(results(multi, m), digits=3)
        w.columns = [f"{env}: {m.split('/')[-1].replace('assignment_', '')}" for env in w.columns]
        parts.append(w)
    frame = pd.concat(parts, axis=1)
    order = list(frame.columns)  # per score, every env; shown per env, every score (a stable sort by env)
    return frame[sorted(order, key=lambda c: c.split(":")[0])]


# an iteration's phases as workers/runtime/driver.py's PhaseClock times them, in the loop's order
PHASES = names.ITERATION_PHASES
WALL = "iteration (wall)"  # time/iteration_s in the table (its index may be the iteration number)


def phase_times(history: pd.DataFrame, runs: pd.DataFrame) -> pd.DataFrame:
    """Where the time went, in seconds: for one run a row per iteration, for several a row per env and
    variant (the mean over its runs of the mean over their iterations); a column per phase that was timed
    (``time/<phase>_s``), their sum, ``time/iteration_s`` (``WALL``) and the difference (the loop's bookkeeping
    between phases), then what a run spends once: ``setup`` (actors started), ``references`` and
    ``finish`` (final model, export, video). Empty for runs that logged no phases (older runs)."""
    cols = [names.seconds(p) for p in PHASES if names.seconds(p) in history]
    if not cols or names.ITERATION_S not in history:
        return pd.DataFrame()
    h = history.dropna(subset=cols[:1]).copy()
    h["phases"] = h[cols].fillna(0.0).sum(axis=1)
    h["difference"] = h[names.ITERATION_S] - h["phases"]
    per_iter = [*cols, "phases", names.ITERATION_S, "difference"]
    once = runs.set_index("run_id")[[c for c in (names.SETUP_S, names.REFERENCES_S, names.FINISH_S) if c in runs]]
    rename = {c: c[len(names.TIME):-len("_s")] if c.startswith(names.TIME) else c for c in [*per_iter, *once.columns]}
    rename.update({"phases": "sum of phases", names.ITERATION_S: WALL})
    if h["run_id"].nunique() == 1:
        out = h.set_index("iteration")[per_iter]
        for c in once.columns:
            out[c] = np.nan
            out.loc[out.index[0] if c != names.FINISH_S else out.index[-1], c] = once[c].iloc[0]
        return out.rename(columns=rename).round(2)
    per_run = h.groupby("run_id")[per_iter].mean().join(once)
    labels = runs.set_index("run_id")[["env", "variant"]]
    out = per_run.join(labels).groupby(["env", "variant"], sort=False).mean()
    return out.rename(columns=rename).round(2)


# ----- data scaling (the study-scaling sweep: one method at several amounts of training data) ---------
def _scale_of(runs: pd.DataFrame) -> pd.Series:
    """Each run's amount of training data: its final ``env_steps`` (training transitions), by run id."""
    return runs.set_index("run_id")["env_steps"]


def scaled_envs(runs: pd.DataFrame) -> list[str]:
    """The envs where some method ran at two or more amounts of training data, as the config set them
    (``data_amount``; the final ``env_steps`` for a frame without those keys): episodes that end early give
    one config's seeds different env_steps (CartPole), which is no scaling."""
    if any(k in runs for k in DATA_KEYS):
        n = runs.assign(_data=data_amount(runs)).groupby(["env", "method"])["_data"].nunique()
    else:  # a frame without the config's data keys: the env_steps alone say it
        n = runs.groupby(["env", "method"])["env_steps"].nunique()
    return env_order(sorted({env for (env, _), k in n.items() if k >= 2}))


def scaling_metrics(runs: pd.DataFrame) -> list[str]:
    """What the scaling curve reads, of what the runs logged: per test group the return, the normalized
    return and the shared-episode model errors (median over dimensions first, then the mean), the mean
    over groups, and the assignment's NMI ratio."""
    def numbers(pattern: str) -> list[int]:
        return sorted({int(m.group(1)) for m in (re.match(pattern, c) for c in runs.columns) if m})

    groups = numbers(names.group_pattern("return"))
    errors = [names.model_error(k, "", kind, median) for kind in (names.REFERENCE, names.RANDOM)
              for k in numbers(names.model_error_pattern(kind=names.REFERENCE, median=None, groups=True))
              for median in (True, False)]
    keys = [names.group(g, key) for g in groups for key in ("return", "normalized_return", *errors)]
    keys += [TEST_RETURN, names.NORMALIZED_RETURN, names.ASSIGNMENT_NMI_RATIO]
    return [k for k in keys if k in runs and runs[k].notna().any()]


def _with_heads_only(runs: pd.DataFrame) -> pd.DataFrame:
    """The NMI ratio kept for models with several heads: runs logged before 2026-12-23 logged a one-head
    model's as 1 (rounding over rounding), which says nothing of specialization."""
    if names.ASSIGNMENT_NMI_RATIO not in runs or "model.num_heads" not in runs:
        return runs
    out = runs.copy()
    out.loc[~(pd.to_numeric(out["model.num_heads"], errors="coerce") > 1), names.ASSIGNMENT_NMI_RATIO] = float("nan")
    return out


def scaling(runs: pd.DataFrame) -> pd.DataFrame:
    """The final value of each ``scaling_metrics`` per env, method and amount of training data (the
    runs' final env_steps), mean and sample std over seeds (ddof 1). Long: env, method, env_steps, metric, mean,
    std, seeds; envs where no method ran at two amounts are left out."""
    cols = ["env", "method", "env_steps", "metric", "mean", "std", "seeds"]
    envs = scaled_envs(runs)
    if not envs:
        return pd.DataFrame(columns=cols)
    r = _with_heads_only(runs[runs["env"].isin(envs)])
    parts = []
    for metric in scaling_metrics(r):
        g = r.groupby(["env", "method", "env_steps"])[metric]
        parts.append(pd.DataFrame({"mean": g.mean(), "std": g.std(ddof=DDOF), "seeds": g.count()})
                     .reset_index().assign(metric=metric))
    out = pd.concat(parts, ignore_index=True).dropna(subset=["mean"])
    out["_e"], out["_m"] = out["env"].map(envs.index), out["method"].map(method_rank)
    return out.sort_values(["_e", "_m", "env_steps"], kind="stable")[cols].reset_index(drop=True)


def scaling_paired(runs: pd.DataFrame, history: pd.DataFrame, reference: str = "pets") -> pd.DataFrame:
    """T-MCL minus ``reference`` per env, amount of data, seed and iteration, on every test group's return
    and on their mean (``test/return``): the paired differences the scaling study's criteria read. Long:
    env, env_steps, seed, iteration, metric, reference (its method), tmcl, baseline (its value), diff."""
    cols = ["env", "env_steps", "seed", "iteration", "metric", "reference", "tmcl", "baseline", "diff"]
    envs = scaled_envs(runs)
    if not envs or history.empty:
        return pd.DataFrame(columns=cols)
    h = history[history["env"].isin(envs) & history["method"].isin(["tmcl", reference])].copy()
    h["scale"] = h["run_id"].map(_scale_of(runs))
    metrics = [c for c in h.columns if re.match(names.group_pattern("return"), c)] + [TEST_RETURN]
    rows = []
    for metric in [m for m in metrics if m in h]:
        wide = h.pivot_table(index=["env", "scale", "seed", "iteration"], columns="method", values=metric)
        if "tmcl" not in wide or reference not in wide:
            continue
        wide = wide.dropna(subset=["tmcl", reference]).reset_index()
        rows.append(pd.DataFrame({"env": wide["env"], "env_steps": wide["scale"], "seed": wide["seed"],
                                  "iteration": wide["iteration"], "metric": metric, "reference": reference,
                                  "tmcl": wide["tmcl"], "baseline": wide[reference],
                                  "diff": wide["tmcl"] - wide[reference]}))
    if not rows:
        return pd.DataFrame(columns=cols)
    return pd.concat(rows, ignore_index=True)[cols]


def scaling_wide(long: pd.DataFrame, env: str) -> pd.DataFrame:
    """One env's ``scaling`` in short: rows (method, training transitions), columns per test group the
    return and the shared-episode (exact-dynamics episodes) median model errors, then the mean return and
    normalized return over groups and the NMI ratio; cells "mean ± std" (every metric: scaling.csv)."""
    e = long[long["env"] == env]
    if e.empty:
        return pd.DataFrame()
    shown: dict[str, str] = {}
    for metric in dict.fromkeys(e["metric"]):
        m = re.match(names.group_pattern(r"(return|reference/model_error_(\d+)_median)"), metric)
        if m:
            shown[metric] = f"g{m.group(1)} " + ("return" if m.group(2) == "return" else f"{m.group(3)}-step error")
    shown.update({k: v for k, v in ((TEST_RETURN, "return"), (names.NORMALIZED_RETURN, "normalized"),
                                    (names.ASSIGNMENT_NMI_RATIO, "NMI ratio")) if k in set(e["metric"])})
    e = e[e["metric"].isin(shown)]
    digits = {k: 1 if k.endswith("return") and "normalized" not in k else 2 for k in shown}
    rows: dict[tuple[str, int], dict[str, str]] = {}
    for _, r in e.iterrows():
        d = digits[r["metric"]]
        text = f"{r['mean']:.{d}f}" + (f" ± {r['std']:.{d}f}" if r["seeds"] > 1 else "")
        rows.setdefault((method_title(r["method"]), int(r["env_steps"])), {})[shown[r["metric"]]] = text
    frame = pd.DataFrame.from_dict(rows, orient="index").reindex(columns=list(shown.values()))
    frame.index = pd.MultiIndex.from_tuples(frame.index, names=["method", "transitions"])
    return frame.fillna("–")
