"""`make study-attribution` smoke-sized: the attribution study's target as a user runs it (both sweeps, its
report with the paired statistic over an iteration window and the test-time head selection), then its resume
target over the finished store, on the smoke preset with one seed per method."""

from __future__ import annotations

import csv
import subprocess
from pathlib import Path

import pytest

from tmcl import metric_names as names
from tmcl.sweeps import ATTRIBUTION_BASELINES, ATTRIBUTION_METHODS

from runs import cli_env

pytestmark = pytest.mark.runtime  # starts Ray, MLflow servers or tmcl runs: not in `make test-fast`

ROOT = Path(__file__).resolve().parents[1]


def make(*args: str, timeout: float = 1800) -> subprocess.CompletedProcess:
    return subprocess.run(["make", "--no-print-directory", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=cli_env())


@pytest.mark.slow  # ten smoke runs, a report and a resume of both parts: minutes on 2 cores
@pytest.mark.runtime
def test_the_attribution_study_target_runs_smoke_sized_reports_head_selection_and_resumes(tmp_path):
    store, out = tmp_path / "store", tmp_path / "report"
    sizes = [f"STUDY_ATTRIBUTION={store}", f"STUDY_ATTRIBUTION_OUT={out}", "STUDY_ATTRIBUTION_PRESET=smoke",
             "STUDY_ATTRIBUTION_SEEDS=1", "STUDY_ATTRIBUTION_BASELINE_SEEDS=1"]
    proc = make("study-attribution-resume", *sizes)  # nothing to continue yet
    assert proc.returncode == 2 and "start one with make study-attribution" in proc.stdout + proc.stderr

    proc = make("study-attribution", *sizes)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    runs = list(csv.DictReader((out / "runs.csv").open()))
    assert sorted(r["method"] for r in runs) == sorted(ATTRIBUTION_METHODS + ATTRIBUTION_BASELINES)
    assert {r["status"] for r in runs} == {"FINISHED"}
    assert {r["sweep"] for r in runs} == {"study-attribution", "study-attribution-baselines"}
    assert all(len(r["commit"]) == 40 and len(r["source_digest"]) == 64 for r in runs)
    assert len({r["source_digest"] for r in runs}) == 1  # one source for the whole study

    # the statistic over the iteration window the target asks for: smoke runs have 2 iterations, none of 7-9,
    # so nothing is paired over it (no paired table) and the criteria's window checks have no runs to read
    assert not (out / "paired.md").exists()
    checks = list(csv.DictReader((out / "criteria.csv").open()))
    assert {r["iterations"] for r in checks} == {"7-9", "final"}
    assert all(r["why"] == "no runs to read" for r in checks if r["iterations"] == "7-9")
    # T-MCL's head selection, logged by the multi-headed runs that select (not PETS, CaDM, MH-PETS, non-adaptive)
    # and reported beside the assignment tables; no summary over the window smoke runs do not reach
    history = list(csv.DictReader((out / "history.csv").open()))
    key = names.group(1, names.SELECTION_NEAREST)
    logged = {r["method"] for r in history if r.get(key) not in (None, "")}
    assert logged == {"tmcl", "tmcl_no_context", "mcl"}, logged
    assert not (out / "selection_summary.csv").exists()
    table = list(csv.DictReader((out / "selection_halfcheetah.csv").open()))
    assert {r["group"] for r in table} == {"0", "1"} and {r["assigned"] for r in table} == {"0", "1"}
    html = (out / "report.html").read_text()
    assert "Head selection on unseen parameters" in html
    assert html.index("Head selection on unseen parameters") > html.index("Assignment of training trajectories")

    # the criteria fixed before the runs, read: every one has a verdict (smoke's 2 iterations hold no 7-9, so
    # the checks over that window have no runs to read and their criteria are not met; (i) reads the final one)
    verdicts = [line for line in (out / "criteria.md").read_text().splitlines() if line.startswith("### (")]
    assert len(verdicts) == 15
    assert all(line.endswith(("**met**", "**not met**", "report only")) for line in verdicts)
    assert sum(line.endswith("**not met**") for line in verdicts) >= 13 and verdicts[-1].endswith("report only")
    assert "<h2>Criteria</h2>" in html

    proc = make("study-attribution-resume", *sizes)  # both parts finished: continued as they are, the report again
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    assert proc.stdout.count("continuing ") == 2
    assert len(list(csv.DictReader((out / "runs.csv").open()))) == len(runs)  # no run twice
