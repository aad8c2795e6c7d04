"""The benchmarks run and report what the issues ask for (their numbers are not judged here: speed is
measured in bench/, never asserted in tests)."""

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from bench import common

# No benchmark starts Ray, an MLflow server or a tmcl run (bench imports neither workers nor mlflow): these
# run in `make test-fast` too.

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
        "bench.planner", "--preset", "small", "--envs", "2", "--calls", "1", "2", "--json", str(out), "--profile"
    )
    assert p.returncode == 0, p.stderr
    assert "aten::bmm" in p.stderr  # the profile's operator table: where the time goes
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
    assert r["envs"] == 2 and r["dtype"] == "float32" and r["device"] == "cpu" and r["tf32"] is False
    assert r["seconds_per_action"] > 0 and r["gflop_per_action"] > 0
    assert math.isclose(r["ratio"], r["gflops"] / r["ceiling_gflops"], rel_tol=1e-9)
    assert math.isclose(r["gflops"], r["gflop_per_action"] / r["seconds_per_action"], rel_tol=1e-9)
    assert r["reference"]["seconds_per_action"] > 0 and r["speedup_vs_reference"] > 0
    assert r["malloc"] and r["command"].startswith("python -m bench.planner")


def test_baselines_benchmark_reports_each_method_at_the_paper_configuration():
    p = run_bench("bench.baselines", "--env", "pendulum", "--calls", "0", "1")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout[p.stdout.index("{") :])
    assert set(r["methods"]) == {"tmcl", "grbal", "rebal"} and r["methods"]["tmcl"]["vs_tmcl"] == 1.0
    for m in r["methods"].values():
        assert m["seconds_per_action"] > 0 and m["gflop_per_action"] > 0
        assert math.isclose(m["gflops"], m["gflop_per_action"] / m["seconds_per_action"], rel_tol=1e-9)
    # FLOPs counted from the paper configuration: T-MCL's ensemble is several times GrBAL's MLP and ReBAL's LSTM
    g = {k: v["gflop_per_action"] for k, v in r["methods"].items()}
    assert g["tmcl"] > 3 * g["grbal"] > 3 * g["rebal"] / 2


@pytest.mark.slow  # minutes on 2 busy cores: out of the default suite's 20 minutes
def test_pearl_learning_checks_report_their_verdicts():
    p = run_bench("bench.pearl_learning", "--rounds", "2", "--episodes", "1", "--eval-episodes", "1")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout[p.stdout.index("{") :])
    s = r["sac"]
    assert len(s["curve"]) == len(s["eval_curve"]) == 2 and s["passes"] == (s["final_eval"] > -400)
    assert math.isclose(s["final_eval"], sum(s["eval_curve"]) / 2)
    assert 0 <= r["posterior"]["probe_accuracy"] <= 1 and isinstance(r["posterior"]["passes"], bool)


def test_train_step_benchmark_reports_both_variants():
    p = run_bench("bench.train_step", "--steps", "2", "--blocks", "1", "--no-trainer", "--threads", "1")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout[p.stdout.index("{") :])
    assert set(r["steps_per_s"]) == {"batched", "loop"} and r["device"] == "cpu"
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


def test_cuda_benchmarks_refuse_a_machine_without_cuda():
    for module in ("bench.planner", "bench.train_step"):
        p = run_bench(module, "--device", "cuda")
        assert p.returncode == 2 and "sees no CUDA device" in p.stderr, (module, p.stderr[-500:])


def test_cost_counts_planning_and_fitting_with_the_throughputs_it_names():
    from bench import cost
    from tmcl import config

    # fitting: Pendulum's paper fits are 5 epochs; CaDM's F = 5 pairs per anchor, 200-step episodes
    cfg = config.resolve("pendulum", "tmcl", "paper", 0)
    pairs = 200 * 5 - (4 + 3 + 2 + 1)
    assert cost.gradient_steps(cfg) == sum(5 * -(-(i + 1) * 10 * pairs // 256) for i in range(10))
    pets = config.resolve("pendulum", "pets", "paper", 0)  # no CaDM losses: one sample per transition
    assert cost.gradient_steps(pets) == sum(5 * -(-(i + 1) * 10 * 200 // 256) for i in range(10))
    p = subprocess.run(
        [sys.executable, "-m", "bench.cost", "--planner-gflops", "1000", "--fit-steps-per-s", "100"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,  # it builds 126 models: minutes on 2 busy cores
    )
    assert p.returncode == 0, p.stderr
    assert "planning at 1000 GFLOP/s" in p.stdout and "fitting at 100 gradient steps/s" in p.stdout
    total = next(line for line in p.stdout.splitlines() if line.startswith("all six")).split()
    grad_steps, plan_h, fit_h, total_h, on_demand, spot = (float(x.replace(",", "")) for x in total[-6:])
    assert math.isclose(fit_h, grad_steps / 100 / 3600, rel_tol=1e-3)
    assert math.isclose(total_h, plan_h + fit_h, rel_tol=1e-3)
    assert math.isclose(on_demand, total_h * cost.PRICE_ON_DEMAND, abs_tol=1) and math.isclose(
        spot, total_h * cost.PRICE_SPOT, abs_tol=1)
    documented = next(line for line in p.stdout.splitlines() if line.startswith("docs' command")).split()
    halfcheetah = next(line for line in p.stdout.splitlines() if line.startswith("halfcheetah")).split()
    assert documented[2:8] == halfcheetah[3:9]  # the command the docs run is the HalfCheetah sweep


# two quiet CPU entries and one GPU entry, as bench.planner and bench.train_step write them
RESULTS_TEXT = """# Benchmark results

## planner, 2026-01-01T00:00:00: preset paper, B = 10, float32
- malloc: glibc default; torch 2.13.0+cpu, 2 threads; load average before/after 0.40/1.90, CPU seconds per wall second 1.99
- planner (fused path): 1.0 s/action (10 s/call), 158.8 GFLOP/action, 150.0 GFLOP/s, ratio 0.70

## planner, 2026-01-02T00:00:00: preset paper, B = 10, float32 (TF32), cuda (NVIDIA H100)
- malloc: glibc default; torch 2.13.0, 2 threads; load average before/after 3.00/3.00, CPU seconds per wall second 1.00
- planner (fused path): 0.004 s/action (0.04 s/call), 158.8 GFLOP/action, 40000.0 GFLOP/s, ratio 0.10

## planner, 2026-01-03T00:00:00: preset paper, B = 1, float32, cpu
- malloc: glibc default; torch 2.13.0+cpu, 2 threads; load average before/after 0.10/1.90, CPU seconds per wall second 1.99
- planner (fused path): 0.9 s/action (0.9 s/call), 158.8 GFLOP/action, 176.0 GFLOP/s, ratio 0.75

## planner, 2026-01-04T00:00:00: preset paper, B = 10, float32, cpu
- malloc: glibc default; torch 2.13.0+cpu, 2 threads; load average before/after 0.30/1.80, CPU seconds per wall second 1.99
- planner (fused path): 0.95 s/action (9.5 s/call), 158.8 GFLOP/action, 170.0 GFLOP/s, ratio 0.72

## train_step, 2026-01-01T00:00:00: halfcheetah, E=5 H=3 K=10 hidden=[200, 200, 200, 200] batch=256
- malloc: glibc default; torch 2.13.0+cpu, 2 threads; load average before/after 0.50/1.50
- Trainer.fit end to end (F = 5 samples per anchor, backward model, window scoring): 35.0 steps/s
"""

BUSY = """
## planner, 2026-01-05T00:00:00: preset paper, B = 10, float32, cpu
- malloc: glibc default; torch 2.13.0+cpu, 2 threads; load average before/after 1.80/2.60, CPU seconds per wall second 1.20
- planner (fused path): 2.5 s/action (25 s/call), 158.8 GFLOP/action, 63.5 GFLOP/s, ratio 0.30

## train_step, 2026-01-05T00:10:00: halfcheetah, E=5 H=3 K=10 hidden=[200, 200, 200, 200] batch=256, cpu
- malloc: glibc default; torch 2.13.0+cpu, 2 threads; load average before/after 2.10/2.40
- Trainer.fit end to end (F = 5 samples per anchor, backward model, window scoring): 9.0 steps/s
"""


def cost_main(cost, *args: str) -> str:
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cost.main(list(args)) == 0
    return out.getvalue()


def test_the_cpu_basis_is_the_median_of_quiet_entries_and_a_busy_newer_one_does_not_move_it(tmp_path, monkeypatch):
    from bench import cost

    planner = cost.measured(RESULTS_TEXT, "planner", "cpu")
    assert planner.value == 160.0 and planner.source.startswith("MEASURED")  # median of 150 and 170; B = 1 and the GPU's not taken
    assert "planner, 2026-01-01T00:00:00: 150" in planner.source and "2026-01-04" in planner.source
    assert "2026-01-03" not in planner.source and "2026-01-02" not in planner.source
    assert cost.measured(RESULTS_TEXT, "fit", "cpu").value == 35.0
    gpu = cost.measured(RESULTS_TEXT, "planner", "cuda")
    assert gpu.value == 40000.0 and "2026-01-02" in gpu.source  # a GPU's entry whatever its host's load
    path = tmp_path / "RESULTS.md"
    path.write_text(RESULTS_TEXT)
    monkeypatch.setattr(cost, "RESULTS", path)
    before = cost_main(cost, "--device", "cpu")
    assert "planning at 160 GFLOP/s  (cpu; MEASURED: median of 2 quiet entries" in before
    assert "fitting at 35 gradient steps/s  (cpu; MEASURED" in before
    path.write_text(RESULTS_TEXT + BUSY)  # one more run of each on a busy machine, the newest entries
    assert cost.measured(path.read_text(), "planner", "cpu") == planner
    assert cost_main(cost, "--device", "cpu") == before  # the same hours, line for line
    # without a quiet entry: one line naming the benchmark to run or the option
    path.write_text(BUSY)
    p = subprocess.run([sys.executable, "-c", f"import bench.cost as c, pathlib; c.RESULTS = pathlib.Path({str(path)!r}); "
                        "c.main(['--device', 'cpu'])"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "no planner figure measured on a quiet CPU" in p.stderr and "--planner-gflops" in p.stderr


def test_the_gpu_basis_is_the_roofline_with_every_figure_labelled(tmp_path, monkeypatch):
    from bench import cost

    path = tmp_path / "RESULTS.md"
    path.write_text(RESULTS_TEXT)
    monkeypatch.setattr(cost, "RESULTS", path)
    out = cost_main(cost)
    assert "planning on the A10G's roofline" in out and "ASSUMED: vendor spec" in out
    assert f"fitting at {cost.ASSUMED_GPU_FIT:g} gradient steps/s  (cuda; ASSUMED" in out
    assert "the prices are ASSUMED" in out
    # the H100 entry is shown beside the roofline, not taken as the A10G's basis
    assert "a GPU's planner as measured: 40000 GFLOP/s (MEASURED: median of 1 entries" in out
    # each GPU's row: max(FLOPs / peak, bytes / bandwidth) of the documented run's action
    r = cost.per_run("halfcheetah", "tmcl", {})
    for g in cost.GPUS.values():
        row = next(line for line in out.splitlines() if line.startswith(g.name + ", "))
        ms, bound = row.split()[-3], row.split()[-2]
        compute, memory = r["flop"] / (g.tf32 * 1e12), r["bytes"] / (g.bandwidth * 1e9)
        assert math.isclose(float(ms), 1e3 * max(compute, memory), abs_tol=0.01), (g.name, row)
        assert bound == ("memory" if memory > compute else "compute")
    # planning hours: planned actions x the roofline's seconds, summed over the sweep's variants and seeds
    from tmcl.sweeps import SWEEPS

    runs = [cost.per_run("halfcheetah", v.method, dict(v.overrides)) for v in SWEEPS["paper"].variants]
    hours = 3 * sum(x["planned"] * cost.GPUS["A10G"].seconds(x["flop"], x["bytes"], x["tf32"])[0] for x in runs) / 3600
    row = next(line for line in out.splitlines() if line.startswith("halfcheetah")).split()
    assert math.isclose(float(row[-5].replace(",", "")), hours, abs_tol=0.05)


def test_the_cluster_guide_quotes_only_what_bench_cost_prints():
    """docs/cluster.md's cost section: each block after `$ python -m bench.cost ...` is that command's output
    over the repository's bench/RESULTS.md, line for line ("..." leaves lines out)."""
    import shlex

    from bench import cost

    guide = (ROOT / "docs" / "cluster.md").read_text()
    section = guide[guide.index("### What it costs"):guide.index("## Roles for the nodes")]
    blocks = re.findall(r"```\n\$ python -m bench\.cost([^\n]*)\n(.*?)```", section, re.S)
    assert len(blocks) == 2, blocks
    for args, quoted in blocks:
        printed = cost_main(cost, *shlex.split(args)).splitlines()
        lines = [line for line in quoted.splitlines() if line != "..."]
        assert lines and all(line in printed for line in lines), (args, [x for x in lines if x not in printed])
    readme = " ".join((ROOT / "README.md").read_text().split())
    out = cost_main(cost).splitlines()
    documented, total = (next(line for line in out if line.startswith(k)).split("   (")[0].split()
                         for k in ("docs' command", "all six"))
    assert f"{documented[-3]} GPU-hours for this HalfCheetah command and {total[-3]} for all six" in readme


def test_the_roofline_arithmetic_on_a_small_config():
    """PETS' smoke configuration on Pendulum: the bytes of one planning call counted by hand from the traffic
    model (each layer reads its input and weights and writes its output, a SiLU reads and writes it again,
    the tail's passes), the FLOPs from bench.planner.flop_count, and the roofline's max of the two."""
    from bench import cost
    from bench.planner import flop_count
    from tmcl import config
    from tmcl.experiment import make_model
    from tmcl.families.ensemble import TAIL_PASSES, plan_bytes

    cfg = config.resolve("pendulum", "pets", "smoke", 0)
    model = make_model(cfg)
    p, b = cfg.plan, 2
    e, w, d = model.ensemble_size, model.config.hidden_sizes, model.obs_dim
    assert (model.num_heads, model.encoder, len(w)) == (1, None, 2)  # one head, no context: the plain MLP
    x = model.transforms.input_dim + model.act_dim
    rows = e * b * p.candidates * p.particles_per_member
    per_step = (rows * x + e * (x + 1) * w[0] + rows * w[0] + 2 * rows * w[0]  # layer 1 and its SiLU
                + rows * w[0] + e * (w[0] + 1) * w[1] + rows * w[1] + 2 * rows * w[1]  # layer 2 and its SiLU
                + rows * w[1] + e * (w[1] + 1) * 2 * d + rows * 2 * d  # the head: mean and log-variance
                + TAIL_PASSES * rows * d)
    nbytes = 4 * p.iterations * p.horizon * per_step
    assert plan_bytes(model, cfg, b)["total"] == nbytes
    flop = flop_count(model, p, b)["total"]
    assert flop == p.iterations * p.horizon * rows * 2 * (x * w[0] + w[0] * w[1] + w[1] * 2 * d)
    gpu = cost.GPU("test", fp32=1.0, tf32=2.0, bandwidth=1.0, node="")  # 1 TFLOP/s, 1 GB/s: memory-bound
    assert gpu.seconds(flop, nbytes, tf32=False) == (nbytes / 1e9, "memory")
    fast_memory = cost.GPU("test", fp32=1.0, tf32=2.0, bandwidth=1e6, node="")
    assert fast_memory.seconds(flop, nbytes, tf32=True) == (flop / 2e12, "compute")
    assert fast_memory.seconds(flop, nbytes, tf32=False) == (flop / 1e12, "compute")
    # per_run: per planned action, one call of B = run.envs_per_worker envs divided among them
    r = cost.per_run("pendulum", "pets", {})
    paper = config.resolve("pendulum", "pets", "paper", 0)
    pm = make_model(paper)
    assert r["envs"] == paper.run.envs_per_worker
    assert math.isclose(r["bytes"], plan_bytes(pm, paper, r["envs"])["total"] / r["envs"])
    assert math.isclose(r["flop"], flop_count(pm, paper.plan, r["envs"])["total"] / r["envs"])


def test_peer_benchmark_without_its_venv_says_how_to_make_one(tmp_path):
    p = run_bench("bench.peer", "--venv", str(tmp_path / "absent"))
    assert p.returncode == 2 and "python -m bench.peer --setup" in p.stderr and str(tmp_path / "absent") in p.stderr


def test_pearl_learning_sb3_reference_needs_its_package_or_runs():
    import importlib.util

    p = run_bench("bench.pearl_learning", "--check", "sb3", "--rounds", "1", "--episodes", "1")
    if importlib.util.find_spec("stable_baselines3") is None:  # not a dependency: a clear refusal
        assert p.returncode != 0 and "pip install stable-baselines3" in p.stderr
    else:
        assert p.returncode == 0, p.stderr
        assert json.loads(p.stdout[p.stdout.index("{") :])["sb3"]["eval_curve"] == []  # 200 steps: no evaluation yet


def test_planner_benchmark_at_a_cpu_preset_plans_pendulum():
    p = run_bench("bench.planner", "--preset", "quick", "--envs", "2", "--calls", "1", "1", "--no-reference")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout[p.stdout.index("{") :])
    assert r["preset"] == "quick" and r["fused"] and 0 < r["gflop_per_action"] < 10  # Pendulum's small planner


def test_planner_benchmark_in_bfloat16_needs_bf16_kernels_or_runs():
    from tmcl.planning import native_bfloat16

    p = run_bench("bench.planner", "--preset", "small", "--envs", "1", "--calls", "0", "1", "--no-reference",
                  "--dtype", "bfloat16")
    if native_bfloat16("cpu"):
        assert p.returncode == 0, p.stderr
        assert json.loads(p.stdout[p.stdout.index("{") :])["dtype"] == "bfloat16"
    else:  # a call would take minutes: refused, with the command that measures why
        assert p.returncode == 2 and "no bfloat16 matmul kernels" in p.stderr and "--ceilings" in p.stderr, p.stderr


@pytest.mark.slow
def test_planner_benchmark_measures_both_dtypes_ceilings():
    p = run_bench("bench.planner", "--ceilings", "--preset", "small")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout[p.stdout.index("{") :])
    assert set(r["ceilings"]) == {"float32", "bfloat16"} and isinstance(r["native_bfloat16"], bool)
    for key, ratio in r["bfloat16_over_float32"].items():
        assert ratio > 0 and math.isclose(ratio, r["ceilings"]["bfloat16"][key] / r["ceilings"]["float32"][key])
    assert r["cpu"] and r["processor"]


def test_cartpole_horizon_benchmark_plans_one_exact_episode_per_mass(tmp_path):
    out = tmp_path / "h.json"
    p = run_bench("bench.cartpole_horizon", "--preset", "smoke", "--horizons", "3", "--masses", "0.5", "3.0",
                  "--json", str(out))
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert list(r) == ["3"] and [e["mass"] for e in r["3"]] == [0.5, 3.0]
    for e in r["3"]:  # an episode ends early exactly when the cart left the track
        assert (e["steps"] < 500) == e["left_track"] and 0 <= e["upright_steps"] <= e["steps"]
        assert -e["steps"] <= e["return"] <= e["steps"]  # cos theta' per step (the package's v0 reward)
    assert "mean return" in p.stdout


def test_early_stop_benchmark_fits_a_runs_store_both_ways(tmp_path):
    import numpy as np
    import torch

    from tmcl.data import TrajectoryStore

    rng = np.random.default_rng(0)
    store = TrajectoryStore(3, 1)
    for i in range(12):
        obs = rng.normal(size=(21, 3)).astype(np.float32)
        store.add(obs, rng.uniform(-1, 1, (20, 1)).astype(np.float32), np.zeros(20, np.float32), 1.0, seed=i)
    (tmp_path / "checkpoints").mkdir()
    torch.save({"learner": {"store": store.state_dict()}}, tmp_path / "checkpoints" / "latest.pt")
    p = run_bench("bench.early_stop", str(tmp_path), "--preset", "smoke", "--threads", "1")
    assert p.returncode == 0, p.stderr
    rows = [ln.split() for ln in p.stdout.splitlines()[-4:]]
    assert [(r[0], r[1]) for r in rows] == [("grbal", "False"), ("grbal", "True"), ("rebal", "False"), ("rebal", "True")]
    assert all(float(r[2]) >= 0 for r in rows)
    assert int(rows[0][3]) == 2 and int(rows[2][3]) == 2  # off: every epoch of the smoke preset
    assert 1 <= int(rows[1][3]) <= 2 and 1 <= int(rows[3][3]) <= 2


def _smoke_checkpoint(run_dir: Path, method: str = "tmcl") -> None:
    """A run directory holding what a run's last checkpoint holds for bench.main_job: config, iteration,
    history, the trainer's state after one fit, the store (random episodes of Pendulum's shape)."""
    import numpy as np
    import torch

    from tmcl.config import resolve
    from tmcl.data import TrajectoryStore
    from tmcl.experiment import make_model, make_trainer

    cfg = resolve("pendulum", method, "smoke")
    rng = np.random.default_rng(0)
    store = TrajectoryStore(3, 1)
    for i in range(4):
        obs = rng.normal(size=(31, 3)).astype(np.float32)
        store.add(obs, rng.uniform(-1, 1, (30, 1)).astype(np.float32), np.zeros(30, np.float32), 1.0, seed=i)
    state = {"config": cfg.model_dump(mode="json"), "iteration": 0,
             "history": [{"time/fit_s": 1.5, "time/iteration_s": 2.0}]}
    if cfg.algo == "ensemble":
        trainer = make_trainer(cfg, make_model(cfg))
        trainer.fit(store, 0)
        state["learner"] = {"trainer": trainer.state_dict(), "store": store.state_dict()}
    (run_dir / "checkpoints").mkdir(parents=True)
    torch.save(state, run_dir / "checkpoints" / "latest.pt")


def test_main_job_benchmark_prints_a_runs_floor_and_its_phases(tmp_path):
    _smoke_checkpoint(tmp_path / "run")
    p = run_bench("bench.main_job", str(tmp_path / "run"), "--steps", "3", "--epochs", "1", "--cores", "2")
    assert p.returncode == 0, p.stderr
    out = p.stdout
    # the smoke preset: 2 iterations, 1 random; the run's own planned chunks and its phase times
    assert "floor over 2 cores" in out and "floor, matmuls at the square ceiling" in out
    gflop = [float(x) for x in re.findall(r"planning ([\d.e+]+) GFLOP, fitting ([\d.e+]+) GFLOP", out)[0]]
    assert all(g > 0 for g in gflop)  # the profiler counted the matmuls of both
    assert "fit 1.5" in out and "iteration 2.0" in out


def test_main_job_benchmark_refuses_what_it_cannot_read(tmp_path):
    p = run_bench("bench.main_job", str(tmp_path))
    assert p.returncode != 0 and "checkpoint" in p.stderr and "Traceback" not in p.stderr
    _smoke_checkpoint(tmp_path / "grbal", method="grbal")
    p = run_bench("bench.main_job", str(tmp_path / "grbal"))
    assert p.returncode != 0 and "'grbal' family" in p.stderr and "Traceback" not in p.stderr
    (tmp_path / "corrupt" / "checkpoints").mkdir(parents=True)
    (tmp_path / "corrupt" / "checkpoints" / "latest.pt").write_bytes(b"not a checkpoint")
    p = run_bench("bench.main_job", str(tmp_path / "corrupt"))
    assert p.returncode != 0 and "not a readable run checkpoint" in p.stderr and "Traceback" not in p.stderr


def test_return_noise_reads_a_reference_cache_and_prints_each_groups_standard_error(tmp_path, capsys):
    from bench import return_noise

    cache = tmp_path / "references"
    cache.mkdir()
    # two cached reference records of the heavy group (as workers/runtime/references.py writes them), one of another length
    for i, (returns, length) in enumerate((([200.0, 210.0], 50), ([220.0, 205.0], 50), ([1.0, 2.0], 60))):
        (cache / f"{i}.json").write_text(json.dumps({"env": "halfcheetah", "episode_len": length,
                                                     "params": [2.75, 3.0], "returns": returns}))
    return_noise.main(["--cache", str(cache), "--episode-len", "50", "--random", "3", "--episodes", "4",
                       "--no-results"])
    out = capsys.readouterr().out
    assert "group 0 (0.1, 0.15): fewer than 2 exact-dynamics episodes" in out  # none cached for it
    line = next(ln for ln in out.splitlines() if ln.startswith("group 1"))
    assert "exact dynamics 208.8 (sd 8.5, 4 episodes)" in line and "random" in line  # the 60-step record left out
    ses = [float(x) for x in re.findall(r"N = 0 / 0.5 / 1: ([\d.]+) / ([\d.]+) / ([\d.]+)", out)[0]]
    assert all(0 < x < 1 for x in ses)


def test_cost_reads_the_fit_bench_at_the_paper_preset_only():
    from bench import cost

    quiet = "- malloc: glibc default; torch 2.13.0+cpu, 2 threads; load average before/after 0.20/1.50"
    text = f"""# Benchmark results

## fit, 2026-01-02T00:00:00: preset paper, halfcheetah, 16000 transitions, cpu
{quiet}
- tmcl: 310 steps, 900.0 GFLOP (matmuls), 10.00 s/epoch, 31.0 steps/s, 90.0 GFLOP/s, 0.45 of the ceiling
- pets: 63 steps, 20.0 GFLOP (matmuls), 1.00 s/epoch, 63.0 steps/s, 20.0 GFLOP/s, 0.10 of the ceiling

## fit, 2026-01-03T00:00:00: preset study-scaling, halfcheetah, 16000 transitions, cpu
{quiet}
- tmcl: 310 steps, 301.0 GFLOP (matmuls), 7.00 s/epoch, 44.3 steps/s, 43.0 GFLOP/s, 0.46 of the ceiling
"""
    fit = cost.measured(text, "fit", "cpu")
    assert fit.value == 31.0 and "fit, 2026-01-02" in fit.source and "2026-01-03" not in fit.source
