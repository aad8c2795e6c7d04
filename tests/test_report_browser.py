"""The HTML report in real headless Chromium (tests/chromium.py): it loads without console errors and every
image decodes. Run with ``make test-browser`` (installs Debian's chromium when missing); skipped without
chromium."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from chromium import Browser, require_chromium

pytestmark = pytest.mark.browser

IMAGES = "Promise.all(Array.from(document.images).map(i => i.decode().then(() => 1, () => 0)))" \
         ".then(() => Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth, i.naturalHeight]))"


@pytest.fixture(scope="module")
def browser():
    b = Browser(require_chromium())
    yield b
    b.close()


@pytest.fixture(scope="module")
def rep(tmp_path_factory):
    """A report of two real smoke runs (T-MCL and its non-adaptive ablation) in a temporary store."""
    require_chromium()
    d = tmp_path_factory.mktemp("browser")
    uri = f"sqlite:///{d / 'mlflow.db'}"
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    for method in ("tmcl", "tmcl_non_adaptive"):
        out = subprocess.run([sys.executable, "-m", "tmcl_cli", "train", "--env", "pendulum", "--method", method,
                              "--preset", "smoke", "--run-dir", f"run-{method}", "--tracking-uri", uri,
                              "--no-progress"], cwd=d, capture_output=True, text=True, timeout=600, env=env)
        assert out.returncode == 0, (out.stdout + out.stderr)[-4000:]
    from dashboards.report import report

    return report(d / "report", uri, experiment="tmcl", echo=lambda s: None)


@pytest.mark.runtime  # rep: two tmcl runs
def test_report_opens_without_console_errors_and_every_image_loads(browser, rep):
    browser.events.clear()
    browser.open(rep.html.resolve().as_uri())
    images = browser.evaluate(IMAGES)
    assert browser.errors() == []
    assert len(images) == len(rep.figures) >= 5
    for alt, complete, width, height in images:
        assert complete and width > 0 and height > 0, alt
    assert browser.evaluate("document.title").startswith("T-MCL report")
    assert "T-MCL" in browser.evaluate("document.querySelector('table').innerText")


def test_the_check_sees_broken_images_and_console_errors(browser, tmp_path):
    """The harness itself: a page with a broken image and a console error fails both checks."""
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><head><title>x</title></head><body>'
                    '<img alt="bad" src="data:image/png;base64,AAAA"><script>console.error("boom")</script>'
                    '</body></html>')
    browser.events.clear()
    browser.open(page.as_uri())
    images = browser.evaluate(IMAGES)
    assert images == [["bad", True, 0, 0]]
    assert any(re.search(r"console: boom", e) for e in browser.errors())
