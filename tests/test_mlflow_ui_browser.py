"""MLflow's own UI, as a user browses the platform's runs: a real ``mlflow server`` on 127.0.0.1 over the store
of a smoke sweep, opened in headless Chromium (tests/chromium.py). Every check reads the rendered page: the
experiment opens on its runs table (not MLflow 3's GenAI onboarding), the sweep's parent run lists its report
among its artifacts and a figure of it renders, and the runs' overviews show their descriptions.

Screenshots of each page are kept in results/test-browser/ (``TMCL_SCREENSHOTS`` names another folder) for a
reader to look at. Run with ``make test-browser``; skipped without chromium.
"""

from __future__ import annotations

import json
import os
import re
import struct
from pathlib import Path

import mlflow
import pytest

from workers.infra.tracking import EXPERIMENT_KIND_TAG, MODEL_TRAINING, runs_page

from chromium import Browser, require_chromium
from procs import mlflow_server
from runs import tmcl

pytestmark = [pytest.mark.browser, pytest.mark.runtime]

SHOTS = Path(os.environ.get("TMCL_SCREENSHOTS") or Path(__file__).resolve().parent.parent / "results" / "test-browser")
VARIANTS = ("tmcl", "pets")
PAGE_S = 90.0  # a page of MLflow's UI on a loaded 2-core machine: the bundle, then its REST calls


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A smoke `compare` sweep of two methods, one seed, in a temporary SQLite store; its parent run id and
    the sweep command's stdout."""
    require_chromium()
    d = tmp_path_factory.mktemp("mlflow-ui")
    uri = f"sqlite:///{d / 'mlflow.db'}"
    proc = tmcl("sweep", "compare", "--only", ",".join(VARIANTS), "--env", "pendulum", "--preset", "smoke",
                "--seeds", "1", "--tracking-uri", uri, "--storage-path", "results", "--max-concurrent", "2",
                cwd=d, timeout=1200)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    parent = re.search(r"MLflow parent run: (\w+)", proc.stdout).group(1)
    client = mlflow.MlflowClient(uri)
    run = client.get_run(parent)
    children = client.search_runs([run.info.experiment_id], f"tags.`mlflow.parentRunId` = '{parent}'")
    return {"dir": d, "uri": uri, "parent": run, "children": children, "stdout": proc.stdout, "client": client}


@pytest.fixture(scope="module")
def ui(store):
    """The MLflow server over the sweep's store and one Chromium page, 1400 x 1000."""
    with mlflow_server(store["dir"] / "mlflow.db") as url:
        b = Browser(require_chromium())
        b.set_viewport(1400, 1000)
        try:
            yield url, b
        finally:
            b.close()


# the overview's Description section at the top of the view, for the screenshot
SCROLL_TO_DESCRIPTION = ("(() => { const h = Array.from(document.querySelectorAll('h1,h2,h3,h4,h5,span,div'))"
                         ".find(e => e.childElementCount <= 1 && e.innerText && e.innerText.trim() === 'Description');"
                         " if (h) h.scrollIntoView(); return !!h; })()")


def show(b: Browser, url: str) -> None:
    """Open ``url`` as a fresh page load (a change of the hash alone would not reload the app)."""
    b.open("about:blank")
    b.open(url)


def text_has(*parts: str) -> str:
    """A page expression: true once the page's text holds every one of ``parts``."""
    return " && ".join(f"document.body.innerText.includes({json.dumps(p)})" for p in parts)


def test_the_experiment_opens_on_its_runs_table(store, ui):
    url, b = ui
    exp = store["client"].get_experiment(store["parent"].info.experiment_id)
    assert exp.tags.get(EXPERIMENT_KIND_TAG) == MODEL_TRAINING
    # the page `tmcl sweep` prints for browsing, on this server
    printed = re.search(r"^  then open \S+?(#/experiments/\S+)$", store["stdout"], re.M).group(1)
    assert printed == runs_page("", exp.experiment_id)[1:], printed
    show(b, url + "/" + printed)
    # the sweep's parent run, its trials folded under it (the table nests runs by mlflow.parentRunId)
    b.wait_for(text_has("Run Name", "Created", store["parent"].info.run_name), "the runs table with the sweep", PAGE_S)
    b.screenshot(SHOTS / "experiment-runs.png")
    assert "/runs" in b.evaluate("location.hash")
    assert not b.evaluate(text_has("Send your first trace"))


def test_the_parent_run_lists_its_report_and_a_figure_renders(store, ui):
    url, b = ui
    parent = store["parent"]
    logged = {a.path for a in store["client"].list_artifacts(parent.info.run_id, "report")}
    assert {"report/report.html", "report/unseen_returns.png", "report/results.csv", "report/results.md",
            "report/times.csv"} <= logged, logged
    page = runs_page(url, parent.info.experiment_id, parent.info.run_id).replace(
        "?", "/artifacts/report/unseen_returns.png?")
    show(b, page)
    b.wait_for(text_has("report.html", "unseen_returns.png", "results.csv", "phase_times.png"),
               "the report's files in the artifact tree", PAGE_S)
    # the viewer shows the selected PNG as a blob: image; it must have decoded to the logged file's size
    local = store["client"].download_artifacts(parent.info.run_id, "report/unseen_returns.png", str(store["dir"]))
    width, height = struct.unpack(">II", Path(local).read_bytes()[16:24])  # the PNG's IHDR
    size = b.wait_for(
        "(() => { const i = Array.from(document.images).find(i => i.src.startsWith('blob:') && i.complete"
        " && i.naturalWidth > 0); return i ? [i.naturalWidth, i.naturalHeight] : null; })()",
        "the figure unseen_returns.png rendered in the artifact viewer", PAGE_S)
    b.screenshot(SHOTS / "parent-run-artifacts.png")
    assert size == [width, height], (size, width, height)


def test_each_run_overview_shows_its_description(store, ui):
    url, b = ui
    parent = store["parent"]
    show(b, runs_page(url, parent.info.experiment_id, parent.info.run_id))
    b.wait_for(text_has("Sweep compare on pendulum, preset smoke", "Final unseen-env return", "report/"),
               "the parent run's description on its overview", PAGE_S)
    b.evaluate(SCROLL_TO_DESCRIPTION)
    b.screenshot(SHOTS / "parent-run-overview.png")
    for run in store["children"]:
        method = run.data.tags["method"]
        show(b, runs_page(url, run.info.experiment_id, run.info.run_id))
        final = f"{run.data.metrics['test/return']:.1f}"
        b.wait_for(text_has(f"({method}) on pendulum, preset smoke, sweep compare", "Unseen-env return (final)", final,
                            "random actions"), f"run {run.info.run_name}'s description on its overview", PAGE_S)
        b.evaluate(SCROLL_TO_DESCRIPTION)
        b.screenshot(SHOTS / f"run-overview-{method}.png")
