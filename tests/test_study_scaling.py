"""`make study-scaling` smoke-sized: the data-scaling study's target as a user runs it (its sweep, its
report, the curve in the report and in the sweep's parent run), on the smoke preset with one seed."""

from __future__ import annotations

import csv
import subprocess
from pathlib import Path

import mlflow
import pytest

from runs import cli_env

pytestmark = pytest.mark.runtime  # starts Ray, MLflow servers or tmcl runs: not in `make test-fast`

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"


def make(*args: str, timeout: float = 1200) -> subprocess.CompletedProcess:
    return subprocess.run(["make", "--no-print-directory", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=cli_env())


@pytest.mark.extended  # nine smoke runs and a report: 3-6 minutes on 2 cores, past CI's time (`make test-extended`)
@pytest.mark.runtime
def test_the_scaling_study_target_runs_smoke_sized_and_draws_its_curve(tmp_path):
    store, out = tmp_path / "store", tmp_path / "report"
    sizes = [f"STUDY_SCALING={store}", f"STUDY_SCALING_OUT={out}", "STUDY_SCALING_PRESET=smoke",
             "STUDY_SCALING_SEEDS=1"]
    proc = make("study-scaling", *sizes)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]

    runs = list(csv.DictReader((out / "runs.csv").open()))
    assert sorted(r["method"] for r in runs) == ["cadm"] * 3 + ["pets"] * 3 + ["tmcl"] * 3
    assert {r["status"] for r in runs} == {"FINISHED"}
    # smoke: 2 iterations of 20-step episodes at 1, 4 and 8 episodes per iteration
    assert sorted({int(r["env_steps"]) for r in runs}) == [40, 160, 320]
    assert all(len(r["commit"]) == 40 and r["git_dirty"] in ("true", "false") for r in runs)

    scaling = list(csv.DictReader((out / "scaling.csv").open()))
    nmi = [r for r in scaling if r["metric"] == "model/assignment_nmi_ratio"]
    assert {r["method"] for r in nmi} == {"tmcl"} and sorted(int(r["env_steps"]) for r in nmi) == [40, 160, 320]
    paired = list(csv.DictReader((out / "scaling_paired.csv").open()))
    assert {r["reference"] for r in paired} == {"pets", "cadm"}
    assert {int(r["iteration"]) for r in paired} == {0, 1}
    assert (out / "scaling.png").read_bytes()[:8] == PNG
    html = (out / "report.html").read_text()
    assert "Against the amount of training data" in html and "halfcheetah against the amount of training data" in html

    # the sweep's own report, in its parent run, has the curve too
    client = mlflow.MlflowClient(f"sqlite:///{store / 'mlflow.db'}")
    exp = client.get_experiment_by_name("halfcheetah-scaling")
    parents = [r for r in client.search_runs([exp.experiment_id], "tags.sweep = 'study-scaling'")
               if "method" not in r.data.tags]
    assert len(parents) == 1
    logged = [a.path for a in client.list_artifacts(parents[0].info.run_id, "report")]
    assert "report/scaling.png" in logged and "report/scaling.csv" in logged

    # nothing to continue in a fresh store: one line, exit 2
    again = make("study-scaling-resume", f"STUDY_SCALING={tmp_path / 'empty'}", f"STUDY_SCALING_OUT={out}")
    assert again.returncode != 0 and "no scaling study to continue" in again.stdout + again.stderr
