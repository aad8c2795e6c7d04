"""Our planner and mbrl-lib's PETS planner side by side, interleaved in one run (docs/performance.md, "Against mbrl-lib").

    python -m bench.peer --setup                 # once: a scratch venv .peer-venv with mbrl 0.2.0
    python -m bench.peer [--rounds 3] [--malloc tuned|default|both]

mbrl-lib pins libraries that clash with ours, so it lives in its own venv (``--setup`` makes it; ``--venv``
points at another). Both sides plan at the T-MCL paper configuration with HalfCheetah dimensions
(ensemble of 5 Gaussian MLPs 4 x 200 SiLU, CEM with 200 candidates, 50 elites, 5 iterations, alpha 0.1,
horizon 30, 20 particles, each particle tied to one member: mbrl-lib's ``fixed_model`` propagation), on
random weights: the same ~158 GFLOP per action. Our side is ``python -m bench.planner --envs 1`` (the
whole ``MPCAgent.act``: context, head selection and CEM); theirs is ``TrajectoryOptimizerAgent.act``.

Rounds alternate ours, theirs (A B A B ...) under each requested malloc setting (glibc reads it at start:
each side is a fresh process); the ratio is theirs / ours of the medians over the rounds. Prints JSON and
appends a dated entry to bench/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

from bench import common

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_VENV = ROOT / ".peer-venv"
MBRL = "mbrl==0.2.0"
# mbrl 0.2.0 pins hydra-core 1.0.3, which does not import on Python 3.11; these do, and mbrl runs on them
HYDRA = ("hydra-core==1.3.2", "omegaconf==2.3.0")

# The peer's side, run with the venv's python: argv = [calls, threads]; prints one JSON line.
PEER_SCRIPT = r'''
import json, sys, time
import numpy as np, torch, omegaconf, gymnasium as gym
import mbrl.env.termination_fns as termination_fns
import mbrl.models as models
import mbrl.planning as planning

calls, threads = int(sys.argv[1]), int(sys.argv[2])
torch.set_num_threads(threads)
OBS, ACT = 18, 6  # HalfCheetah


class Spaces(gym.Env):  # ModelEnv reads only the spaces of the env it wraps
    observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS,), dtype=np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ACT,), dtype=np.float32)


ensemble = models.GaussianMLP(
    in_size=OBS + ACT, out_size=OBS, device="cpu", num_layers=4, hid_size=200, ensemble_size=5,
    propagation_method="fixed_model", activation_fn_cfg={"_target_": "torch.nn.SiLU"})
wrapper = models.OneDTransitionRewardModel(ensemble, target_is_delta=True, normalize=True, learned_rewards=False)
wrapper.input_normalizer.update_stats(np.random.default_rng(1).standard_normal((512, OBS + ACT)).astype(np.float32))


def reward(act, next_obs):  # HalfCheetah's: forward velocity minus 0.1 |a|^2
    return (next_obs[:, 0] - 0.1 * act.square().sum(1))[:, None]


model_env = models.ModelEnv(Spaces(), wrapper, termination_fns.no_termination, reward,
                            generator=torch.Generator().manual_seed(1))
agent_cfg = omegaconf.OmegaConf.create({
    "_target_": "mbrl.planning.TrajectoryOptimizerAgent", "_recursive_": False,
    "planning_horizon": 30, "replan_freq": 1, "verbose": False,
    "action_lb": [-1.0] * ACT, "action_ub": [1.0] * ACT,
    "optimizer_cfg": {
        "_target_": "mbrl.planning.CEMOptimizer", "device": "cpu", "num_iterations": 5,
        "population_size": 200, "elite_ratio": 0.25, "alpha": 0.1, "lower_bound": "???",
        "upper_bound": "???", "return_mean_elites": True, "clipped_normal": False}})
agent = planning.create_trajectory_optim_agent_for_model(model_env, agent_cfg, num_particles=20)
obs = np.zeros(OBS, dtype=np.float32)
for _ in range(2):  # warm-up
    agent.act(obs)
times = []
for _ in range(calls):
    tic = time.perf_counter()
    agent.act(obs)
    times.append(time.perf_counter() - tic)
print(json.dumps({"times": times, "threads": torch.get_num_threads(), "torch": torch.__version__}))
'''


def setup(venv: Path) -> None:
    """Create ``venv`` with mbrl-lib and the torch version this project runs (so both sides use the same
    kernels)."""
    torch_pin = f"torch=={torch.__version__.split('+')[0]}"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    subprocess.run([*pip, torch_pin, MBRL], check=True)
    subprocess.run([*pip, *HYDRA], check=True)
    print(f"peer venv ready: {venv} ({torch_pin}, {MBRL})")


def _env(malloc: str) -> dict[str, str]:
    if malloc == "inherit":  # both sides under this process's setting
        return {k: v for k, v in os.environ.items() if k != "TMCL_BENCH_REEXEC"}
    env = {k: v for k, v in os.environ.items() if k not in common.TUNED_MALLOC and k != "TMCL_BENCH_REEXEC"}
    if malloc == "tuned":
        env.update(common.TUNED_MALLOC)
    return env


def run_ours(malloc: str, calls: int, dtype: str = "float32") -> list[float]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ours.json"
        cmd = [sys.executable, "-m", "bench.planner", "--envs", "1", "--dtype", dtype, "--no-reference", "--no-results",
               "--malloc", "inherit", "--calls", "2", str(calls), "--json", str(out)]
        subprocess.run(cmd, check=True, cwd=ROOT, env=_env(malloc), stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())["call_times"]


def run_peer(python: Path, malloc: str, calls: int, threads: int) -> list[float]:
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(PEER_SCRIPT)
    try:
        done = subprocess.run([str(python), f.name, str(calls), str(threads)], check=True, capture_output=True,
                              text=True, env=_env(malloc))
    finally:
        os.unlink(f.name)
    return json.loads(done.stdout.strip().splitlines()[-1])["times"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.peer", description=__doc__.split("\n\n")[0])
    p.add_argument("--setup", action="store_true", help="create the peer venv and exit")
    p.add_argument("--venv", type=Path, default=DEFAULT_VENV, help=f"the peer venv (default {DEFAULT_VENV.name})")
    p.add_argument("--rounds", type=int, default=3, help="A B rounds per malloc setting")
    p.add_argument("--calls", type=int, default=4, help="timed calls per side and round (after 2 warm-up calls)")
    p.add_argument("--malloc", choices=("tuned", "default", "both", "inherit"), default="both",
                   help="the malloc thresholds both sides start with; inherit: this process's")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                   help="our planner's plan.dtype (mbrl-lib plans in float32 either way)")
    p.add_argument("--no-results", action="store_true", help="do not append to bench/RESULTS.md")
    args = p.parse_args(argv)
    if args.setup:
        setup(args.venv)
        return 0
    python = args.venv / "bin" / "python"
    if not python.exists():
        p.error(f"no peer venv at {args.venv}: run `python -m bench.peer --setup` first (or pass --venv)")
    if args.rounds < 1 or args.calls < 1:
        p.error("--rounds and --calls must be at least 1")
    load_before = os.getloadavg()[0]
    threads = torch.get_num_threads()
    settings = ("tuned", "default") if args.malloc == "both" else (args.malloc,)
    out = {}
    for malloc in settings:
        ours, theirs = [], []
        for r in range(args.rounds):
            ours += run_ours(malloc, args.calls, args.dtype)
            theirs += run_peer(python, malloc, args.calls, threads)
            print(f"[{malloc}] round {r}: ours {statistics.median(ours):.3f} s, mbrl-lib "
                  f"{statistics.median(theirs):.3f} s per action (medians so far)", file=sys.stderr)
        mo, mt = statistics.median(ours), statistics.median(theirs)
        out[malloc] = {"ours_s": mo, "mbrl_s": mt, "ratio": mt / mo, "ours_times": ours, "mbrl_times": theirs}
    result = {**common.run_info("bench.peer", load_before), "rounds": args.rounds, "calls": args.calls,
              "peer": MBRL, "ours_dtype": args.dtype, **out}
    print(json.dumps(result, indent=2))
    if not args.no_results:
        lines = [f"\n## planner vs mbrl-lib, {result['date']}: paper configuration, HalfCheetah dimensions, B = 1", "",
                 f"- command: `{result['command']}`", common.run_line(result).replace("- malloc: ", "- malloc of this process: ")]
        for malloc in settings:
            o = out[malloc]
            lines.append(f"- malloc {malloc}: ours ({args.dtype}) {o['ours_s']:.3f} s/action, {MBRL} (float32) {o['mbrl_s']:.3f} s/action "
                         f"(medians of {args.rounds} x {args.calls} interleaved calls): **{o['ratio']:.2f}x**")
        common.append_results(lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
