"""The benchmarks run and report what the issues ask for (their numbers are not judged here: speed is
measured in bench/, never asserted in tests)."""

import json
import math
import subprocess
import sys
from pathlib import Path

from bench import common

ROOT = Path(__file__).resolve().parents[1]


def run_bench(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", module, *args, "--no-results", "--malloc", "inherit"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_planner_benchmark_json(tmp_path):
    out = tmp_path / "planner.json"
    p = run_bench(
        "bench.planner", "--preset", "small", "--envs", "2", "--calls", "1", "2", "--json", str(out)
    )
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    for key in (
        "seconds_per_action",
        "gflop_per_action",
        "gflops",
        "ceiling_gflops",
        "ratio",
        "envs",
        "dtype",
    ):
        assert key in r, key
    assert r["envs"] == 2 and r["dtype"] == "float32"
    assert r["seconds_per_action"] > 0 and r["gflop_per_action"] > 0
    assert math.isclose(r["ratio"], r["gflops"] / r["ceiling_gflops"], rel_tol=1e-9)
    assert math.isclose(r["gflops"], r["gflop_per_action"] / r["seconds_per_action"], rel_tol=1e-9)
    assert r["reference"]["seconds_per_action"] > 0 and r["speedup_vs_reference"] > 0
    assert r["malloc"] and r["command"].startswith("python -m bench.planner")


def test_train_step_benchmark_reports_both_variants():
    p = run_bench("bench.train_step", "--steps", "2", "--blocks", "1", "--no-trainer", "--threads", "1")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout[p.stdout.index("{") :])
    assert set(r["steps_per_s"]) == {"batched", "loop"}
    assert r["threads"] == 1 and r["trainer_fit_steps_per_s"] is None
    assert math.isclose(
        r["speedup_batched_vs_loop"], r["steps_per_s"]["batched"] / r["steps_per_s"]["loop"], rel_tol=1e-9
    )


def test_results_file_is_appended_with_one_header(tmp_path, monkeypatch):
    path = tmp_path / "RESULTS.md"
    monkeypatch.setattr(common, "RESULTS", path)
    common.append_results(["", "## first", "- a"])
    common.append_results(["", "## second", "- b"])
    text = path.read_text()
    assert text.count("# Benchmark results") == 1
    assert text.index("## first") < text.index("## second")
