"""How noisy a normalized return read from n episodes per test group is (docs/diagnostics.md, "How noisy").

    python -m bench.return_noise [--env halfcheetah] [--episode-len 200] [--random 24] [--cache DIR]
                                 [--episodes 4] [--no-results]

The normalized return of a test group is (R - r) / (T - r): R the method's mean return over the group's n
episodes, r uniformly random actions', T MPC with the exact dynamics' (the run's references, each also a
mean over n episodes). Its standard error follows from the per-episode spread of each (the delta method,
the three means independent):

    SE^2 = [s_R^2 + (1 - N)^2 s_r^2 + N^2 s_T^2] / (n (T - r)^2)

This measures s_r from ``--random`` uniformly random episodes per test group, and s_T from the exact-dynamics
episodes a run's reference cache holds (``--cache``: a runs' ``TMCL_CACHE_DIR``/references, e.g. a study's);
s_R, the method's own spread, is not logged per episode, so it is shown at s_T's size (a planner near the
reference) and at half of it. Appends a dated entry to bench/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import numpy as np

from bench import common
from tmcl import envs as tenvs
from tmcl.collect import collect


def random_returns(env: str, group: int, n: int, episode_len: int, seed: int) -> list[float]:
    """n uniformly random episodes of a test group (``tmcl.collect``, as a run's iteration 0 and its random
    reference act), their returns."""
    envs = [tenvs.make(env, split="test", test_group=group) for _ in range(n)]
    episodes, _ = collect(envs, [seed + i for i in range(n)], None, episode_len=episode_len)
    return [float(ep.ret) for ep in episodes]


def reference_returns(cache: Path, env: str, groups, episode_len: int) -> dict[int, list[float]]:
    """Per test group, every exact-dynamics episode's return in the reference cache (its JSON records)."""
    out: dict[int, list[float]] = {g: [] for g in range(len(groups))}
    for f in sorted(cache.glob("*.json")):
        d = json.loads(f.read_text())
        if d.get("env") != env or d.get("episode_len") != episode_len:
            continue
        for g, values in enumerate(groups):
            if all(any(math.isclose(p, v) for v in values) for p in d["params"]):
                out[g] += [float(x) for x in d["returns"]]
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.return_noise", description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="halfcheetah")
    ap.add_argument("--episode-len", type=int, default=200)
    ap.add_argument("--random", type=int, default=24, help="random-action episodes per test group")
    ap.add_argument("--cache", default="results/halfcheetah-scaling/cache/references",
                    help="a reference cache (the exact-dynamics episodes' returns)")
    ap.add_argument("--episodes", type=int, default=4, help="n, the episodes per test group of a run")
    ap.add_argument("--no-results", action="store_true", help="print only; do not append to bench/RESULTS.md")
    args = ap.parse_args(argv)
    load_before = os.getloadavg()[0]
    spec = tenvs.spec(args.env)
    refs = reference_returns(Path(args.cache), args.env, spec.test_groups, args.episode_len)
    lines = [f"{args.env}, {args.episode_len}-step episodes; n = {args.episodes} episodes per group and reference"]
    for g, values in enumerate(spec.test_groups):
        rand = random_returns(args.env, g, args.random, args.episode_len, seed=10_000 * (g + 1))
        ref = refs[g]
        if len(ref) < 2:
            lines.append(f"group {g} {values}: fewer than 2 exact-dynamics episodes in {args.cache}")
            continue
        r, s_r = float(np.mean(rand)), float(np.std(rand, ddof=1))
        t, s_t = float(np.mean(ref)), float(np.std(ref, ddof=1))
        span = t - r
        lines.append(f"group {g} {values}: random {r:.1f} (sd {s_r:.1f}, {len(rand)} episodes), exact dynamics "
                     f"{t:.1f} (sd {s_t:.1f}, {len(ref)} episodes), span {span:.1f}")
        for s_R, label in ((s_t, "s_R = s_T"), (s_t / 2, "s_R = s_T / 2")):
            ses = [math.sqrt((s_R**2 + (1 - N) ** 2 * s_r**2 + N**2 * s_t**2) / args.episodes) / span
                   for N in (0.0, 0.5, 1.0)]
            lines.append(f"  SE of its normalized return ({label}) at N = 0 / 0.5 / 1: "
                         + " / ".join(f"{x:.3f}" for x in ses)
                         + f"; of its return: {s_R / math.sqrt(args.episodes):.1f}")
    print("\n".join(lines))
    if not args.no_results:
        common.record("Normalized-return noise", "bench.return_noise", load_before, lines)


if __name__ == "__main__":
    main()
