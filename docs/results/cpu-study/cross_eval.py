"""The study's T-MCL and PETS models on the same episodes: each final model's k-step error on its own final
test episodes, on the other method's, and on the random-action reference episodes (one per seed, the same
for every method). The logged `test/group<i>/model_error_<k>` measures each method on its own episodes,
where a controller that swings the pole up visits states both models predict worse; this holds the data
fixed. Replays the episodes from their seeds (the replayed return must equal the logged one).

    python docs/results/cpu-study/cross_eval.py results/cpu-study/mlflow.db cartpole_swingup 0,1,2 0

(store, env, seeds, test group; the output of all four (env, group) pairs is in cross_eval.txt)
"""

from __future__ import annotations

import sqlite3
import sys
from urllib.parse import urlparse

import numpy as np
import torch
import yaml

from tmcl.config import ExperimentConfig
from tmcl.experiment import chunk_seed, episode_seeds
from tmcl.families.ensemble.model import DynamicsEnsemble
from tmcl.families.ensemble.planning import model_errors
from tmcl.planning import Noise
from tmcl.planning.model_error import delta_scale, scaled_error
from workers.runtime.driver import REFERENCE_EPISODES
from workers.runtime.rollout import RolloutWorker


def main(db: str, env: str, seeds: list[int], group: int) -> None:
    torch.set_num_threads(1)
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    for seed in seeds:
        runs = {}
        for m in ("tmcl", "pets"):
            rid, uri = con.execute("select run_uuid, artifact_uri from runs where name=?", (f"{m}-{env}-s{seed}",)).fetchone()
            d = urlparse(uri).path if uri.startswith("file:") else uri
            cfg = ExperimentConfig.model_validate(yaml.safe_load(open(f"{d}/config.yaml")))
            model = DynamicsEnsemble.load(f"{d}/model/model.pt").eval()
            logged = dict(con.execute("select key, value from latest_metrics where run_uuid=?", (rid,)).fetchall())
            it, n = cfg.run.iterations - 1, cfg.run.eval_episodes
            w = RolloutWorker(cfg.model_dump(mode="json"), 0, threads=1)
            out = w.sample("test", group, episode_seeds(cfg.seed, it, "test", group, n),
                           chunk_seed(cfg.seed, it, "test", group, 0), False, 1, model.state_dict(),
                           phase="test", iteration=it)
            rand = w.sample("test", group, episode_seeds(cfg.seed, 0, "random", group,
                                                         max(cfg.run.eval_episodes, REFERENCE_EPISODES)), 0, True, -1, None)
            runs[m] = dict(cfg=cfg, model=model, logged=logged, eps=[(e["obs"], e["act"]) for e in out.episodes],
                           rand=[(e["obs"], e["act"]) for e in rand.episodes],
                           ret=float(np.mean([np.sum(e["reward"]) for e in out.episodes])))
        scale = delta_scale([o for o, _ in runs["tmcl"]["rand"]])  # the runs' own scale: the same episodes
        key = f"test/group{group}/"
        print(f"seed {seed}, {env} group {group}: return tmcl {runs['tmcl']['logged'][key + 'return']:.1f} "
              f"(replayed {runs['tmcl']['ret']:.1f}), pets {runs['pets']['logged'][key + 'return']:.1f} "
              f"(replayed {runs['pets']['ret']:.1f})")
        for data in ("tmcl", "pets", "random"):
            eps = runs["tmcl"]["rand"] if data == "random" else runs[data]["eps"]
            cells = []
            for m in ("tmcl", "pets"):
                s = model_errors(runs[m]["model"], runs[m]["cfg"].plan, eps, (1, 10), Noise(torch.Generator().manual_seed(0)))
                cells.append(f"{m} model: 1-step {scaled_error(s.sq[1], s.count[1], scale):.2f}, "
                             f"10-step {scaled_error(s.sq[10], s.count[10], scale):.1f}")
            print(f"  on {data} episodes: " + " | ".join(cells))
        print(f"  logged (own episodes): tmcl {runs['tmcl']['logged'][key + 'model_error_1']:.2f}, "
              f"pets {runs['pets']['logged'][key + 'model_error_1']:.2f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], [int(s) for s in sys.argv[3].split(",")], int(sys.argv[4]))
