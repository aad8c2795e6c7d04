"""What a full ``paper`` sweep costs: env steps, planning FLOPs, and GPU-hours at a given throughput.

    python -m bench.cost [--tflops 50] [--seeds 3]

Counts, not timings: planned actions follow the protocol (PAPER.md §1: 10 iterations of 10 training
episodes, iteration 0 random, then 10 evaluation episodes per test group), and each planned action
costs the matmul FLOPs ``bench.planner.flop_count`` derives from the paper configuration of that env.
GPU-hours divide the FLOPs by an *assumed* sustained throughput (``--tflops``); measure that with
``python -m bench.planner`` on the GPU and pass it in.
"""

from __future__ import annotations

import argparse

from bench.planner import flop_count
from sweeps.registry import SWEEPS
from tmcl import config
from tmcl.envs import SPECS
from tmcl.experiment import make_model


def per_run(env: str, method: str, overrides: dict) -> dict[str, float]:
    cfg = config.resolve(env, method, "paper", 0, overrides)
    spec, r = SPECS[env], cfg.run
    model = make_model(cfg)
    flop = flop_count(model, cfg.plan, 1)["total"]
    train_steps = r.iterations * r.train_episodes * spec.episode_len
    planned_train = (r.iterations - r.random_iterations) * r.train_episodes * spec.episode_len
    planned_eval = r.iterations * r.eval_episodes * len(spec.test_groups) * spec.episode_len
    planned = planned_train + planned_eval
    return {
        "train_steps": train_steps,
        "env_steps": train_steps + planned_eval,
        "planned": planned,
        "flop": planned * flop,
        "gflop_per_action": flop / 1e9,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tflops", type=float, default=50.0, help="assumed sustained planner TFLOP/s per GPU")
    p.add_argument("--seeds", type=int, default=3)
    args = p.parse_args(argv)
    sweep = SWEEPS["paper"]
    print(
        f"paper sweep: {len(sweep.variants)} variants x {args.seeds} seeds per env; "
        f"GPU-hours at an assumed {args.tflops:g} TFLOP/s"
    )
    print(f"{'env':18} {'GFLOP/action':>12} {'env steps':>12} {'planned':>12} {'PFLOP':>10} {'GPU-h':>8}")
    total = {"env_steps": 0.0, "planned": 0.0, "flop": 0.0}
    for env in SPECS:
        runs = [per_run(env, v.method, dict(v.overrides)) for v in sweep.variants]
        env_total = {k: args.seeds * sum(r[k] for r in runs) for k in total}
        for k in total:
            total[k] += env_total[k]
        gpu_h = env_total["flop"] / (args.tflops * 1e12) / 3600
        print(
            f"{env:18} {runs[0]['gflop_per_action']:12.1f} {env_total['env_steps']:12,.0f} "
            f"{env_total['planned']:12,.0f} {env_total['flop'] / 1e15:10,.0f} {gpu_h:8.1f}"
        )
    gpu_h = total["flop"] / (args.tflops * 1e12) / 3600
    print(
        f"{'all six':18} {'':12} {total['env_steps']:12,.0f} {total['planned']:12,.0f} "
        f"{total['flop'] / 1e15:10,.0f} {gpu_h:8.1f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
