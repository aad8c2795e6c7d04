"""The HTML report in real headless Chromium: it loads without console errors and every image decodes.

Chromium is driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: JSON messages,
NUL-terminated, commands in on fd 3, answers and events out on fd 4), so no Python package is needed.
Run with ``make test-browser`` (installs Debian's chromium when missing); skipped without chromium.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import select
import shutil
import subprocess
import sys
import tempfile
import time

import pytest

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium") or (os.path.exists("/usr/bin/chromium") and "/usr/bin/chromium") or None
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--remote-debugging-pipe"]


def require_chromium() -> str:
    if not CHROMIUM:
        pytest.skip("chromium not installed: run `make test-browser`")
    return CHROMIUM


class Browser:
    """One headless Chromium with a fresh profile and one page, over the DevTools pipe."""

    def __init__(self, binary: str):
        self.profile = tempfile.mkdtemp(prefix="tmcl-chromium-")
        to_child_r, self._out = os.pipe()
        self._in, from_child_w = os.pipe()

        def fds() -> None:  # the child reads commands on fd 3 and writes messages on fd 4
            # via fds >= 10 first: dup2 onto the fd itself (the pipe may already be 3) keeps close-on-exec
            high = [fcntl.fcntl(fd, fcntl.F_DUPFD, 10) for fd in (to_child_r, from_child_w)]
            for fd, target in zip(high, (3, 4), strict=True):
                os.dup2(fd, target)

        self.proc = subprocess.Popen([binary, *FLAGS, f"--user-data-dir={self.profile}", "about:blank"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=fds,
                                     close_fds=False)
        os.close(to_child_r)
        os.close(from_child_w)
        self._buf, self._id, self.events = b"", 0, []
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            self.call(f"{domain}.enable", session=True)

    def call(self, method: str, session: bool = False, timeout: float = 30.0, **params):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        os.write(self._out, json.dumps(msg).encode() + b"\0")
        reply = self._until(lambda m: m.get("id") == self._id, timeout)
        if "error" in reply:
            raise RuntimeError(f"{method}: {reply['error']}")
        return reply["result"]

    def _until(self, done, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                msg = json.loads(raw)
                if done(msg):
                    return msg
                if "method" in msg:
                    self.events.append(msg)
            left = deadline - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                raise TimeoutError("chromium did not answer" if left <= 0 else "chromium exited")
            if select.select([self._in], [], [], left)[0]:
                self._buf += os.read(self._in, 1 << 20)

    def open(self, url: str, timeout: float = 30.0) -> None:
        self.call("Page.navigate", session=True, url=url)
        self._until(lambda m: m.get("method") == "Page.loadEventFired", timeout)

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", session=True, expression=expression, returnByValue=True, awaitPromise=True)
        return r["result"].get("value")

    def errors(self) -> list[str]:
        """Console errors, uncaught exceptions and failed loads the page produced."""
        found = []
        for ev in self.events:
            p = ev.get("params", {})
            if ev["method"] == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                found.append("console: " + " ".join(str(a.get("value", a.get("description"))) for a in p["args"]))
            elif ev["method"] == "Runtime.exceptionThrown":
                d = p["exceptionDetails"]
                found.append("exception: " + (d.get("exception", {}).get("description") or d.get("text", "")))
            elif ev["method"] == "Log.entryAdded" and p["entry"]["level"] == "error":
                found.append("log: " + p["entry"]["text"])
        return found

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout=5)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._in)
        os.close(self._out)
        shutil.rmtree(self.profile, ignore_errors=True)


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
        out = subprocess.run([sys.executable, "-m", "tmcl.cli", "train", "--env", "pendulum", "--method", method,
                              "--preset", "smoke", "--run-dir", f"run-{method}", "--tracking-uri", uri,
                              "--no-progress"], cwd=d, capture_output=True, text=True, timeout=600, env=env)
        assert out.returncode == 0, (out.stdout + out.stderr)[-4000:]
    from dashboards.report import report

    return report(d / "report", uri, experiment="tmcl", echo=lambda s: None)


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
