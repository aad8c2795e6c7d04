"""The report of a selection of runs: OUT_DIR/report.html (self-contained: images as data URIs), and
beside it every figure (PNG) and table (CSV, markdown); a sweep's report is also logged as artifacts
``report/...`` of the sweep's parent run."""

from __future__ import annotations

import base64
import dataclasses
import html
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from tmcl import envs as tenvs
from tmcl import metric_names as mn
from workers.infra.tracking import masked

from . import context, figures, output, selection, tables
from .load import (
    DATA_KEYS,
    PARAMS_OF_INTEREST,
    SHARED_CONFIGS,
    SOURCE_TAGS,
    CsvRunSet,
    RunSet,
    SelectionError,
    from_csv,
    select,
)

# (file, heading, caption) of every figure the report can hold, in the paper's order
FIGURES = {
    "unseen_returns": ("Returns on unseen environments (paper Fig. 3)",
                       "Mean (line) and sample std (band) over seeds of the average return on the test groups; "
                       "the dotted line and dot mark the final value. Grey dashed: uniformly random actions; "
                       "black dash-dotted: MPC with the true dynamics and the same planner (the torch physics, "
                       "or on MuJoCo the simulator itself), the ceiling of a perfect model."),
    "model_error": ("Model error on unseen and training dynamics",
                    "k-step open-loop prediction error of each iteration's model, heads chosen as the planner "
                    "chooses them: squared error per dimension over the variance of the dimension's one-step "
                    "change in random episodes on the training parameters (1 = a typical step's change; "
                    "run.error_scale), the median over dimensions (`tmcl report --error-summary mean`: the "
                    "mean, which a few drifting dimensions dominate), then the mean over test groups. Solid: on the episodes of MPC with "
                    "the exact dynamics, the same for every method of a seed (the model-level comparison); "
                    "dotted: on each method's own evaluation episodes (a better controller visits harder "
                    "states); dashed: on the training parameters. Mean over seeds, band: the seeds' range."),
    "train_returns": ("Returns on training environments",
                      "Average return of the training episodes collected in each iteration, mean and sample std over seeds."),
    "assignment": ("Assignment of training trajectories to heads (paper Figs. 4-5)",
                   "Each member's fraction of each training parameter's windows assigned to each head in the "
                   "final iteration (heads carry no identity across members); over several seeds, each seed's "
                   "heads are aligned to the first seed's same member by an optimal matching "
                   "(linear_sum_assignment) and the cells show mean ± sample std."),
    "method_ablations": ("Method ablations (paper Fig. 6 a-c)",
                         "Final unseen-env return: mean and sample std over seeds (squares and error bars), single seeds (dots)."),
    "hyperparameter_ablations": ("Hyperparameter ablations (paper Fig. 7)",
                                 "Final unseen-env return vs the number of heads H, the T-MCL horizon M and the "
                                 "selection horizon N, over runs whose configs differ only in that key."),
    "phase_times": ("Where the time goes",
                    "Seconds per iteration in each phase (workers/runtime/driver.py): collecting the training episodes, "
                    "fitting the model, evaluating on the test groups (planning, and the model errors on those "
                    "episodes), the model errors on the shared episodes, the assignment scores, the checkpoint, "
                    "logging to MLflow; the black tick is the iteration's measured wall time (the difference is "
                    "the loop's own bookkeeping). For one run a bar per iteration, else per env and variant "
                    "(mean over runs and iterations); times.csv and times.md have the numbers, with what a run "
                    "spends once (set-up, references, finish)."),
    "scaling": ("Against the amount of training data",
                "Each method's final values against its runs' training transitions (log scale): mean (marker) "
                "and sample std (bar) over seeds. Top: the unseen-env return per test group and over groups, and the "
                "assignment's NMI over the most these heads allow (methods with heads). Bottom: the k-step "
                "open-loop model error on the shared episodes of MPC with the exact dynamics, median over "
                "dimensions, per test group (scaling.csv has every number, the means over dimensions too)."),
    "context": ("Context vectors on unseen environments (paper Fig. 6d)",
                "Member 0's context vector at each step of random-action test-group episodes (each group's "
                "parameters in turn, the same number of episodes each), embedded in 2-D by t-SNE "
                "(scikit-learn, seed 0) as in the paper, coloured by the true parameter; the run: T-MCL's "
                "first seed at the largest amount of training data (else a run with a context)."),
}


@dataclass
class Report:
    out_dir: Path
    html: Path
    figures: list[Path]
    results: pd.DataFrame  # long: variant, method, env, mean, std, seeds
    results_markdown: str  # the paper's layout: rows methods, columns envs
    notes: list[str] = field(default_factory=list)  # figures left out, and why
    logged_to: str | None = None  # the sweep parent run the report was logged to


def report(
    out_dir: str | Path,
    tracking_uri: str | None = None,
    experiment: str | None = None,
    sweep: str | None = None,
    run_ids: Sequence[str] | None = None,
    context_episodes: int = 4,
    echo: Callable[[str], None] = print,
    log_to: str | None = None,
    error_summary: str = "median",
    paired_iterations: tuple[int, int] | None = None,
    csv_folder: str | Path | None = None,
    criteria_file: str | Path | None = None,
    force: bool = False,
) -> Report:
    """Select the runs, write the report, and log it as artifacts ``report/`` of run ``log_to`` (a run of
    the same store, checked before anything is made), else of the sweep's parent run when given a sweep.
    ``error_summary``: the model errors' summary over dimensions drawn and listed first, "median" or
    "mean" (the tables hold both). ``paired_iterations``: the paired table's window (a, b), each run's
    metric averaged over iterations a..b inclusive (None: the final iteration). ``csv_folder``: instead of
    selecting runs in a store, rebuild the report of an earlier one from the CSV files it wrote
    (``load.from_csv``; figures that need the store's artifacts are kept from that folder, not redrawn).
    ``criteria_file``: a study's criteria (``dashboards.criteria``), read before anything is made; their
    verdicts go into criteria.md, criteria.csv and the top of report.html. ``force``: replace files of the
    report's names in ``out_dir`` that no report of this tool wrote there (``dashboards.output``: never a
    link)."""
    if error_summary not in ERROR_SUMMARIES:
        raise ValueError(f"error_summary={error_summary!r}: use one of {', '.join(ERROR_SUMMARIES)}")
    from tmcl.durable import make_output_dir, remove_if_empty

    from . import criteria as crit

    fixed = crit.load(criteria_file) if criteria_file is not None else None  # a bad file refused first
    created = make_output_dir(out_dir, "the output directory", "pick another --out")
    out = Path(out_dir)
    try:
        # the names every report writes looked at before the runs are read; the others once made
        output.check(out, output.ALWAYS, output.earlier(out, force), force)
        echo("[report] selecting runs")
        if csv_folder is not None:
            if log_to is not None:
                raise SelectionError("--log-to-run needs the runs' store: a report rebuilt from CSV logs nowhere")
            rs = from_csv(csv_folder)
        else:
            rs = select(tracking_uri, experiment, sweep, run_ids)
        if log_to is not None:
            check_run(rs, log_to)
    except BaseException:
        remove_if_empty(created)  # nothing to report: no empty directory left
        raise
    import tempfile

    # made in a folder of its own, then written into out_dir (never through a link, never over a file no report
    # wrote: dashboards.output): what is logged to MLflow is the report's own files, never anything else that
    # out_dir holds
    with tempfile.TemporaryDirectory(prefix="tmcl-report-") as tmp:
        made = build(rs, tmp, context_episodes, echo, error_summary, paired_iterations, fixed)
        known = output.earlier(out, force)
        output.check(out, [f.name for f in Path(tmp).iterdir()], known, force)
        output.write(Path(tmp), out, known)
        target = log_to or (rs.parent.info.run_id if rs.parent is not None else None)
        if target is not None:
            echo(f"[report] logging the report to run {target}")
            rs.log_report(tmp, target)
    rep = dataclasses.replace(made, out_dir=out, html=out / made.html.name,
                              figures=[out / f.name for f in made.figures], logged_to=target)
    echo(f"[report] in {out}")
    return rep


def check_run(rs: RunSet, run_id: str) -> None:
    """``--log-to-run``: a run of the report's store, else SelectionError."""
    from mlflow.exceptions import MlflowException

    try:
        rs.client.get_run(run_id)
    except MlflowException:
        raise SelectionError(f"--log-to-run {run_id}: no such run in {masked(rs.tracking_uri)}") from None


# the model errors' summaries over dimensions, by the suffix of their metric names: the median is the
# primary one (a few drifting dimensions dominate the mean), the mean listed beside it
ERROR_SUMMARIES = {"median": "_median", "mean": ""}


def build(rs: RunSet | CsvRunSet, out_dir: str | Path, context_episodes: int = 4,
          echo: Callable[[str], None] = print, error_summary: str = "median",
          paired_iterations: tuple[int, int] | None = None, fixed=None) -> Report:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = len(rs.run_ids)
    where = f"{rs.folder}'s CSV files" if isinstance(rs, CsvRunSet) else masked(rs.tracking_uri)
    echo(f"[report] 1/6 loading the metrics of {n} run(s) from {where}")
    history, runs = rs.history, rs.runs
    history.to_csv(out / "history.csv", index=False)
    runs.to_csv(out / "runs.csv", index=False)

    echo("[report] 2/6 results table")
    long = tables.results(runs)
    wide = tables.results_wide(long)
    long.to_csv(out / "results.csv", index=False)
    table_md = tables.markdown(wide)
    normalized = None
    if mn.NORMALIZED_RETURN in runs and runs[mn.NORMALIZED_RETURN].notna().any():
        norm_long = tables.results(runs, mn.NORMALIZED_RETURN)
        norm_long.to_csv(out / "results_normalized.csv", index=False)
        normalized = tables.results_wide(norm_long, digits=2)
        table_md = tables.markdown(tables.side_by_side(wide, normalized, "normalized"))
    (out / "results.md").write_text(table_md)
    params = {r: rs.params(r) for r in rs.run_ids}
    names = dict(zip(runs["run_id"], runs["run_name"], strict=True))
    diff, common = tables.config_diff(params, names)
    diff.to_csv(out / "configs.csv")
    pd.DataFrame({"value": common}).rename_axis("key").to_csv(out / SHARED_CONFIGS)

    made: list[tuple[str, Path]] = []  # (figure kind, file)
    notes: list[str] = []

    def save(kind: str, fig, name: str | None = None) -> None:
        path = out / f"{name or kind}.png"
        figures.save(fig, path)
        made.append((kind, path))

    echo("[report] 3/6 learning curves and model errors")
    refs = tables.references(runs)
    for kind, metric, ylabel, title in (
        ("unseen_returns", mn.TEST_RETURN, "unseen-env return", "Unseen environments (test groups)"),
        ("train_returns", mn.TRAIN_RETURN, "training return", "Training environments"),
    ):
        if metric in history and history[metric].notna().any():
            save(kind, figures.learning_curves(history, metric, ylabel, title,
                                               refs if kind == "unseen_returns" else None))
        else:
            notes.append(f"{FIGURES[kind][0]}: no run logged {metric} (run.eval_episodes = 0?)")
    steps = model_error_steps(history)
    stats = [ERROR_SUMMARIES[error_summary]] + [v for k, v in ERROR_SUMMARIES.items() if k != error_summary]
    if steps:
        save("model_error", figures.model_errors(history, steps, stats[0]))
    else:
        notes.append(f"{FIGURES['model_error'][0]}: no run logged test/model_error_<k> (run.model_error_steps = []?)")
    groups = tables.group_results(runs)
    groups.to_csv(out / "groups.csv", index=False)
    group_md = {env: tables.group_table(groups, env, ["return", "normalized_return",
                                                       *[f"model_error_{k}{stat}" for k in steps for stat in stats]],
                                        {"return": 1, "normalized_return": 2})
                for env in tables.env_order(runs["env"].unique())}
    (out / "groups.md").write_text("".join(f"### {env}\n\n" + tables.markdown(t) + "\n"
                                           for env, t in group_md.items() if not t.empty))
    # the model-level comparison: the errors on the episodes every method of a seed shares
    shared = [f"{kind}/model_error_{k}{stat}" for kind in ("reference", "random") for k in steps for stat in stats]
    error_md = {env: tables.group_table(groups, env, shared, {}) for env in tables.env_order(runs["env"].unique())}
    error_md = {env: t for env, t in error_md.items() if not t.empty}
    if error_md:
        (out / "model_errors.md").write_text("".join(f"### {env}\n\n" + tables.markdown(t) + "\n"
                                                     for env, t in error_md.items()))
    scale = tables.scaling(runs)
    scaling_md: dict[str, pd.DataFrame] = {}
    if not scale.empty:
        scale.to_csv(out / "scaling.csv", index=False)
        pd.concat([tables.scaling_paired(runs, history, ref) for ref in ("pets", "cadm")]).to_csv(
            out / "scaling_paired.csv", index=False)
        envs = tables.scaled_envs(runs)
        for env in envs:
            titles = {g: f"g{g} {tuple(p)}" for g, p in enumerate(tenvs.spec(env).test_groups)}
            fig = figures.scaling(scale, env, titles)
            if fig is not None:
                save("scaling", fig, "scaling" if len(envs) == 1 else f"scaling_{env}")
            scaling_md[env] = tables.scaling_wide(scale, env)
        (out / "scaling.md").write_text("".join(f"### {env}\n\n" + tables.markdown(t) + "\n"
                                                for env, t in scaling_md.items() if not t.empty))
    else:
        notes.append(f"{FIGURES['scaling'][0]}: needs runs of one method at two or more amounts of training "
                     "data (the `study-scaling` sweep)")
    scores = tables.assignment_scores(runs)
    if not scores.empty:
        scores.to_csv(out / "assignment_scores.csv")
    pairs_wide = write_paired(runs, history, out, paired_iterations)

    times = tables.phase_times(history, runs)
    if not times.empty:
        times.to_csv(out / "times.csv")
        (out / "times.md").write_text(tables.markdown(times))
        save("phase_times", figures.phase_times(times, "Seconds per iteration, by phase"))
    else:
        notes.append(f"{FIGURES['phase_times'][0]}: no run logged its phases (time/<phase>_s: runs before they were)")

    echo("[report] 4/6 assignment tables")
    for env in tables.env_order(runs["env"].unique()):
        if not rs.has_artifacts:
            _keep_earlier(rs, out, "assignment", f"assignment_{env}", made, notes)
            continue
        panels = _assignment_panels(rs, runs[runs["env"] == env])
        if panels:
            save("assignment", figures.assignment_tables(panels, f"{env}: windows per head"),
                 f"assignment_{env}")
        else:
            notes.append(f"assignment tables of {env}: no run with several heads trained by the oracle loss")

    selection_html = _head_selection(rs, runs, history, out, paired_iterations, notes)
    criteria_html = _criteria(fixed, history, out) if fixed is not None else []

    echo("[report] 5/6 ablations")
    fig = figures.method_ablations(runs)
    if fig is not None:
        save("method_ablations", fig)
    else:
        notes.append("method ablations (Fig. 6 a-c): needs two of the methods of a panel, e.g. tmcl and "
                     "tmcl_non_adaptive (the `compare` sweep runs them all)")
    ablations = {k: tables.ablation_runs(runs, params, k) for k in tables.ABLATION_KEYS}
    fig = figures.hyperparameter_ablations(ablations)
    if fig is not None:
        save("hyperparameter_ablations", fig)
    else:
        notes.append("hyperparameter ablations (Fig. 7): needs runs whose configs differ only in H, M or N "
                     "(the `ablate-heads`, `ablate-segment`, `ablate-selection` sweeps)")

    echo("[report] 6/6 context vectors on test environments")
    for env in tables.env_order(runs["env"].unique()):
        pick = _context_run(runs[runs["env"] == env])
        if pick is None:
            notes.append(f"context vectors of {env}: no run with a context encoder")
            continue
        if not rs.has_artifacts:
            _keep_earlier(rs, out, "context", f"context_{env}", made, notes,
                          f"it shows the run its title names; this report would draw {pick['run_name']}")
            continue
        model = rs.model(pick["run_id"])
        if model is None:
            notes.append(f"context vectors of {env}: run {pick['run_name']} has no model/model.pt")
            continue
        feats = context.context_features(model, env, context_episodes, seed=0)
        points, labels = context.embed(feats, "tsne")
        points.to_csv(out / f"context_{env}.csv", index=False)
        save("context", figures.context_embedding(points, tenvs.spec(env).param_name,
                                                  f"{pick['run_name']}: member 0", labels), f"context_{env}")

    path = out / "report.html"
    path.write_text(_html(rs, runs, wide, diff, common, made, notes, normalized, group_md, scores, pairs_wide,
                          error_md, times, scaling_md, paired_iterations, selection_html, criteria_html))
    echo(f"[report] wrote report.html ({len(made)} figures)")
    return Report(out, path, [p for _, p in made], long, table_md, notes)


def write_paired(runs: pd.DataFrame, history: pd.DataFrame, out: Path,
                 iterations: tuple[int, int] | None = None) -> dict[str, pd.DataFrame]:
    """paired.csv and paired.md: within each env and amount of data, each variant minus the first on the
    seeds both ran (``tables.paired``), on the unseen return over groups and on each group's, the final
    iteration's or the mean over ``iterations``. Returns the tables per env (empty: nothing to pair)."""
    pairs = tables.paired(runs, history, tables.paired_metrics(runs), iterations)
    if pairs.empty:
        return {}
    pairs.to_csv(out / "paired.csv", index=False)
    wide = tables.paired_wide(pairs)
    (out / "paired.md").write_text(f"Iterations: {tables.window_label(iterations)}; {PAIRED_NOTE}\n\n" + "".join(
        f"### {env}\n\n" + tables.markdown(t) + "\n" for env, t in wide.items()))
    return wide


PAIRED_NOTE = ("per seed the variant minus the reference at the same amount of training data, then the mean, "
               "the sample std (ddof 1) and the 95 % Student t-interval of the mean over seeds (df = seeds - 1), "
               "and on how many seeds the variant is higher")


def _keep_earlier(rs: CsvRunSet, out: Path, kind: str, name: str, made: list[tuple[str, Path]],
                  notes: list[str], why: str = "") -> None:
    """A report rebuilt from CSV cannot draw what needs the store's artifacts: the earlier report's figure
    ``name``.png, where its folder has one, is kept as it was (copied into ``out``) and a note says so."""
    import shutil

    src = rs.folder / f"{name}.png"
    if not src.is_file():
        notes.append(f"{name}: needs the runs' store (artifacts); rebuilt from CSV, it is not drawn")
        return
    if src.resolve() != (out / src.name).resolve():
        shutil.copy2(src, out / src.name)
    made.append((kind, out / src.name))
    notes.append(f"{name}.png: kept from the report made from the store, not redrawn (it needs the runs' "
                 f"artifacts){'; ' + why if why else ''}")


def _criteria(fixed, history: pd.DataFrame, out: Path) -> list[str]:
    """The study's criteria read from the runs (``dashboards.criteria``): criteria.csv, criteria.md, and the
    report's HTML for them (each criterion's verdict, then its checks)."""
    from . import criteria as crit

    table = crit.evaluate(fixed, history)
    table.to_csv(out / "criteria.csv", index=False)
    text = crit.markdown(table)
    (out / "criteria.md").write_text(text)
    e = html.escape
    parts = ["<h2>Criteria</h2>",
             "<p class=\"note\">The study's criteria as its file fixed them before the runs, read from the runs: "
             "each check's per-seed values, their mean, sample std and 95 % Student t-interval; a criterion is met "
             "where every check with a verdict holds (<code>criteria.md</code>, <code>criteria.csv</code>).</p>",
             "<ul>"] + [f"<li>({e(i)}) {e(t)}: <b>{e(v)}</b></li>" for i, t, v in crit.summary(table)] + ["</ul>"]
    if not table.empty:
        shown = table[["criterion", "check", "iterations", "expect", "seeds", "per_seed", "mean", "std", "ci_low",
                       "ci_high", "holds", "met"]]
        parts.append(_table(shown.round(4), index=False))
    return parts


def _head_selection(rs: RunSet | CsvRunSet, runs: pd.DataFrame, history: pd.DataFrame, out: Path,
                    iterations: tuple[int, int] | None, notes: list[str]) -> list[str]:
    """Which head planned on the unseen parameters: ``selection_summary.csv`` (each variant's share of
    planning steps on the nearest training parameter's head, over seeds) and, for the run whose context
    vectors are shown (T-MCL's first seed at the largest amount of data), a table per test group of each
    member's share of steps on each head (``selection_<env>.md``, ``selection_<env>.csv``). Returns the
    report's HTML for them, shown after the assignment tables."""
    e = html.escape
    if not any(c.endswith("/" + mn.SELECTION_NEAREST) for c in history.columns):
        notes.append("head selection on unseen parameters: no run logged it (test/group<g>/selection_nearest: "
                     "a family with heads, runs made since it was logged)")
        return []
    summary = selection.summary(runs, history, iterations, ddof=tables.DDOF)
    parts = ["<h2>Head selection on unseen parameters</h2>"]
    if summary.empty:
        parts.append(f"<p class=\"note\">No run with several heads has all of iterations "
                     f"{e(tables.window_label(iterations))}: no summary over seeds; the tables below are each "
                     "run's final iteration.</p>")
    else:
        summary.to_csv(out / "selection_summary.csv", index=False)
        parts += ["<p class=\"note\">The share of (member, planning step) pairs of the test episodes that planned "
                  "with the head the nearest training parameter's windows went to most in that member (1/H: a head "
                  f"drawn at random), at iterations {e(tables.window_label(iterations))} (each run's mean over "
                  f"them), mean ± {tables.STD_NAME} over seeds (<code>selection_summary.csv</code>).</p>",
                  _table(summary.round(3), index=False)]
    for env in tables.env_order(runs["env"].unique()):
        pick = _context_run(runs[(runs["env"] == env) & (runs["model.num_heads"] > 1)])
        found = None if pick is None else rs.selection(pick["run_id"])
        if found is None:
            continue
        found.to_csv(out / f"selection_{env}.csv", index=False)
        per_group = selection.tables(found)
        (out / f"selection_{env}.md").write_text(selection.markdown(per_group, pick["run_name"]))
        parts.append(f"<p class=\"note\"><code>{e(pick['run_name'])}</code>, final iteration: per test group, "
                     "each member's share of planning steps on each head; the nearest training parameter, the head "
                     "its windows went to most in that member (read against its assignment table above) and the "
                     f"share of steps on it (<code>selection_{e(env)}.md</code>).</p>")
        for g, t in per_group.items():
            parts += [f"<h3>{e(env)}, test group {g}</h3>", _table(t)]
    return parts


def _assignment_panels(rs: RunSet, runs: pd.DataFrame):
    """T-MCL next to MCL where both ran, else every variant with several heads trained by the oracle
    loss; a panel per variant and member, averaged over its seeds."""
    multi = runs[(runs["model.num_heads"] > 1) & (runs["train.oracle"] == True)]  # noqa: E712
    variants = [v for v in tables.label_order(multi) if v in ("tmcl", "mcl")] or tables.label_order(multi)
    titles = {v: tables.variant_title(v, m) for v, m in zip(runs["variant"], runs["method"], strict=True)}
    panels = []
    for v in variants:
        found = [t for t in (rs.assignment(r) for r in multi.loc[multi["variant"] == v, "run_id"]) if t is not None]
        for member in sorted(found[0]["member"].unique()) if found else []:
            name = f"{titles[v]},\nmember {member}"
            if len(found) == 1:
                panels.append((f"{name}, 1 seed", tables.member_table(found[0], member), None))
            else:
                mean, std = tables.average_assignments(found, member)
                panels.append((f"{name}, {len(found)} seeds", mean, std))
    return panels


def model_error_steps(history: pd.DataFrame) -> list[int]:
    """The k of every test/model_error_<k> the runs logged."""
    import re

    found = (re.match(mn.model_error_pattern(), c) for c in history.columns)
    return sorted(int(m.group(1)) for m in found if m and history[m.group(0)].notna().any())


def _context_run(runs: pd.DataFrame):
    """The run whose context vectors are shown: of the runs with a context, T-MCL's (by method, whatever
    its variant's label) at the largest amount of training data (the product of the ``DATA_KEYS`` the
    frame has: iterations x episodes per iteration; without them, all its runs count as one amount), its
    plain variant where it ran ablations of itself, its first seed; else any method's with a context."""
    with_ctx = runs[runs["model.context_at"].isin(["input", "heads"])]
    if with_ctx.empty:
        return None
    tmcl = with_ctx[with_ctx["method"] == "tmcl"]
    pool = tmcl if len(tmcl) else with_ctx
    keys = [k for k in DATA_KEYS if k in pool and pool[k].notna().any()]
    if keys:
        amount = pool[keys].apply(pd.to_numeric, errors="coerce").fillna(1).prod(axis=1)
        pool = pool[amount == amount.max()]
    plain = pool[pool["variant"] == pool["method"]]
    pool = plain if len(plain) else pool[pool["variant"] == tables.label_order(pool)[0]]
    return pool.sort_values("seed").iloc[0]


# ----- HTML ----------------------------------------------------------------------------------------
CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; padding: 0 1em; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 2em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0; }
th, td { border: 1px solid #ddd; padding: 0.25em 0.6em; text-align: left; }
th { background: #f4f4f4; } code { background: #f4f4f4; padding: 0 0.2em; }
figure { margin: 1em 0; } figure img { max-width: 100%; } figcaption { font-size: 0.85em; color: #555; }
.note { color: #777; font-size: 0.85em; } .wide { overflow-x: auto; }
"""


def _table(frame: pd.DataFrame, index: bool = True) -> str:
    if index:  # the index as an ordinary first column: one header row
        frame, index = frame.reset_index(), False
    return '<div class="wide">' + frame.to_html(index=index, escape=True, border=0, na_rep="–") + "</div>"


def _img(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" alt="{html.escape(path.stem)}">'


def _html(rs: RunSet | CsvRunSet, runs: pd.DataFrame, wide: pd.DataFrame, diff: pd.DataFrame, common: dict[str, str],
          made: list[tuple[str, Path]], notes: list[str], normalized: pd.DataFrame | None = None,
          groups: dict[str, pd.DataFrame] | None = None, scores: pd.DataFrame | None = None,
          pairs: dict[str, pd.DataFrame] | None = None, errors: dict[str, pd.DataFrame] | None = None,
          times: pd.DataFrame | None = None, scaling: dict[str, pd.DataFrame] | None = None,
          paired_iterations: tuple[int, int] | None = None, selection_html: Sequence[str] = (),
          criteria_html: Sequence[str] = ()) -> str:
    e = html.escape
    what = {"experiment": lambda: f"experiment <code>{e(rs.label)}</code>",
            "sweep": lambda: f"sweep <code>{e(rs.label)}</code> (parent run "
                             f"<code>{e(rs.parent.info.run_id) if rs.parent else ''}</code>)",
            "runs": lambda: "the runs given",
            # only a report rebuilt from CSV has a folder
            "csv": lambda: f"the runs of the report <code>{e(rs.label)}</code>, rebuilt from its CSV files "
                           f"(<code>{e(str(rs.folder))}</code>: history.csv, runs.csv, configs.csv) without the store",
            }[rs.source]()
    store = (f"tracking URI <code>{e(masked(rs.tracking_uri))}</code>" if rs.source != "csv" else
             f"tracking URI of the report that wrote them <code>{e(rs.tracking_uri or 'unknown')}</code>")
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>T-MCL report: {e(rs.label)}</title><style>{CSS}</style></head><body>",
        f"<h1>T-MCL report: {e(rs.label)}</h1>",
        f"<p>{what}: {len(runs)} run(s), envs {e(', '.join(tables.env_order(runs['env'].unique())))}, "
        f"{store}, made {e(time.strftime('%Y-%m-%d %H:%M:%S'))}.</p>",
        f"<p class=\"note\">Every ± and spread over seeds in this report is the <b>{tables.STD_NAME}</b> (ddof = "
        f"{tables.DDOF}: n - 1 in the denominator); paired differences are taken per seed, within one amount of "
        "training data, with a 95 % Student t-interval.</p>",
    ]
    if rs.skipped:
        parts.append(f"<p class=\"note\">Left out (not finished): {e(', '.join(rs.skipped))}.</p>")
    parts += list(criteria_html)
    parts += ["<h2>Results</h2>",
              "<p>Final unseen-env return (mean over the test groups, last iteration): mean ± sample std over "
              "seeds (ddof 1), n = seeds. Also in <code>results.md</code> and <code>results.csv</code>.</p>",
              _table(wide if normalized is None else tables.side_by_side(wide, normalized, "normalized"))]
    if normalized is not None:
        parts += ["<p>Next to each env's return, its normalized return: (R - random) / (true dynamics - random) "
                  "per test group, then the mean over groups; 0 is uniformly random actions, 1 MPC with the env's "
                  "exact physics and the same planner (<code>results_normalized.csv</code>).</p>"]
    parts += _paired_html(pairs or {}, paired_iterations)
    for env, table in (groups or {}).items():
        if not table.empty:
            parts += [f"<h3>{e(env)} per test group</h3>",
                      "<p class=\"note\">Final return, normalized return and k-step model error per test "
                      "group (g0, g1 ...; mean ± sample std over seeds), with the group's reference returns "
                      "(<code>groups.csv</code>, <code>groups.md</code>). The model error here is each method's "
                      "own evaluation episodes': those differ between methods.</p>", _table(table)]
    for env, table in (errors or {}).items():
        parts += [f"<h3>{e(env)}: model error on shared episodes</h3>",
                  "<p class=\"note\">The model-level comparison: each final model's k-step open-loop error on the "
                  "episodes every method of a seed shares, those of MPC with the exact dynamics "
                  "(<code>reference/</code>: states a good controller visits) and of random actions "
                  "(<code>random/</code>); the median over dimensions of MSE / scale² (<code>_median</code>) and "
                  "beside it the mean over dimensions; mean ± sample std over seeds (<code>model_errors.md</code>).</p>",
                  _table(table)]
    for env, table in (scaling or {}).items():
        if not table.empty:
            parts += [f"<h3>{e(env)} against the amount of training data</h3>",
                      "<p class=\"note\">Final values per method and amount of training data (training "
                      "transitions), mean ± sample std over seeds: returns and normalized returns per test group, the "
                      "shared-episode model errors (median over dimensions, then the mean), the NMI ratio "
                      "(<code>scaling.csv</code>, <code>scaling.md</code>; T-MCL minus PETS and CaDM per seed and "
                      "iteration: <code>scaling_paired.csv</code>).</p>", _table(table)]
    if times is not None and not times.empty:
        parts += ["<h3>Where the time goes</h3>",
                  "<p class=\"note\">Seconds per iteration and phase (<code>time/&lt;phase&gt;_s</code>), their "
                  "sum, the iteration's measured time (<code>time/iteration_s</code>) and the difference; then what "
                  "a run spends once: starting its actors (<code>setup</code>), the references (random actions "
                  "and MPC with the exact physics, cached across runs: <code>references</code>) and the final "
                  "model, its export and video (<code>finish</code>) (<code>times.csv</code>, "
                  "<code>times.md</code>).</p>", _table(times)]
    if scores is not None and not scores.empty:
        parts += ["<h3>Assignment scores</h3>",
                  "<p class=\"note\">Final NMI and purity of the assignment tables (mean over members), next "
                  "to the most any assignment of those windows to the heads could reach (with fewer heads "
                  "than training parameters 1 is impossible) (<code>assignment_scores.csv</code>).</p>",
                  _table(scores)]
    shown = set()
    for i, (kind, path) in enumerate(made):
        if kind not in shown:
            heading, caption = FIGURES[kind]
            parts += [f"<h2>{e(heading)}</h2>", f"<p class=\"note\">{e(caption)}</p>"]
            shown.add(kind)
        parts.append(f"<figure>{_img(path)}<figcaption>{e(path.name)}</figcaption></figure>")
        if kind == "assignment" and (i + 1 == len(made) or made[i + 1][0] != "assignment"):
            parts += list(selection_html)  # beside the assignment tables it is read against
    if selection_html and "assignment" not in shown:
        parts += list(selection_html)
    if notes:
        parts += ["<h2>Figures left out</h2>", "<ul>"] + [f"<li>{e(n)}</li>" for n in notes] + ["</ul>"]
    parts += ["<h2>Configs compared</h2>",
              f"<p>The config keys whose value differs between the runs ({diff.shape[1]} of "
              f"{diff.shape[1] + len(common)}); also in <code>configs.csv</code>.</p>", _table(diff)]
    parts.append("<details><summary>The keys all runs share</summary>"
                 + _table(pd.DataFrame({"value": common}).rename_axis("key")) + "</details>")
    parts += ["<h2>Runs</h2>", _runs_section(rs, runs), "</body></html>"]
    return "\n".join(parts)


def _paired_html(pairs: dict[str, pd.DataFrame], iterations: tuple[int, int] | None) -> list[str]:
    if not pairs:
        return []
    which = ("the final iteration's" if iterations is None else
             f"each run's mean over iterations {tables.window_label(iterations)}")
    parts = ["<h3>Paired by seed</h3>",
             "<p class=\"note\">Per env and amount of training data (never across amounts), each variant against the "
             f"first there (T-MCL in a comparison), on the seeds both ran: {which} unseen-env return (over groups, and "
             "per group), " + html.escape(PAIRED_NOTE) + "; and each one's planning time per action (median over a "
             "run's iterations, mean over seeds) with the speed-up, the first's time over the variant's: what the runs "
             "saw, beside whatever ran with them (<code>paired.csv</code> has every number, <code>paired.md</code>; "
             "<code>tmcl report --paired-iterations A-B</code> averages over a window).</p>"]
    for env, table in pairs.items():
        parts += [f"<h4>{html.escape(env)}</h4>", _table(table)]
    return parts


def _runs_section(rs: RunSet | CsvRunSet, runs: pd.DataFrame) -> str:
    e = html.escape
    cols = ["run_name", "run_id", "env", "method", "seed", "variant", *PARAMS_OF_INTEREST, "iterations",
            "env_steps", mn.TEST_RETURN, mn.TRAIN_RETURN, "commit", *SOURCE_TAGS]
    shown = runs[[c for c in cols if c in runs.columns]].copy()
    if rs.source == "csv":
        head = ("<p>The runs as the earlier report's runs.csv lists them; their ids are those of the store it read "
                "(not at hand when this report was made).</p>")
        table = _table(shown, index=False)
    elif rs.ui_command is None:
        shown["MLflow"] = [f'<a href="{e(rs.run_url(r))}">open</a>' for r in runs["run_id"]]
        head = f"<p>Each run's page on the MLflow server <code>{e(masked(rs.tracking_uri))}</code>:</p>"
        table = '<div class="wide">' + shown.to_html(
            index=False, escape=False, border=0, na_rep="–",
            formatters={c: (lambda v: e(str(v))) for c in shown.columns if c != "MLflow"}) + "</div>"
    else:
        head = (f"<p>Browse them with <code>{e(rs.ui_command)}</code> and open the run ids below "
                "(experiment → run).</p>")
        table = _table(shown, index=False)
    return head + table
