"""Does PEARL's SAC learn? The spec's two learning checks at full length (docs/baselines.md, PEARL;
tests/test_pearl.py runs shorter versions of both in the slow suite).

    python -m bench.pearl_learning [--check sac|posterior|both|sb3] [--rounds 25] [--episodes 4]
                                   [--eval-episodes 4] [--init oyster|torch] [--reward-scale 5]

- ``sac``: PEARL's trainer and agent alone (no Ray) on one Pendulum (length 1.0): rounds of ``--episodes``
  episodes (200 steps each, from near the bottom), one fit after each at 1 update per env step, [O]'s
  settings otherwise (20k steps at the defaults); after each fit ``--eval-episodes`` held-out episodes of
  the deterministic policy (z = the posterior mean of the task's context). The spec asks for a return
  above -400 within 20k steps: the verdict reads the mean of the last 3 evaluations.
- ``posterior``: the same on two lengths {0.5, 1.25} (2 tasks per step); then on 20 held-out episodes, a
  logistic probe of the posterior means (from one exploration episode) on the length (trained on 10, scored
  on 10; the spec asks > 90 %), and the return with the posterior z against a prior z (the spec: higher).
- ``sb3``: a reference, not a check: stable-baselines3's SAC with its defaults on the same Pendulum for
  the same number of steps (``pip install stable-baselines3`` first; it is not a dependency).

Prints the per-round returns and the verdicts; appends a dated entry to bench/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import gymnasium as gym
import numpy as np
import torch

from bench import common
from tmcl.collect import collect
from tmcl.data import TrajectoryStore
from tmcl.envs import pendulum
from tmcl.families.pearl.config import PEARLConfig
from tmcl.families.pearl.model import PEARLAgent, PEARLModel, PEARLTrainer, sample_z


def evaluate(agent: PEARLAgent, lengths, episodes: int, seed: int) -> float:
    """The mean return of the deterministic policy, z = the posterior mean of each length's banked
    context, ``episodes`` episodes per length (held-out seeds)."""
    rets = []
    for j, length in enumerate(lengths):
        ctx = agent.model.task_context(float(length))
        z = agent._posterior(ctx)[0]
        eval_agent = PEARLAgent(agent.model, pendulum.SPEC.reward, 1)
        eval_agent.fix_z(z[None])
        for i in range(episodes):
            env = gym.make("tmcl/Pendulum-v0", params=(length,))
            rets.append(collect([env], [seed + 1000 * j + i], eval_agent, episode_hooks=True)[0][0].ret)
    return float(np.mean(rets))


def train(lengths, rounds: int, episodes: int, cfg: PEARLConfig, seed: int = 0, eval_episodes: int = 0):
    """Collect ``episodes`` episodes per round on Pendulums of ``lengths`` (one drawn per episode; round 0
    at random, as the protocol's iteration 0), fit after every round; the agent, the mean training
    returns and (``eval_episodes`` > 0) the deterministic policy's mean return after each fit."""
    model = PEARLModel(3, 1, cfg, seed=seed)
    trainer = PEARLTrainer(model, cfg, seed=seed, random_iterations=1)
    store = TrajectoryStore(3, 1)
    envs = [gym.make("tmcl/Pendulum-v0", params=tuple(lengths)) for _ in range(episodes)]
    agent = PEARLAgent(model, pendulum.SPEC.reward, episodes)
    curve, evals = [], []
    for it in range(rounds):
        seeds = [seed * 100_000 + it * 100 + i for i in range(episodes)]
        eps, _ = collect(envs, seeds, None if it == 0 else agent, episode_hooks=it > 0)
        for e in eps:
            store.add(e.obs, e.act, e.reward, e.param, e.terminated, e.seed)
        trainer.fit(store, it)
        curve.append(float(np.mean([e.ret for e in eps])))
        if eval_episodes:
            evals.append(evaluate(agent, lengths, eval_episodes, 800_000 + 10_000 * it))
            print(f"round {it}: train {curve[-1]:.0f}, deterministic {evals[-1]:.0f}", flush=True)
    return agent, curve, evals


def posterior_checks(agent: PEARLAgent, cfg: PEARLConfig, lengths=(0.5, 1.25), n: int = 20) -> dict:
    from sklearn.linear_model import LogisticRegression

    # one env at a time, the trained networks; the reading these checks were measured with (2026-12-15):
    # exploration with the policy's samples, the posterior's mean as z (the probe reads the means)
    agent = PEARLAgent(agent.model, pendulum.SPEC.reward, 1,
                       config=cfg.model_copy(update={"explore_actions": "sampled", "eval_z": "mean"}))
    feats, labels, post, prior = [], [], [], []
    for i in range(n):
        env = gym.make("tmcl/Pendulum-v0", params=(lengths[i % 2],))
        agent.start_exploration()
        collect([env], [900_000 + i], agent, episode_hooks=True)
        agent.exploit()
        feats.append(agent.z[0].cpu().numpy().copy())
        labels.append(i % 2)
        post.append(collect([env], [950_000 + i], agent, episode_hooks=True)[0][0].ret)
        agent.fix_z(sample_z(torch.zeros(1, cfg.latent_dim), torch.ones(1, cfg.latent_dim),
                             torch.Generator().manual_seed(i)))
        prior.append(collect([env], [950_000 + i], agent, episode_hooks=True)[0][0].ret)
        agent.end_evaluation()
    half = n // 2
    probe = LogisticRegression().fit(feats[:half], labels[:half]).score(feats[half:], labels[half:])
    return {"probe_accuracy": float(probe), "posterior_return": float(np.mean(post)),
            "prior_return": float(np.mean(prior))}


def sb3_reference(steps: int, eval_every: int = 2000, eval_episodes: int = 4, seed: int = 0) -> dict:
    """stable-baselines3's SAC (its defaults: SAC-v2, learned temperature, 2 x 256) on the same Pendulum
    (length 1.0, 200-step episodes): the deterministic policy's mean return every ``eval_every`` steps on
    held-out seeds. A reference for the in-house SAC, not a dependency: ``pip install stable-baselines3``."""
    try:
        from stable_baselines3 import SAC
        from stable_baselines3.common.callbacks import BaseCallback
    except ImportError as e:
        raise SystemExit(f"--check sb3 needs stable-baselines3 ({e}): pip install stable-baselines3") from e

    def make():
        return gym.wrappers.TimeLimit(gym.make("tmcl/Pendulum-v0", params=(1.0,)), pendulum.SPEC.episode_len)

    evals, env_eval = [], make()

    class Evaluate(BaseCallback):
        def _on_step(self):
            if self.num_timesteps % eval_every == 0:
                rets = []
                for i in range(eval_episodes):
                    obs, _ = env_eval.reset(seed=800_000 + i)
                    ret, done = 0.0, False
                    while not done:
                        act, _ = self.model.predict(obs, deterministic=True)
                        obs, r, term, trunc, _ = env_eval.step(act)
                        ret, done = ret + float(r), term or trunc
                    rets.append(ret)
                evals.append(float(np.mean(rets)))
            return True

    import stable_baselines3

    SAC("MlpPolicy", make(), seed=seed, verbose=0).learn(steps, callback=Evaluate())
    return {"version": stable_baselines3.__version__, "eval_every": eval_every, "eval_curve": evals}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.pearl_learning", description=__doc__.split("\n\n")[0])
    p.add_argument("--check", choices=("sac", "posterior", "both", "sb3"), default="both",
                   help="sb3: stable-baselines3's SAC on the same Pendulum, as a reference (needs it installed)")
    p.add_argument("--rounds", type=int, default=25)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--eval-episodes", type=int, default=4, help="deterministic episodes per length after each fit")
    p.add_argument("--reward-scale", type=float, default=5.0, help="[O]: 5")
    p.add_argument("--init", choices=("oyster", "torch"), default="oyster", help="pearl.init ([O]'s or torch's)")
    p.add_argument("--no-results", action="store_true", help="do not append to bench/RESULTS.md")
    p.add_argument("--malloc", choices=("tuned", "default", "inherit"), default="inherit",
                   help="glibc's malloc thresholds (bench.planner's setting; this check is not a timing)")
    args = p.parse_args(argv)
    common.ensure_malloc(args.malloc, "bench.pearl_learning")
    load_before = os.getloadavg()[0]
    out = {}
    if args.check in ("sac", "both"):
        tic = time.perf_counter()
        cfg = PEARLConfig(meta_batch=1, updates_per_step=1.0, reward_scale=args.reward_scale, init=args.init)
        _, curve, evals = train([1.0], args.rounds, args.episodes, cfg, eval_episodes=args.eval_episodes)
        final = float(np.mean(evals[-3:]))
        out["sac"] = {"curve": curve, "eval_curve": evals, "final_eval": final, "passes": final > -400,
                      "seconds": time.perf_counter() - tic}
    if args.check == "sb3":
        tic = time.perf_counter()
        out["sb3"] = {**sb3_reference(args.rounds * args.episodes * pendulum.SPEC.episode_len),
                      "seconds": time.perf_counter() - tic}
    if args.check in ("posterior", "both"):
        tic = time.perf_counter()
        cfg = PEARLConfig(meta_batch=2, updates_per_step=1.0, reward_scale=args.reward_scale, init=args.init)
        agent, curve, evals = train([0.5, 1.25], args.rounds, args.episodes, cfg, eval_episodes=args.eval_episodes)
        checks = posterior_checks(agent, cfg)
        out["posterior"] = {"curve": curve, "eval_curve": evals, **checks, "seconds": time.perf_counter() - tic,
                            "passes": checks["probe_accuracy"] > 0.9 and checks["posterior_return"] > checks["prior_return"]}
    result = {**common.run_info("bench.pearl_learning", load_before), "rounds": args.rounds,
              "episodes": args.episodes, "reward_scale": args.reward_scale, "init": args.init, **out}
    print(json.dumps(result, indent=2))
    if not args.no_results:
        lines = [f"\n## PEARL learning checks, {result['date']}", "", f"- command: `{result['command']}`",
                 common.run_line(result)]
        if "sac" in out:
            s = out["sac"]
            lines.append(f"- SAC alone, one Pendulum, {args.rounds * args.episodes * 200} steps, init {args.init}, reward "
                         f"scale {args.reward_scale:g}: training returns per round {[round(c) for c in s['curve']]}; "
                         f"deterministic policy after each fit {[round(c) for c in s['eval_curve']]}; mean of the last "
                         f"3 {s['final_eval']:.0f} ({'passes' if s['passes'] else 'does not pass'} the check's > -400), "
                         f"{s['seconds']:.0f} s")
        if "posterior" in out:
            s = out["posterior"]
            lines.append(f"- posterior on lengths 0.5 / 1.25 ({args.rounds * args.episodes * 200} steps, 2 tasks per "
                         f"step): deterministic returns after each fit {[round(c) for c in s['eval_curve']]}; probe accuracy {s['probe_accuracy']:.2f}, return with "
                         f"the posterior z {s['posterior_return']:.0f} vs a prior z {s['prior_return']:.0f} "
                         f"({'passes' if s['passes'] else 'does not pass'}), {s['seconds']:.0f} s")
        if "sb3" in out:
            s = out["sb3"]
            lines.append(f"- stable-baselines3 {s['version']} SAC (its defaults), the same Pendulum, "
                         f"{args.rounds * args.episodes * 200} steps: deterministic returns every {s['eval_every']} "
                         f"steps {[round(c) for c in s['eval_curve']]}, {s['seconds']:.0f} s")
        common.append_results(lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
