"""What a full ``paper`` sweep costs: env steps, planning FLOPs, gradient steps, and device-hours for both.

    python -m bench.cost [--seeds 3] [--planner-gflops G] [--fit-steps-per-s S] [--device cuda|cpu]

Counts, not timings. Per run, from the resolved ``paper`` configuration of each env and variant:

- **planning**: planned actions follow the protocol (10 iterations of 10 training episodes, iteration 0
  random, then the evaluation episodes of every test group after each iteration), each costing the
  matmul FLOPs ``bench.planner.flop_count`` derives from the configuration;
- **fitting**: one fit per iteration on everything collected so far (the data grows by
  ``run.train_episodes`` episodes per iteration), ``train.epochs`` epochs each; an epoch is
  ceil(samples / batch) gradient steps, a sample being an (anchor, target) pair of CaDM's F-step loss
  (``train.segments=window``) or M transitions of a segment (``random``). GrBAL counts its outer steps,
  ReBAL its steps on batches of whole episodes, PEARL its SAC updates (``bench.baselines`` counts their
  planning FLOPs; PEARL's "planning" is one policy forward per action); their hours use the same steps/s
  as the ensemble's, although each of their steps differs in size.

Hours divide the counts by a throughput per device: ``--planner-gflops`` (sustained planner GFLOP/s, as
``bench.planner`` measures at B = 10) and ``--fit-steps-per-s`` (gradient steps per second of T-MCL's fit
at the paper's sizes: ``bench.fit --preset paper``'s tmcl epoch, or ``Trainer.fit`` end to end as
``bench.train_step`` measures it). Their defaults are the latest such figures in bench/RESULTS.md for
``--device`` (default: cuda where RESULTS.md has a cuda figure, else cpu); the output says which entry
each came from. A ``bench.fit`` entry at another preset (the study's 3 x 64 networks) is not the paper's
step, and is not read.
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass

from bench.baselines import flops_per_call
from bench.common import RESULTS, family_cost
from tmcl import config
from tmcl.envs import SPECS
from tmcl.experiment import make_model
from tmcl.sweeps import SWEEPS


def gradient_steps(cfg) -> int:
    """Gradient steps of all the fits of one run: the family's own count (``tmcl.families``)."""
    return family_cost(cfg, "gradient_steps")(cfg)


def per_run(env: str, method: str, overrides: dict) -> dict[str, float]:
    cfg = config.resolve(env, method, "paper", 0, overrides)
    spec, r = SPECS[env], cfg.run
    T = r.episode_len or spec.episode_len
    flop = flops_per_call(cfg, make_model(cfg), 1)
    train_steps = r.iterations * r.train_episodes * T
    planned_train = (r.iterations - r.random_iterations) * r.train_episodes * T
    planned_eval = r.iterations * r.eval_episodes * len(spec.test_groups) * T
    planned = planned_train + planned_eval
    return {
        "env_steps": train_steps + planned_eval,
        "planned": planned,
        "flop": planned * flop,
        "grad_steps": gradient_steps(cfg),
        "gflop_per_action": flop / 1e9,
    }


# ----- throughputs from bench/RESULTS.md ------------------------------------------------------------
@dataclass(frozen=True)
class Measured:
    value: float
    source: str  # the RESULTS.md section heading it came from


PLANNER_LINE = re.compile(r"^- planner \(.*?\): .*?, ([\d.]+) GFLOP/s, ratio", re.M)
FIT_LINE = re.compile(r"^- Trainer\.fit end to end .*?: ([\d.]+) steps/s", re.M)
FIT_EPOCH_LINE = re.compile(r"^- tmcl: \d+ steps, .*?, ([\d.]+) steps/s", re.M)  # bench.fit's tmcl epoch


def _sections(text: str) -> list[tuple[str, str]]:
    parts = re.split(r"^## ", text, flags=re.M)[1:]
    return [(p.splitlines()[0].strip(), p) for p in parts]


def _device(heading: str) -> str:
    """The device of a RESULTS.md heading (entries from before devices were recorded ran on the CPU)."""
    return "cuda" if re.search(r", cuda\b", heading) else "cpu"


def latest(text: str, kind: str, device: str) -> Measured | None:
    """The newest figure of ``kind`` ("planner": paper preset at B = 10, float32; "fit": T-MCL's fit at the
    paper preset, from bench.fit or bench.train_step) measured on ``device``."""
    found = None
    for heading, body in _sections(text):
        if _device(heading) != device:
            continue
        if kind == "planner" and heading.startswith("planner,") and "preset paper, B = 10, float32" in heading:
            m = PLANNER_LINE.search(body)
        elif kind == "fit" and heading.startswith("train_step,"):
            m = FIT_LINE.search(body)
        elif kind == "fit" and heading.startswith("fit,") and "preset paper," in heading:
            m = FIT_EPOCH_LINE.search(body)
        else:
            continue
        if m:
            found = Measured(float(m.group(1)), heading)
    return found


# Where no GPU figure is measured yet, the GPU basis is these, labelled ASSUMED wherever they are used: the
# planner at 5 ms per action at B = 10 (~31,760 GFLOP/s at the paper's size) and the learner at 20x the 2-core
# CPU (700 steps/s). `make gpu-check` (docs/cluster.md, step 6) measures the real ones into bench/RESULTS.md.
ASSUMED_GPU = {"planner": 31760.0, "fit": 700.0}
# dollars per node hour of the cluster file's GPU node (g5.xlarge: one A10G), ASSUMED: AWS's on-demand list
# price in us-east-1, and a typical spot price there; give your region's with --price-on-demand / --price-spot
PRICE_ON_DEMAND, PRICE_SPOT = 1.006, 0.40
# the command docs/cluster.md runs: the paper sweep on HalfCheetah
DOCUMENTED_ENVS = ("halfcheetah",)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--device", choices=("cuda", "cpu"), help="whose throughputs are the basis (default cuda: "
                   "measured where bench/RESULTS.md has them, else ASSUMED)")
    p.add_argument("--planner-gflops", type=float, help="sustained planner GFLOP/s per device")
    p.add_argument("--fit-steps-per-s", type=float, help="Trainer.fit gradient steps per second per device")
    p.add_argument("--price-on-demand", type=float, default=PRICE_ON_DEMAND,
                   help=f"dollars per GPU node hour on demand (default {PRICE_ON_DEMAND}, ASSUMED: g5.xlarge, us-east-1)")
    p.add_argument("--price-spot", type=float, default=PRICE_SPOT,
                   help=f"dollars per GPU node hour at the spot price (default {PRICE_SPOT}, ASSUMED)")
    args = p.parse_args(argv)
    text = RESULTS.read_text() if RESULTS.is_file() else ""
    device = args.device or "cuda"
    rates = {}
    for kind, given in (("planner", args.planner_gflops), ("fit", args.fit_steps_per_s)):
        if given is not None:
            rates[kind] = Measured(given, "given on the command line")
        else:
            rates[kind] = latest(text, kind, device)
            if rates[kind] is None and device == "cuda":
                rates[kind] = Measured(ASSUMED_GPU[kind], "ASSUMED: no GPU figure in bench/RESULTS.md yet "
                                                          "(make gpu-check measures one)")
            if rates[kind] is None:
                flag = "--planner-gflops" if kind == "planner" else "--fit-steps-per-s"
                p.error(f"bench/RESULTS.md has no {kind} figure measured on {device}: pass {flag}")
    plan_rate, fit_rate = rates["planner"], rates["fit"]
    sweep = SWEEPS["paper"]
    print(f"paper sweep: {len(sweep.variants)} variants x {args.seeds} seeds per env, one {device} per run")
    print(f"planning at {plan_rate.value:g} GFLOP/s  ({device}; {plan_rate.source})")
    print(f"fitting at {fit_rate.value:g} gradient steps/s  ({device}; {fit_rate.source})")
    print()
    cols = f"{'env':17} {'GFLOP/act':>9} {'env steps':>11} {'planned':>11} {'PFLOP':>7} {'grad steps':>12}"
    dollars = device == "cuda"
    money = f" {'$ on-dem':>9} {'$ spot':>8}" if dollars else ""
    print(f"{cols} {'plan h':>8} {'fit h':>8} {'total h':>8}{money}")
    keys = ("env_steps", "planned", "flop", "grad_steps")
    total, documented = dict.fromkeys(keys, 0.0), dict.fromkeys(keys, 0.0)

    def hours(t: dict[str, float]) -> tuple[float, float]:
        return t["flop"] / (plan_rate.value * 1e9) / 3600, t["grad_steps"] / fit_rate.value / 3600

    def line(name: str, gflop: str, t: dict[str, float]) -> str:
        ph, fh = hours(t)
        cost = f" {(ph + fh) * args.price_on_demand:9,.0f} {(ph + fh) * args.price_spot:8,.0f}" if dollars else ""
        return (f"{name:17} {gflop:>9} {t['env_steps']:11,.0f} {t['planned']:11,.0f} {t['flop'] / 1e15:7,.0f} "
                f"{t['grad_steps']:12,.0f} {ph:8,.1f} {fh:8,.1f} {ph + fh:8,.1f}{cost}")

    for env in SPECS:
        runs = [per_run(env, v.method, dict(v.overrides)) for v in sweep.variants]
        env_total = {k: args.seeds * sum(r[k] for r in runs) for k in keys}
        for k in keys:
            total[k] += env_total[k]
            if env in DOCUMENTED_ENVS:
                documented[k] += env_total[k]
        print(line(env, f"{runs[0]['gflop_per_action']:.1f}", env_total))
    print(line("all six", "", total))
    print()
    print(line("docs' command", "", documented) + "   (tmcl sweep paper --env halfcheetah: docs/cluster.md)")
    if dollars:
        print(f"\ndollars: {device} hours x ${args.price_on_demand:g} per GPU node hour on demand, ${args.price_spot:g} "
              "spot (one GPU per g5.xlarge node; the head's few dollars a day not counted)"
              + ("; the prices are ASSUMED (us-east-1): give yours" if (args.price_on_demand, args.price_spot) ==
                 (PRICE_ON_DEMAND, PRICE_SPOT) else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
