"""The report's statistics and run choices on made-up frames (no MLflow, no runs): the sample std,
paired differences within one amount of data with their t-intervals, the context figure's run, the
source columns of runs.csv and a report rebuilt from its own CSV files."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from dashboards import context, load, report, tables


def _study() -> tuple[pd.DataFrame, pd.DataFrame]:
    """T-MCL, PETS and CaDM at two amounts of data (run.train_episodes 1 and 8, as the scaling study's
    variants are labelled), three seeds, three iterations; test/return = base + 10 * iteration + seed-ish."""
    runs, hist = [], []
    base = {"tmcl": 10.0, "pets": 0.0, "cadm": 4.0}
    bump = {0: 0.0, 1: 3.0, 2: -1.0}
    for method in ("tmcl", "pets", "cadm"):
        for episodes in (1, 8):
            for seed in range(3):
                rid = f"{method}-E{episodes}-s{seed}"
                variant = f"{method} run.train_episodes={episodes}"
                # PETS' seed effect differs from T-MCL's, so the differences vary by seed
                shift = bump[seed] * (2.0 if method == "pets" else 1.0) + 100.0 * (episodes == 8)
                for it in range(3):
                    value = base[method] + shift + 10.0 * it
                    hist.append({"run_id": rid, "run_name": rid, "env": "halfcheetah", "method": method,
                                 "seed": seed, "variant": variant, "run.train_episodes": episodes,
                                 "env_steps": 2000 * episodes * (it + 1) // 3, "iteration": it,
                                 "test/return": value, "test/group0/return": value + 1.0,
                                 "test/group1/return": value - 1.0, "plan/ms_per_action": 10.0 + (method == "pets")})
                runs.append({"run_id": rid, "run_name": rid, "env": "halfcheetah", "method": method, "seed": seed,
                             "variant": variant, "run.train_episodes": episodes, "env_steps": 2000 * episodes,
                             "model.num_heads": 3 if method == "tmcl" else 1,
                             "model.context_at": {"tmcl": "heads", "cadm": "input", "pets": "none"}[method],
                             "test/return": base[method] + shift + 20.0,
                             "test/group0/return": base[method] + shift + 21.0,
                             "test/group1/return": base[method] + shift + 19.0})
    return pd.DataFrame(runs), pd.DataFrame(hist)


# ----- the sample std ------------------------------------------------------------------------------
def test_results_give_the_sample_std_over_seeds():
    runs, _ = _study()
    long = tables.results(runs)
    row = long[long["variant"] == "pets run.train_episodes=8"].iloc[0]
    values = np.array([0.0, 6.0, -2.0]) + 120.0
    assert row["mean"] == pytest.approx(values.mean())
    assert row["std"] == pytest.approx(values.std(ddof=1)) and row["std"] > values.std(ddof=0)
    one = tables.results(runs[runs["seed"] == 0])
    assert one["std"].isna().all()  # one seed: no spread, not 0
    assert "(n=1)" in tables.results_wide(one).iloc[0, 0] and "±" not in tables.results_wide(one).iloc[0, 0]


def test_scaling_and_assignment_spreads_are_sample_stds():
    runs, _ = _study()
    long = tables.scaling(runs)
    cell = long[(long["method"] == "pets") & (long["env_steps"] == 16000) & (long["metric"] == "test/return")]
    assert cell["std"].iloc[0] == pytest.approx(np.std([120.0, 126.0, 118.0], ddof=1))
    a = pd.DataFrame({"member": [0, 0], "mass": [1.0, 2.0], "head0": [1.0, 0.0], "head1": [0.0, 1.0]})
    b = pd.DataFrame({"member": [0, 0], "mass": [1.0, 2.0], "head0": [0.5, 0.0], "head1": [0.5, 1.0]})
    mean, std = tables.average_assignments([a, b, a])
    assert std.loc[1.0, "head0"] == pytest.approx(np.std([1.0, 0.5, 1.0], ddof=1))
    assert mean.loc[1.0, "head0"] == pytest.approx(2.5 / 3)


# ----- t-intervals and paired differences ----------------------------------------------------------
def test_t_interval_of_three_values_by_hand():
    # 1, 2, 6: mean 3, sample std sqrt(((-2)^2 + (-1)^2 + 3^2) / 2) = sqrt(7); t(0.975, df 2) = 4.302653
    mean, std, lo, hi = tables.t_interval([1.0, 2.0, 6.0])
    assert mean == 3.0 and std == pytest.approx(math.sqrt(7.0))
    half = 4.302652729911275 * math.sqrt(7.0) / math.sqrt(3.0)
    assert (lo, hi) == (pytest.approx(3.0 - half), pytest.approx(3.0 + half))
    assert all(math.isnan(x) for x in tables.t_interval([5.0])[1:])  # one value: no interval


def test_iteration_windows():
    assert tables.iteration_window("7-9") == (7, 9) and tables.iteration_window(" 9 ") == (9, 9)
    assert tables.iteration_window(None) is None and tables.iteration_window("final") is None
    for bad in ("9-7", "a-b", "7-"):
        with pytest.raises(ValueError):
            tables.iteration_window(bad)


def test_paired_intervals_pair_within_one_amount_of_data_only():
    runs, hist = _study()
    p = tables.paired_intervals(hist, "tmcl", "test/return")
    assert len(p) == 4  # pets and cadm, at each of the two amounts
    for _, r in p.iterrows():
        # never PETS E8 against T-MCL E1
        assert r["variant"].split()[1] == r["baseline"].split()[1]
    r = p[p["variant"] == "pets run.train_episodes=8"].iloc[0]
    # PETS - T-MCL per seed at the final iteration: -10 + (2 - 1) * bump = -10, -7, -11
    d = np.array([-10.0, -7.0, -11.0])
    assert r["seeds"] == "0,1,2" and [float(x) for x in r["per_seed"].split(",")] == list(d)
    assert (r["n"], r["higher"], r["transitions"], r["iterations"]) == (3, 0, 16000, "final")
    mean, std, lo, hi = tables.t_interval(d)
    assert (r["mean"], r["std"], r["ci_low"], r["ci_high"]) == (pytest.approx(mean), pytest.approx(std),
                                                                pytest.approx(lo), pytest.approx(hi))
    assert r["data"] == "run.train_episodes=8" and not r["ahead"]
    # T-MCL - PETS: the interval lies above 0, "ahead"
    q = tables.paired_intervals(hist, "pets", "test/return", variants=["tmcl"])
    assert set(q["method"]) == {"tmcl"} and q["ahead"].all() and (q["ci_low"] > 0).all()


def test_paired_intervals_average_over_a_window_of_iterations():
    _, hist = _study()
    p = tables.paired_intervals(hist, "tmcl", "test/group0/return", iterations=(1, 2), variants=["cadm"])
    r = p[p["data"] == "run.train_episodes=1"].iloc[0]
    assert r["iterations"] == "1-2" and r["mean"] == pytest.approx(-6.0) and r["std"] == pytest.approx(0.0)
    # a run without every iteration of the window is left out, with its pair
    short = hist[~((hist["run_id"] == "cadm-E1-s2") & (hist["iteration"] == 2))]
    r = tables.paired_intervals(short, "tmcl", "test/return", iterations=(1, 2), variants=["cadm"])
    assert r[r["data"] == "run.train_episodes=1"].iloc[0]["seeds"] == "0,1"
    # the final iteration from the runs frame equals the history's last iteration
    runs, _ = _study()
    a = tables.paired_intervals(runs, "tmcl", "test/return")
    b = tables.paired_intervals(hist, "tmcl", "test/return")
    assert a["mean"].tolist() == pytest.approx(b["mean"].tolist())
    with pytest.raises(ValueError, match="history"):
        tables.paired_intervals(runs, "tmcl", "test/return", iterations=(1, 2))


def test_an_ambiguous_baseline_is_refused():
    _, hist = _study()
    two = hist.assign(**{"run.train_episodes": 8})  # both T-MCL variants now at one amount
    with pytest.raises(ValueError, match="matches several variants"):
        tables.paired_intervals(two, "tmcl", "test/return")


def test_report_pairs_each_variant_with_the_first_at_its_own_amount(tmp_path):
    runs, hist = _study()
    wide = report.write_paired(runs, hist, tmp_path)
    p = pd.read_csv(tmp_path / "paired.csv")
    assert set(p["metric"]) == {"test/return", "test/group0/return", "test/group1/return"}
    assert set(p["reference_method"]) == {"tmcl"}
    assert all(v.split()[1] == b.split()[1] for v, b in zip(p["variant"], p["reference"], strict=True))
    # the paper's order within an amount: PETS before CaDM
    ret = p[p["metric"] == "test/return"]
    assert list(ret["variant"]) == ["pets run.train_episodes=1", "cadm run.train_episodes=1",
                                    "pets run.train_episodes=8", "cadm run.train_episodes=8"]
    assert ret["speedup"].iloc[0] == pytest.approx(10.0 / 11.0)
    t = wide["halfcheetah"]
    row = t.loc["PETS (run.train_episodes=8) - T-MCL (run.train_episodes=8)"]
    assert row["transitions"] == "16,000" and row["return: per seed"] == "-10.0, -7.0, -11.0"
    assert row["return: mean ± sample std"] == "-9.3 ± 2.1" and row["return: higher"] == "0 of 3"
    assert row["return: 95 % t-interval"].startswith("[-14.5, -4.2")
    md = (tmp_path / "paired.md").read_text()
    assert "sample std" in md and "t-interval" in md and "### halfcheetah" in md
    # a window of iterations
    report.write_paired(runs, hist, tmp_path, (0, 1))
    assert set(pd.read_csv(tmp_path / "paired.csv")["iterations"]) == {"0-1"}


def test_one_variant_per_amount_pairs_nothing():
    runs, hist = _study()
    only = runs[runs["method"] == "tmcl"]
    assert tables.paired(only, hist).empty


def test_without_data_keys_all_runs_count_as_one_amount():
    """CartPole's episodes end early: one config's seeds have different env_steps, still one amount."""
    runs, hist = _study()
    e8 = runs[runs["run.train_episodes"] == 8].drop(columns=["run.train_episodes"])
    e8 = e8.assign(env_steps=e8["env_steps"] - e8["seed"] * 7)
    assert (tables.data_amount(e8) == "").all() and tables.scaled_envs(e8.assign(**{"run.iterations": 10})) == []
    assert len(tables.paired(e8, None)) == 2


# ----- the context figure's run ---------------------------------------------------------------------
def test_context_figure_shows_tmcl_at_the_largest_amount_of_data():
    runs, _ = _study()
    pick = report._context_run(runs)
    assert (pick["method"], pick["run.train_episodes"], pick["seed"]) == ("tmcl", 8, 0)
    no_tmcl = runs[runs["method"] != "tmcl"]
    pick = report._context_run(no_tmcl)
    assert (pick["method"], pick["run.train_episodes"], pick["seed"]) == ("cadm", 8, 0)
    assert report._context_run(runs[runs["method"] == "pets"]) is None
    # an ablation of T-MCL beside the plain one: the plain one
    abl = runs[(runs["method"] == "tmcl") & (runs["run.train_episodes"] == 8)].drop(columns=["run.train_episodes"])
    abl = pd.concat([abl.assign(variant="tmcl model.num_heads=2", seed=abl["seed"] - 1), abl.assign(variant="tmcl")])
    assert report._context_run(abl)["variant"] == "tmcl"


class _Encoder:
    """A stand-in model: a context of the window's mean state change."""

    context_len = 3

    def encode_context(self, delta, act, mask):
        return [delta.mean(1)[:, :2]]


def test_context_episodes_cover_every_parameter_of_each_group():
    from tmcl import envs as tenvs

    feats = context.context_features(_Encoder(), "pendulum", episodes_per_group=4, steps=8)
    spec = tenvs.spec("pendulum")
    for g in range(len(spec.test_groups)):
        shown = feats[feats["group"] == g].groupby("episode")["param"].first()
        params = spec.params_for("test", g)
        assert list(shown) == [params[ep % len(params)] for ep in range(4)]


# ----- runs.csv's source columns --------------------------------------------------------------------
def test_runs_frame_has_the_source_the_runs_ran_from():
    tags = {"env": "pendulum", "method": "tmcl", "seed": "0", "mlflow.source.git.commit": "a" * 40,
            "tmcl.git_dirty": "false", "tmcl.package_dir": "/src/platform/tmcl", "tmcl.git_source": "/src"}
    run = SimpleNamespace(info=SimpleNamespace(run_id="r0", run_name="tmcl-pendulum-s0", experiment_id="1",
                                               status="FINISHED"),
                          data=SimpleNamespace(tags=tags, params={"run.train_episodes": "2", "run.iterations": "3"},
                                               metrics={}))
    rs = load.RunSet("sqlite:///none.db", "runs", "runs", [run])
    hist = pd.DataFrame({"run_id": ["r0"], "env_steps": [40], "iteration": [0], "test/return": [-1.0]})
    rs.__dict__["history"] = hist  # the cached frame, as _run_history would make it
    row = rs.runs.iloc[0]
    assert (row["commit"], row["package_dir"], row["git_source"]) == ("a" * 40, "/src/platform/tmcl", "/src")
    assert (row["run.train_episodes"], row["run.iterations"]) == (2, 3)
    cols = list(rs.runs.columns)
    assert cols.index("commit") < cols.index("package_dir") < cols.index("git_source")


# ----- a report rebuilt from its own CSV files -------------------------------------------------------
def _written(tmp_path) -> tuple[pd.DataFrame, pd.DataFrame]:
    runs, hist = _study()
    runs = runs.assign(status="FINISHED", commit="c" * 40, git_dirty="false", iterations=3,
                       **{"train.oracle": runs["method"] == "tmcl", "model/assignment_nmi_ratio": 0.5,
                          "train.segment_len": 10, "plan.selection_len": 10, "plan.head_selection": "adaptive"})
    runs.to_csv(tmp_path / "runs.csv", index=False)
    hist.to_csv(tmp_path / "history.csv", index=False)
    configs = runs[["run_name", "method", "run.train_episodes"]].rename(columns={"run_name": "run"})
    configs.to_csv(tmp_path / "configs.csv", index=False)
    # an older report: the shared keys only in report.html's table
    (tmp_path / "report.html").write_text(
        "<h1>T-MCL report: study</h1><p>tracking URI <code>sqlite:////x/mlflow.db</code></p>"
        "<details><summary>The keys all runs share</summary><div class=\"wide\"><table class=\"dataframe\">"
        "<tbody>\n<tr>\n  <td>run.iterations</td>\n  <td>3</td>\n</tr>\n<tr><td>plan.horizon</td><td>30</td></tr>"
        "</tbody></table></div></details>")
    return runs, hist


def test_from_csv_rebuilds_the_frames_and_configs(tmp_path):
    runs, hist = _written(tmp_path)
    rs = load.from_csv(tmp_path)
    assert (rs.label, rs.tracking_uri, rs.has_artifacts) == ("study", "sqlite:////x/mlflow.db", False)
    assert rs.params("tmcl-E8-s1") == {"run.iterations": "3", "plan.horizon": "30", "method": "tmcl",
                                       "run.train_episodes": "8"}
    assert list(rs.runs["run.iterations"]) == [3] * len(runs) and "run.iterations" in rs.history
    assert rs.runs["package_dir"].isna().all() and "git_source" in rs.runs
    assert rs.runs["model.num_heads"].dtype == "Int64"
    with pytest.raises(load.SelectionError, match="no history.csv"):
        load.from_csv(tmp_path / "nothing")


def test_report_from_csv_writes_tables_and_keeps_the_figures_it_cannot_draw(tmp_path):
    src = tmp_path / "study"
    src.mkdir()
    _written(src)
    (src / "context_halfcheetah.png").write_bytes(b"\x89PNG\r\n\x1a\nold")
    out = tmp_path / "out"
    rep = report.report(out, csv_folder=src, echo=lambda _: None, paired_iterations=(1, 2))
    made = {p.name for p in out.iterdir()}
    assert {"paired.csv", "paired.md", "results.md", "scaling.csv", "groups.md", "configs_shared.csv",
            "unseen_returns.png", "report.html"} <= made
    assert (out / "context_halfcheetah.png").read_bytes().endswith(b"old")  # kept, not redrawn
    assert any("kept from the report made from the store" in n and "tmcl-E8-s0" in n for n in rep.notes)
    assert any("assignment_halfcheetah" in n and "needs the runs' store" in n for n in rep.notes)
    html = (out / "report.html").read_text()
    assert "sample std" in html and "rebuilt from its CSV files" in html and "t-interval" in html
    assert set(pd.read_csv(out / "paired.csv")["iterations"]) == {"1-2"}
    # rebuilt again from the rebuilt folder: the same tables (the shared keys now from configs_shared.csv)
    again = tmp_path / "again"
    report.report(again, csv_folder=out, echo=lambda _: None, paired_iterations=(1, 2))
    for f in ("paired.csv", "results.csv", "scaling.csv", "groups.csv", "configs_shared.csv"):
        assert (again / f).read_text() == (out / f).read_text(), f
    with pytest.raises(load.SelectionError, match="log-to-run"):
        report.report(tmp_path / "x", csv_folder=src, log_to="abc", echo=lambda _: None)
