"""What a newcomer sees around the runs, without Ray: the experiment's kind in MLflow, the runs' and sweeps'
descriptions, the pages the CLI prints, the phase-time table, listings piped into a reader that stops, and
a clean install's metadata. (The pages themselves in Chromium: tests/test_mlflow_ui_browser.py.)"""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
import pytest

from dashboards import tables
from sweeps.runner import sweep_description
from tmcl import config
from workers.infra.tracking import EXPERIMENT_KIND_TAG, MODEL_TRAINING, Tracker, browse_hint, runs_page
from workers.runtime.driver import PhaseClock
from workers.runtime.export import run_description
from workers.runtime.results import References

ROOT = Path(__file__).resolve().parent.parent


def test_experiments_are_marked_model_training_and_old_ones_get_the_mark(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = mlflow.MlflowClient(uri)
    old = client.create_experiment("tmcl")  # made before the platform tagged experiments
    client.set_experiment_tag(old, EXPERIMENT_KIND_TAG, "genai_development")  # as the UI may have marked it
    assert client.get_experiment(old).tags[EXPERIMENT_KIND_TAG] == "genai_development"
    Tracker(uri, "tmcl").create_parent("a sweep", {"sweep": "x"}, {})
    Tracker(uri, "fresh").create_parent("another", {"sweep": "y"}, {})
    for name in ("tmcl", "fresh"):
        assert client.get_experiment_by_name(name).tags[EXPERIMENT_KIND_TAG] == MODEL_TRAINING


def test_the_printed_pages_open_the_runs_table_in_the_model_training_view():
    assert runs_page("http://h:5000/", "3") == "http://h:5000/#/experiments/3/runs?workflowType=machine_learning"
    assert runs_page("http://h:5000", "3", "abc") == \
        "http://h:5000/#/experiments/3/runs/abc?workflowType=machine_learning"
    local = browse_hint("sqlite:////tmp/x/mlflow.db", "3")
    assert "mlflow ui --backend-store-uri sqlite:////tmp/x/mlflow.db" in local
    assert "http://127.0.0.1:5000/#/experiments/3/runs?workflowType=machine_learning" in local
    # a server's page, without the user info a URI may carry
    assert browse_hint("http://me:secret@host:5000", "3") == \
        "browse it: http://host:5000/#/experiments/3/runs?workflowType=machine_learning"


def test_a_runs_description_names_what_it_is_and_its_return_against_the_references():
    cfg = config.resolve("pendulum", "tmcl", "quick", 3, {})
    refs = References(random=[-1700.0, -1800.0], true_dynamics=[-150.0, -250.0])
    row = {"iteration": cfg.run.iterations - 1, "env_steps": 4000, "train/return": -900.0, "test/return": -600.0,
           "test/normalized_return": 0.7}
    text = run_description(cfg, row, refs, {})
    assert "**T-MCL** (`tmcl`) on `pendulum`, preset `quick`, seed 3." in text
    assert "Unseen-env return (final): **-600.0**" in text
    assert "uniformly random actions -1750.0, MPC with the exact physics -200.0; normalized 0.70" in text
    mid = run_description(cfg, {**row, "iteration": 1}, refs, {"sweep": "compare", "variant": "tmcl"})
    assert "sweep `compare`, variant `tmcl`, seed 3" in mid
    assert f"after iteration 2 of {cfg.run.iterations}" in mid


def test_a_sweeps_description_has_each_variants_mean_and_std_and_the_references():
    meta = {"sweep": "compare", "envs": ["pendulum"], "preset": "smoke", "seeds": 2}
    trials = pd.DataFrame({"error": ["", "", "", "RayTaskError"]})
    children = pd.DataFrame({
        "env": ["pendulum"] * 3, "variant": ["tmcl", "tmcl", "pets"], "test/return": [-100.0, -200.0, -300.0],
        "ref/group0/random_return": [-1000.0] * 3, "ref/group1/random_return": [-2000.0] * 3,
        "ref/group0/true_dynamics_return": [-50.0] * 3, "ref/group1/true_dynamics_return": [-150.0] * 3,
    })
    text = sweep_description(meta, trials, children)
    assert text.startswith("Sweep **compare** on `pendulum`, preset `smoke`, 2 seed(s): 4 trials, 1 failed.")
    # the sample std (ddof 1) of -100 and -200; one seed has no spread to show
    assert "- `pendulum`: tmcl -150.0 ± 70.7, pets -300.0 (1 seed) (random actions -1500.0; exact physics -100.0)" in text
    assert "mean ± sample std over seeds" in text
    assert "`report/`" in text


def test_the_phases_add_up_to_the_iteration():
    clock = PhaseClock()
    for name in ("collect", "fit", "collect"):
        with clock.phase(name):
            sum(range(200_000))
    m = clock.metrics()
    assert set(m) == {"time/collect_s", "time/fit_s", "time/iteration_s"}  # only what ran
    assert 0 < m["time/collect_s"] + m["time/fit_s"] <= m["time/iteration_s"]
    assert m["time/iteration_s"] - (m["time/collect_s"] + m["time/fit_s"]) < 0.05


def test_phase_times_per_iteration_for_a_run_and_per_variant_for_a_sweep():
    def history(run, variant, scale):
        return pd.DataFrame({"run_id": run, "env": "pendulum", "variant": variant, "iteration": [0, 1],
                             "time/collect_s": [1.0 * scale, 2.0 * scale], "time/fit_s": [3.0, 4.0],
                             "time/iteration_s": [4.5 * scale, 6.5 * scale], "time/finish_s": [np.nan, 9.0]})
    runs = pd.DataFrame({"run_id": ["a", "b"], "env": "pendulum", "variant": ["tmcl", "pets"],
                         "time/setup_s": [10.0, 20.0], "time/references_s": [5.0, 6.0], "time/finish_s": [9.0, 9.0]})
    one = tables.phase_times(history("a", "tmcl", 1), runs[runs["run_id"] == "a"])
    assert list(one.index) == [0, 1]
    assert one.loc[1, "sum of phases"] == 6.0 and one.loc[1, tables.WALL] == 6.5 and one.loc[1, "difference"] == 0.5
    assert one.loc[0, "setup"] == 10.0 and np.isnan(one.loc[1, "setup"]) and one.loc[1, "finish"] == 9.0
    both = tables.phase_times(pd.concat([history("a", "tmcl", 1), history("b", "pets", 2)]), runs)
    assert both.loc[("pendulum", "pets"), "collect"] == 3.0  # mean over its iterations
    assert both.loc[("pendulum", "pets"), "setup"] == 20.0
    assert tables.phase_times(pd.DataFrame({"iteration": [0]}), runs).empty  # runs before phases were timed


@pytest.mark.parametrize("args", [["envs"], ["sweep", "--list"], ["presets"], ["methods"]])
def test_a_listing_piped_into_a_reader_that_stops_ends_quietly(args):
    """`tmcl envs | head -2`: the reader closes the pipe before the listing is written."""
    proc = subprocess.Popen([sys.executable, "-m", "tmcl_cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141  # 128 + SIGPIPE, as the shell's own tools end
    assert "BrokenPipeError" not in err and "Traceback" not in err, err


def test_pyproject_has_no_setuptools_deprecation():
    from setuptools.config.pyprojecttoml import apply_configuration
    from setuptools.dist import Distribution

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dist = apply_configuration(Distribution(), ROOT / "pyproject.toml")
    assert [str(w.message) for w in caught if "license" in str(w.message).lower()] == []
    assert dist.metadata.license_expression == "MIT"
