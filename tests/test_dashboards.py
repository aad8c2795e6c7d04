"""Dashboards on real runs: a smoke `compare` sweep (7 methods x 2 seeds) in a temporary MLflow SQLite
store, made once for the module. Every expected number is computed here from
what MlflowClient returns, not through the loader."""

from __future__ import annotations

import dataclasses
import re
import shlex
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
import pytest

from dashboards import context, report, tables
from dashboards.load import PARAMS_OF_INTEREST, SelectionError, select
from tmcl import envs as tenvs
from tmcl.sweeps import COMPARE_METHODS
from workers.infra.tracking import TrackingError

from runs import tmcl

SEEDS = 2
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """The store, the sweep's parent run id and the sweep command's stdout."""
    d = tmp_path_factory.mktemp("dash")
    uri = f"sqlite:///{d / 'mlflow.db'}"
    # two trials at a time (one CPU each on 2 cores): a smoke trial mostly waits on its actors' start-up
    sweep = tmcl("sweep", "compare", "--env", "pendulum", "--preset", "smoke", "--seeds", str(SEEDS),
                 "--tracking-uri", uri, "--storage-path", "results", "--max-concurrent", "2", cwd=d, timeout=1500)
    assert sweep.returncode == 0, (sweep.stdout + sweep.stderr)[-4000:]
    parent = re.search(r"MLflow parent run: (\w+)", sweep.stdout).group(1)
    return {"dir": d, "uri": uri, "parent": parent, "sweep_out": sweep.stdout, "client": mlflow.MlflowClient(uri)}


@pytest.fixture(scope="module")
def children(store):
    c = store["client"]
    exp = c.get_run(store["parent"]).info.experiment_id
    return c.search_runs([exp], f"tags.`mlflow.parentRunId` = '{store['parent']}'", max_results=100)


@pytest.fixture(scope="module")
def cli_report(store):
    """`tmcl report --sweep ...` exactly as the sweep's summary prints it, with --out in the store dir."""
    line = next(ln for ln in store["sweep_out"].splitlines() if ln.startswith("report: tmcl report --sweep"))
    args = shlex.split(line[len("report: tmcl "):])
    out = store["dir"] / "sweep-report"
    args[args.index("--out") + 1] = str(out)
    proc = tmcl(*args, cwd=store["dir"], timeout=300)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    return proc, out


def final(client, run_id: str, key: str) -> float:
    hist = client.get_metric_history(run_id, key)
    return max(hist, key=lambda m: m.step).value


# ----- loading -----------------------------------------------------------------------------------
@pytest.mark.runtime
def test_history_has_one_row_per_run_and_iteration_with_mlflows_values(store, children):
    rs = select(store["uri"], sweep=store["parent"])
    h, c = rs.history, store["client"]
    assert len(children) == len(COMPARE_METHODS) * SEEDS
    assert set(h["run_id"]) == {r.info.run_id for r in children}
    assert len(h) == len(children) * 2  # smoke: 2 iterations
    assert not [col for col in h.columns if col.startswith("system/")] and "ref/random_return" not in h
    for r in children:
        rows = h[h["run_id"] == r.info.run_id].sort_values("iteration")
        tags = r.data.tags
        assert set(rows["run_name"]) == {r.info.run_name} and set(rows["env"]) == {tags["env"]}
        assert set(rows["method"]) == {tags["method"]} and set(rows["seed"]) == {int(tags["seed"])}
        assert set(rows["variant"]) == {tags["variant"]}
        for key in ("test/return", "train/return", "model/loss", "test/group1/return", "iteration"):
            logged = sorted((m.step, m.value) for m in c.get_metric_history(r.info.run_id, key))
            assert list(rows["env_steps"]) == [step for step, _ in logged]
            assert list(rows[key]) == pytest.approx([value for _, value in logged])
        assert list(rows["iteration"]) == [0, 1] and list(rows["env_steps"]) == [40, 80]


@pytest.mark.runtime
def test_every_method_of_the_sweep_logs_every_standard_metric_at_every_iteration(store, children):
    """The ensemble methods, GrBAL and ReBAL alike: one driver, one set of metrics (plus each family's own)."""
    from test_faults import HEADED, STANDARD

    c = store["client"]
    own = {"grbal": ["model/pre_adaptation", "model/inner_lr", "model/epochs_run"], "rebal": ["model/epochs_run"],
           "pearl": ["model/q", "model/v", "model/policy", "model/kl", "test/explore_steps"]}
    for r in children:
        method = r.data.tags["method"]
        standard = [k for k in STANDARD if method != "pearl" or "model_error" not in k]  # PEARL: no dynamics model
        headed = HEADED if method not in own else []  # GrBAL, ReBAL, PEARL: no heads, no assignment
        for key in standard + headed + own.get(method, []):
            assert sorted(m.step for m in c.get_metric_history(r.info.run_id, key)) == [40, 80], (method, key)
        assert (method in own) == (not [k for k in r.data.metrics if k.startswith("model/assignment")]), method
        assert r.data.params.get("algo") == {"grbal": "grbal", "rebal": "rebal", "pearl": "pearl"}.get(method, "ensemble")


@pytest.mark.runtime
def test_runs_frame_has_final_values_and_params(store, children):
    runs = select(store["uri"], sweep=store["parent"]).runs.set_index("run_id")
    c = store["client"]
    for r in children:
        row, params = runs.loc[r.info.run_id], r.data.params
        assert row["test/return"] == pytest.approx(final(c, r.info.run_id, "test/return"))
        assert row["random_return"] == pytest.approx(r.data.metrics["ref/random_return"])
        assert row["iterations"] == 2 and row["env_steps"] == 80 and row["status"] == "FINISHED"
        assert row["parent_run_id"] == store["parent"]
        # the code that made it, in every report's runs.csv
        assert row["commit"] == r.data.tags["mlflow.source.git.commit"] and len(row["commit"]) == 40
        assert row["git_dirty"] == r.data.tags["tmcl.git_dirty"]
        for key in PARAMS_OF_INTEREST:  # GrBAL and ReBAL read no model or train section: not logged, <NA>
            assert str(row[key]) == params[key] if key in params else pd.isna(row[key]), key
        if "model.num_heads" in params:
            assert isinstance(row["model.num_heads"], int | np.integer)
    assert set(runs.loc[runs["method"] == "pets", "model.num_heads"]) == {1}
    assert set(runs.loc[runs["method"] == "mcl", "train.segment_len"]) == {1}


@pytest.mark.runtime
def test_selecting_by_experiment_and_by_run_ids(store, children):
    # a sweep's experiment holds its parent run too, which is not an experiment run
    by_exp = select(store["uri"], experiment="sweep-compare")
    assert set(by_exp.run_ids) == {r.info.run_id for r in children} and by_exp.source == "experiment"
    assert by_exp.parent is None
    picked = [children[0].info.run_id, children[-1].info.run_id]
    by_ids = select(store["uri"], run_ids=[picked[0], picked[1], picked[0]])
    assert sorted(by_ids.run_ids) == sorted(picked) and set(by_ids.history["run_id"]) == set(picked)


@pytest.mark.runtime
@pytest.mark.parametrize(
    "how, message",
    [
        ({"experiment": "nope"}, "no MLflow experiment named 'nope'"),
        ({"run_ids": ["0123456789abcdef0123456789abcdef"]}, "no run with id '0123456789abcdef0123456789abcdef'"),
        ({"run_ids": ["", " "]}, "no run ids given"),
        ({"experiment": "Default"}, "has no finished tmcl runs"),
        ({"sweep": "PARENT"}, None),
    ],
)
def test_bad_selections_raise_selection_error(store, how, message):
    if "sweep" in how:  # a sweep's trial run is not a sweep
        how = {"sweep": store["client"].search_runs([store["client"].get_run(store["parent"]).info.experiment_id],
                                                   "tags.method = 'tmcl'")[0].info.run_id}
        message = "is not a sweep's parent run"
    with pytest.raises(SelectionError, match=re.escape(message)):
        select(store["uri"], **how)


@pytest.mark.runtime
def test_a_missing_store_is_not_created(tmp_path):
    with pytest.raises(TrackingError, match="no MLflow store"):
        select(f"sqlite:///{tmp_path / 'none.db'}", experiment="tmcl")
    assert not (tmp_path / "none.db").exists()


# an --out that cannot be created: tests/test_bad_inputs.py


@pytest.mark.runtime
@pytest.mark.parametrize(
    "args, message",
    [
        (["--experiment", "nope"], "no MLflow experiment named 'nope'"),
        (["--runs", "feedface"], "no run with id 'feedface'"),
        (["--runs", ","], "no run ids given"),
    ],
)
def test_cli_bad_selection_exits_2_with_the_message(store, args, message):
    out = tmcl("report", *args, "--tracking-uri", store["uri"], "--out", str(store["dir"] / "bad"), cwd=store["dir"],
               timeout=120)
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"tmcl report: error: {message}" in out.stderr and "Traceback" not in out.stderr
    assert not (store["dir"] / "bad").exists()


# ----- the report --------------------------------------------------------------------------------
@pytest.mark.runtime
def test_cli_report_writes_html_and_logs_to_the_sweep_parent(store, cli_report):
    proc, out = cli_report
    html = (out / "report.html").read_text()
    assert html.startswith("<!DOCTYPE html>") and "</html>" in html
    assert "src=\"data:image/png;base64," in html and 'src="http' not in html and 'src="file' not in html
    assert f"mlflow ui --backend-store-uri {store['uri']}" in html
    for r in store["client"].search_runs([store["client"].get_run(store["parent"]).info.experiment_id]):
        if r.info.run_id != store["parent"]:
            assert r.info.run_id in html
    logged = {a.path for a in store["client"].list_artifacts(store["parent"], "report")}
    # the report's own files, not --out's manifest of them (dashboards.output: that folder's bookkeeping)
    from dashboards.output import MANIFEST

    beside = {f"report/{p.name}" for p in out.iterdir() if p.name != MANIFEST}
    assert "report/report.html" in logged and logged == beside
    assert f"logged to the sweep's parent run {store['parent']}" in proc.stdout
    assert "| T-MCL |" in proc.stdout
    # the model-level comparison, on the episodes every method of a seed shares
    errors = (out / "model_errors.md").read_text()
    assert "reference/model_error_1 g0" in errors and "random/model_error_10_median g1" in errors
    assert "model error on shared episodes" in html


@pytest.mark.runtime
def test_the_sweep_logs_its_own_report_and_describes_its_runs(store, children):
    """Without any `tmcl report`: the sweep wrote its report into its directory and logged it to its parent run;
    the parent's and every trial's descriptions name what they are and their returns."""
    line = next(ln for ln in store["sweep_out"].splitlines() if ln.startswith("its report: "))
    html = Path(line[len("its report: "):].split(" (", 1)[0])
    assert html.name == "report.html" and html.is_file() and html.parent.parent.name.startswith("compare-pendulum")
    logged = {a.path for a in store["client"].list_artifacts(store["parent"], "report")}
    assert {"report/report.html", "report/unseen_returns.png", "report/results.csv", "report/results.md",
            "report/times.csv", "report/phase_times.png"} <= logged
    parent = store["client"].get_run(store["parent"])
    note = parent.data.tags["mlflow.note.content"]
    assert note.startswith(f"Sweep **compare** on `pendulum`, preset `smoke`, {SEEDS} seed(s): {len(children)} trials.")
    for r in children:
        text = r.data.tags["mlflow.note.content"]
        assert f"(`{r.data.tags['method']}`) on `pendulum`, preset `smoke`, sweep `compare`" in text, text
        assert f"Unseen-env return (final): **{r.data.metrics['test/return']:.1f}**" in text, text
    means = {v: np.mean([r.data.metrics["test/return"] for r in children if r.data.tags["variant"] == v])
             for v in COMPARE_METHODS}
    assert all(f"{v} {m:.1f} ± " in note for v, m in means.items()), note


@pytest.mark.runtime
def test_every_iterations_phases_add_up_to_its_time(store, children):
    """time/iteration_s is the sum of the phases but for the loop's bookkeeping between them: a few ms, more
    where the process lost the CPU or collected garbage there (0.46 s of 14.1 s once, on a loaded machine);
    set-up, references and the finish are logged once."""
    c = store["client"]
    phases = [f"time/{p}_s" for p in tables.PHASES]
    gaps = []
    for r in children:
        by_step = {}
        for key in [*phases, "time/iteration_s"]:
            for m in c.get_metric_history(r.info.run_id, key):
                by_step.setdefault(m.step, {})[key] = m.value
        assert len(by_step) == int(r.data.params["run.iterations"]), r.info.run_name
        for step, row in by_step.items():
            assert set(row) == {*phases, "time/iteration_s"}, (r.info.run_name, step)
            gaps.append(row["time/iteration_s"] - sum(row[k] for k in phases))
            assert 0 <= gaps[-1] < 0.5 + 0.05 * row["time/iteration_s"], (r.info.run_name, step, row)
        assert {"time/setup_s", "time/references_s", "time/finish_s"} <= set(r.data.metrics)
    assert np.median(gaps) < 0.02, sorted(gaps)


@pytest.mark.runtime
def test_every_figure_is_a_real_png(cli_report):
    _, out = cli_report
    expected = ["unseen_returns", "model_error", "train_returns", "phase_times", "assignment_pendulum",
                "method_ablations", "hyperparameter_ablations", "context_pendulum"]
    html = (out / "report.html").read_text()
    for name in expected:
        data = (out / f"{name}.png").read_bytes()
        assert data[:8] == PNG and len(data) > 10_000, name
        import matplotlib.image

        img = matplotlib.image.imread(out / f"{name}.png")
        assert img.shape[0] > 200 and img.shape[1] > 300 and img.std() > 0.01, name  # drawn, not blank
    assert html.count("data:image/png;base64,") == len(expected)
    # the one figure this store cannot have: its runs share one amount of training data
    left_out = html.split("<h2>Figures left out</h2>")[1].split("</ul>")[0]
    assert left_out.count("<li>") == 1 and "Against the amount of training data: needs runs" in left_out, left_out


@pytest.mark.runtime
def test_results_table_equals_mean_and_std_over_seeds(store, children, cli_report):
    _, out = cli_report
    c = store["client"]
    finals: dict[str, list[float]] = {}
    for r in children:
        finals.setdefault(r.data.tags["method"], []).append(final(c, r.info.run_id, "test/return"))
    table = pd.read_csv(out / "results.csv")
    assert list(table["method"]) == list(COMPARE_METHODS)  # the paper's row order
    md = (out / "results.md").read_text().splitlines()
    assert md[0] == "| method | pendulum | pendulum normalized |"  # raw and normalized side by side
    normalized = pd.read_csv(out / "results_normalized.csv").set_index("method")
    for i, (method, row) in enumerate(zip(table["method"], table.itertuples(), strict=True)):
        v = np.array(finals[method])
        sd = v.std(ddof=1)  # the sample std
        assert row.mean == pytest.approx(v.mean()) and row.std == pytest.approx(sd) and row.seeds == SEEDS
        n = normalized.loc[method]
        assert md[2 + i] == (f"| {tables.method_title(method)} | {v.mean():.1f} ± {sd:.1f} (n={SEEDS}) | "
                             f"{n['mean']:.2f} ± {n['std']:.2f} (n={SEEDS}) |")


def test_one_seed_cell_shows_no_spread():
    long = pd.DataFrame({"variant": ["tmcl", "pets"], "method": ["tmcl", "pets"], "env": ["pendulum"] * 2,
                         "mean": [-869.14, -939.4], "std": [0.0, 3.0], "seeds": [1, 3]})
    wide = tables.results_wide(long)
    assert list(wide["pendulum"]) == ["-869.1 (n=1)", "-939.4 ± 3.0 (n=3)"]


@pytest.mark.runtime
def test_paired_table_is_each_method_minus_tmcl_on_the_same_seed(store, children, cli_report):
    _, out = cli_report
    c = store["client"]
    by = {(r.data.tags["method"], int(r.data.tags["seed"])): r.info.run_id for r in children}
    paired = pd.read_csv(out / "paired.csv")
    paired = paired[paired["metric"] == "test/return"]  # each test group's return is paired too
    assert list(paired["variant"]) == [m for m in COMPARE_METHODS if m != "tmcl"]
    assert set(paired["reference"]) == {"tmcl"} and set(paired["n"]) == {SEEDS}
    for row in paired.itertuples():
        diff = np.array([final(c, by[row.method, s], "test/return") - final(c, by["tmcl", s], "test/return")
                         for s in range(SEEDS)])
        assert row.mean == pytest.approx(diff.mean()) and row.std == pytest.approx(diff.std(ddof=1))
        assert (row.ci_low, row.ci_high) == tuple(pytest.approx(x) for x in tables.t_interval(diff)[2:])
        assert row.higher == int((diff > 0).sum())
        ms = [np.median([m.value for m in c.get_metric_history(by[row.method, s], "plan/ms_per_action")])
              for s in range(SEEDS)]
        assert row.ms_per_action == pytest.approx(np.mean(ms))
    md = (out / "paired.md").read_text()
    assert "| PETS - T-MCL |" in md and "95 % t-interval" in md
    assert "Paired by seed" in (out / "report.html").read_text()


def test_paired_runs_take_the_registered_reference_and_only_common_seeds():
    """The dtype sweep's float32 is the reference although "bfloat16" sorts first; a seed only one side
    ran is left out; the planning time is each run's median over iterations."""
    f32, b16 = "tmcl plan.dtype=float32", "tmcl plan.dtype=bfloat16"
    runs = pd.DataFrame({"run_id": ["a0", "a1", "b0", "b1", "b2"], "env": ["pendulum"] * 5, "method": ["tmcl"] * 5,
                         "variant": [f32, f32, b16, b16, b16], "seed": [0, 1, 0, 1, 2],
                         "test/return": [-100.0, -200.0, -110.0, -180.0, 0.0]})
    history = pd.DataFrame({"run_id": ["a0", "a0", "a0", "a1", "b0", "b1", "b2"],
                            "plan/ms_per_action": [10.0, 12.0, 90.0, 12.0, 5.0, 6.0, 1.0]})
    p = tables.paired(runs, history)
    assert len(p) == 1
    r = p.iloc[0]
    assert (r["variant"], r["reference"], r["seeds"], r["n"], r["higher"]) == (b16, f32, "0,1", 2, 1)
    assert r["mean"] == pytest.approx(5.0) and r["std"] == pytest.approx(15.0 * np.sqrt(2))  # sample std of -10, 20
    assert (r["reference_ms_per_action"], r["ms_per_action"]) == (pytest.approx(12.0), pytest.approx(5.5))
    assert r["speedup"] == pytest.approx(12.0 / 5.5)
    wide = tables.paired_wide(p)["pendulum"]
    assert list(wide.index) == ["T-MCL (plan.dtype=bfloat16) - T-MCL (plan.dtype=float32)"]
    assert wide.iloc[0]["return: mean ± sample std"] == "+5.0 ± 21.2" and wide.iloc[0]["return: higher"] == "1 of 2"
    assert wide.iloc[0]["ms/action"] == "5.5 vs 12.0 (2.18x)"
    assert tables.paired(runs[runs["variant"] == f32], history).empty  # one variant: nothing to pair


@pytest.mark.runtime
def test_configs_compared_are_the_keys_that_differ(children, cli_report):
    _, out = cli_report
    diff = pd.read_csv(out / "configs.csv", index_col="run")
    params = [r.data.params for r in children]
    keys = set().union(*params)  # GrBAL and ReBAL log their own sections, not model or train
    differ = {k for k in keys if len({p.get(k) for p in params}) > 1}
    assert set(diff.columns) == differ
    assert {"method", "seed", "model.num_heads", "model.context_at", "train.segment_len",
            "plan.head_selection", "algo", "grbal.past_len", "rebal.hidden"} <= differ and "run.iterations" not in differ  # PEARL reads no plan section: plan.* differ


@pytest.mark.runtime
def test_train_summary_points_to_a_working_report(store, children, capsys):
    from tmcl_cli import _summary
    from workers.runtime.driver import Summary

    run = next(r for r in children if r.data.tags["method"] == "tmcl")
    _summary(Summary(run.info.run_id, store["dir"] / "run", store["uri"]))
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("report: tmcl report --runs"))
    args = shlex.split(line[len("report: tmcl "):])
    out = store["dir"] / "run-report"
    args[args.index("--out") + 1] = str(out)
    proc = tmcl(*args, cwd=store["dir"], timeout=300)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    assert (out / "report.html").is_file() and (out / "unseen_returns.png").read_bytes()[:8] == PNG
    # one run: no method comparison, and the report says so rather than drawing an empty figure
    assert not (out / "method_ablations.png").exists()
    assert "method ablations (Fig. 6 a-c): needs two of the methods" in (out / "report.html").read_text()
    assert "logged to" not in proc.stdout  # only a sweep has a parent run to log to


@pytest.mark.runtime
def test_runs_link_to_an_mlflow_server(store, children):
    rs = select(store["uri"], sweep=store["parent"])
    server = dataclasses.replace(rs, tracking_uri="http://mlflow.example:5000/")
    r = children[0].info
    assert server.run_url(r.run_id) == (f"http://mlflow.example:5000/#/experiments/{r.experiment_id}/runs/{r.run_id}"
                                        "?workflowType=machine_learning")  # MLflow 3.18's model-training view
    assert server.ui_command is None and rs.run_url(r.run_id) is None
    assert rs.ui_command == f"mlflow ui --backend-store-uri {store['uri']}"
    page = report._runs_section(server, rs.runs)
    assert f'<a href="{server.run_url(r.run_id)}">open</a>' in page and "&lt;a" not in page


@pytest.mark.runtime
def test_a_runs_model_loads_from_its_own_store_not_mlflows_default(store, children, tmp_path):
    """MLflow 3.18 looks a file of a run's MLflow model up through the *default* tracking store first: after a
    sweep, that was the sweep's own mlflow server, gone, and each model its report loaded waited out the
    client's retries (minutes) before the fallback found it. Here the default is another SQLite store, which
    such a lookup would create."""
    other = tmp_path / "other.db"
    default = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(f"sqlite:///{other}")
    try:
        rs = select(store["uri"], sweep=store["parent"])
        run = next(r for r in children if r.data.tags["method"] == "tmcl")
        assert rs.model(run.info.run_id) is not None
        assert not other.exists()  # never consulted
        assert mlflow.get_tracking_uri() == f"sqlite:///{other}"  # and left as it was
    finally:
        mlflow.set_tracking_uri(default)


# ----- the pieces --------------------------------------------------------------------------------
@pytest.mark.runtime
def test_seed_average_aligns_heads_by_the_best_permutation(store, children):
    rs = select(store["uri"], sweep=store["parent"])
    tmcl_runs = [r.info.run_id for r in children if r.data.tags["method"] == "tmcl"]
    table = rs.assignment(tmcl_runs[0])
    assert set(table.columns) == {"member", "pole length", "head0", "head1", "head2"}
    heads = ["head0", "head1", "head2"]
    assert np.allclose(table[heads].sum(axis=1), 1.0)
    # another seed that found the same clusters under other head indices averages to the same table
    other = table.copy()
    other[heads] = table[["head1", "head2", "head0"]].to_numpy()
    ref = tables.member_table(table)
    assert not np.allclose(tables.member_table(other).to_numpy(), ref.to_numpy())  # the test means something
    mean, std = tables.average_assignments([table, other])
    assert np.allclose(mean.to_numpy(), ref.to_numpy()) and np.allclose(std.to_numpy(), 0.0)
    assert list(mean.index) == list(ref.index) and mean.index.name == "pole length"


def test_best_permutation_is_an_optimal_matching_for_any_number_of_heads():
    rng = np.random.default_rng(0)
    for h in (3, 8, 12):
        ref = rng.dirichlet(np.full(h, 0.2), size=h + 2)
        perm = rng.permutation(h)
        table = ref[:, np.argsort(perm)]  # table[:, perm[i]] == ref[:, i]
        assert tables.best_permutation(table, ref) == tuple(perm)
    # where a greedy match on the largest overlap goes wrong: it would pair reference head 0 with head 1
    # (1.0) and leave 1 with 0 (0.1); the optimum keeps the order (0.9 + 0.9)
    score_table = np.array([[0.9, 1.0], [0.1, 0.9]])  # reference = identity: score = table
    assert tables.best_permutation(score_table, np.eye(2)) == (0, 1)


@pytest.mark.runtime
def test_context_features_of_test_episodes(store, children):
    rs = select(store["uri"], sweep=store["parent"])
    run = next(r for r in children if r.data.tags["method"] == "tmcl")
    model = rs.model(run.info.run_id)
    k, spec = model.context_len, tenvs.spec("pendulum")
    feats = context.context_features(model, "pendulum", episodes_per_group=2, steps=30, seed=0)
    assert len(feats) == len(spec.test_groups) * 2 * (30 - k + 1)  # pendulum episodes never terminate early
    assert set(feats["group"]) == {0, 1} and set(feats["param"]) <= set(spec.test_params)
    g = feats[[f"g{i}" for i in range(model.context_dim)]].to_numpy()
    assert np.isfinite(g).all() and g.std(0).max() > 0
    points, labels = context.embed(feats, "pca")
    assert np.allclose(points[["x1", "x2"]].mean(), 0.0, atol=1e-5)
    _, frac = context.pca(g, 2)
    total = ((g - g.mean(0)) ** 2).sum()
    assert frac[0] >= frac[1] and np.isclose((points["x1"] ** 2).sum() / total, frac[0], rtol=1e-3)
    assert labels[0].startswith("PC 1 (")
    tsne, labels = context.embed(feats, "tsne", seed=0)
    assert labels == ("t-SNE 1", "t-SNE 2") and np.isfinite(tsne[["x1", "x2"]].to_numpy()).all()
    assert np.allclose(context.embed(feats, "tsne", seed=0)[0][["x1", "x2"]], tsne[["x1", "x2"]])  # seeded
    pets = next(r for r in children if r.data.tags["method"] == "pets")
    with pytest.raises(ValueError, match="takes no context"):
        context.context_features(rs.model(pets.info.run_id), "pendulum")


def test_a_run_logged_under_older_metric_names_is_read_under_todays(tmp_path):
    """Stores written before the metric names were unified (the random reference as test/random_return,
    the training-parameter errors as train/model_error_<k>) read as today's runs do."""
    from tmcl.metric_names import RANDOM_RETURN, current_name

    assert current_name("test/random_return") == RANDOM_RETURN == "ref/random_return"
    assert current_name("train/model_error_10_median") == "eval_train/model_error_10_median"
    assert current_name("train/return") == "train/return"  # the training episodes' return is not renamed
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    c = mlflow.MlflowClient(uri)
    exp = c.create_experiment("old")
    run = c.create_run(exp, tags={"env": "pendulum", "method": "tmcl", "seed": "0", "preset": "smoke"},
                       run_name="tmcl-pendulum-s0").info.run_id
    c.log_metric(run, "test/random_return", -180.0, step=0)
    c.log_metric(run, "ref/group0/random_return", -170.0, step=0)
    for it, step in enumerate((40, 80)):
        for key, value in (("iteration", it), ("test/return", -150.0 + it), ("train/return", -160.0 + it),
                           ("train/model_error_1", 2.0 - it)):
            c.log_metric(run, key, value, step=step)
    c.set_terminated(run, "FINISHED")
    rs = select(uri, experiment="old")
    h = rs.history
    assert list(h["eval_train/model_error_1"]) == [2.0, 1.0] and list(h["train/return"]) == [-160.0, -159.0]
    assert "train/model_error_1" not in h and "ref/random_return" not in h and "test/random_return" not in h
    row = rs.runs.iloc[0]
    assert row["random_return"] == -180.0 and row["ref/group0/random_return"] == -170.0
    assert row["eval_train/model_error_1"] == 1.0


def _scaled_runs() -> tuple[pd.DataFrame, pd.DataFrame]:
    """Runs of T-MCL and PETS at two amounts of data, two seeds, two iterations each (made up)."""
    runs, hist = [], []
    for method, base in (("tmcl", 10.0), ("pets", 0.0)):
        for steps in (100, 400):
            for seed in (0, 1):
                rid = f"{method}-{steps}-{seed}"
                values = {"test/group0/return": base + steps / 100 + seed, "test/group1/return": base - seed,
                          "test/group1/reference/model_error_1_median": 1.0 / steps}
                values["test/return"] = (values["test/group0/return"] + values["test/group1/return"]) / 2
                # PETS' one head as runs before 2026-12-23 logged it: 1e-16 / 1e-16
                values["model/assignment_nmi_ratio"] = steps / 1000 if method == "tmcl" else 1.0
                runs.append({"run_id": rid, "env": "halfcheetah", "method": method, "variant": method, "seed": seed,
                             "env_steps": steps, "model.num_heads": 3 if method == "tmcl" else 1, **values})
                for it in (0, 1):
                    hist.append({"run_id": rid, "env": "halfcheetah", "method": method, "seed": seed, "iteration": it,
                                 "env_steps": steps // 2 * (it + 1),
                                 **{k: v - (1 - it) for k, v in values.items() if k.endswith("return")}})
    return pd.DataFrame(runs), pd.DataFrame(hist)


def test_scaling_table_is_each_methods_final_values_per_amount_of_data():
    runs, _ = _scaled_runs()
    long = tables.scaling(runs)
    cell = long[(long["method"] == "tmcl") & (long["env_steps"] == 400) & (long["metric"] == "test/group0/return")]
    assert cell[["mean", "std", "seeds"]].values.tolist() == [[14.5, pytest.approx(np.sqrt(0.5)), 2]]  # sample std
    nmi = long[long["metric"] == "model/assignment_nmi_ratio"]
    assert set(nmi["method"]) == {"tmcl"} and nmi["mean"].tolist() == [0.1, 0.4]  # not one head's
    assert list(dict.fromkeys(long["method"])) == ["tmcl", "pets"]  # the paper's order
    wide = tables.scaling_wide(long, "halfcheetah")
    assert wide.loc[("T-MCL", 400), "g0 return"] == "14.5 ± 0.7"
    assert wide.loc[("PETS", 100), "g1 1-step error"] == "0.01 ± 0.00"
    # one amount of data per method: nothing to draw
    assert tables.scaling(runs[runs["env_steps"] == 100]).empty


def test_scaling_pairs_tmcl_with_the_baseline_on_each_seed_and_iteration():
    runs, hist = _scaled_runs()
    paired = tables.scaling_paired(runs, hist, "pets")
    assert len(paired) == 2 * 2 * 2 * 3  # scales x seeds x iterations x (two groups and their mean)
    row = paired[(paired["env_steps"] == 400) & (paired["seed"] == 1) & (paired["iteration"] == 0)
                 & (paired["metric"] == "test/group0/return")].iloc[0]
    assert (row["tmcl"], row["baseline"], row["diff"]) == (14.0, 4.0, 10.0)
    assert set(paired["reference"]) == {"pets"}
