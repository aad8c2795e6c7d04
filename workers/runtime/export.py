"""What a run leaves in MLflow besides its metrics: each iteration's artifacts (the assignment table and
its figure, the returns so far, the checkpoint), the run's description, and at the end the final
checkpoint, the model (its state file and the platform's MLflow flavor) and a video of one test episode."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from tmcl import metric_names as names
from tmcl.config import ExperimentConfig
from workers.infra.tracking import Tracker
from workers.runtime import checkpoint as ckpt
from workers.runtime import figures
from workers.runtime.metrics import head_selection, returns_frame
from workers.runtime.results import References


def iteration_artifacts(tracker: Tracker, cfg: ExperimentConfig, param_name: str, row: dict[str, Any],
                        history: list[dict[str, Any]], run_dir: Path, saved: bool) -> None:
    """Iteration ``row``'s assignment table (CSV, every member) and member 0's heatmap (a model with heads),
    the returns so far, and its checkpoint where one was saved (``saved``: False in a sweep's trial, whose
    checkpoints Tune's storage keeps, so that each is uploaded once). Rewritten whole, so logging an iteration
    again (on resume) completes what a kill cut short."""
    it, a = row["iteration"], row.get("_assignment")
    if a is not None:  # a model with heads
        table = figures.assignment_frame(a["params"], a["table"], param_name)
        tracker.csv(table, f"assignment/iter_{it:03d}.csv")
        fig = figures.assignment_heatmap(table, f"{cfg.run_name}: iteration {it}, member 0", param_name)
        tracker.figure(fig, f"assignment/iter_{it:03d}.png")
        figures.close(fig)
    if a is not None and row.get("_selection"):  # which head planned on the unseen parameters
        tracker.csv(head_selection(row["_selection"], a)[0], f"selection/iter_{it:03d}.csv")
    tracker.csv(returns_frame(history), "returns.csv")
    latest = ckpt.checkpoint_dir(run_dir) / ckpt.LATEST
    if saved and latest.is_file():
        tracker.artifact(latest, "checkpoints")


def final(tracker: Tracker, model_state: dict[str, Any], run_dir: Path, history: list[dict[str, Any]],
          register_model: str | None) -> None:
    """After the last iteration: the final checkpoint, the model (``model/model.pt``, the class's own load,
    beside the MLflow model that ``workers.infra.model_flavor.load_model`` reads; registered under
    ``register_model`` where given) and ``returns.csv`` in the run directory."""
    from tmcl.experiment import model_from_state

    d = ckpt.checkpoint_dir(run_dir)
    ckpt.atomic_copy(d / ckpt.LATEST, d / ckpt.FINAL)
    tracker.artifact(d / ckpt.FINAL, "checkpoints")
    model_path = run_dir / "model.pt"
    model = model_from_state(model_state)
    model.save(model_path)
    tracker.artifact(model_path, "model")
    tracker.model(model, "model", register_model)
    ckpt.atomic_write_text(run_dir / "returns.csv", returns_frame(history).to_csv(index=False))


def video(tracker: Tracker, ray, record, run_dir: Path) -> None:
    """A GIF of one test episode with the final model (``record()``: the rollout worker's call that renders
    it), or the reason there is none (tag ``video``): the run is complete and checkpointed, so a lost video
    is not a failed run."""
    import imageio.v2 as imageio

    from workers.infra.ray_api import RayError

    try:
        out = ray.get(record())
    except RayError as e:
        out = {"error": f"the recording worker failed ({type(e).__name__})"}
    if "error" in out:
        print(f"[tmcl] no episode video: {out['error']}")
        tracker.tag("video", f"skipped: {out['error']}"[:5000])
        return
    path = run_dir / "test_episode.gif"
    frames = list(out["frames"])
    ckpt.atomic_write(path, lambda f: imageio.mimsave(f, frames, format="GIF", duration=1000.0 / out["fps"], loop=0))
    tracker.artifact(path, "video")
    tracker.tag("video", f"video/test_episode.gif: test group 0, return {out['return']:.1f}")


def run_description(cfg: ExperimentConfig, row: dict[str, Any], refs: References, tags: dict[str, str]) -> str:
    """What a run is, in a few Markdown lines (its MLflow description, on the run's Overview): method, env,
    preset, seed or sweep, and the unseen-env return after iteration ``row`` next to its references."""
    from tmcl.methods import all_methods

    known = all_methods()
    title = known[cfg.method].title if cfg.method in known else cfg.method
    where = (f"sweep `{tags['sweep']}`, variant `{tags.get('variant', cfg.method)}`, seed {cfg.seed}"
             if tags.get("sweep") else f"seed {cfg.seed}")
    lines = [f"**{title}** (`{cfg.method}`) on `{cfg.env}`, preset `{cfg.preset}`, {where}."]
    it, n = row["iteration"] + 1, cfg.run.iterations
    when = "final" if it == n else f"after iteration {it} of {n}"
    if names.TEST_RETURN in row:
        refs_text = f"uniformly random actions {np.mean(refs.random):.1f}"
        if refs.true_dynamics:
            refs_text += f", MPC with the exact physics {np.mean(refs.true_dynamics):.1f}"
        line = f"Unseen-env return ({when}): **{row[names.TEST_RETURN]:.1f}**; {refs_text}"
        if math.isfinite(row.get(names.NORMALIZED_RETURN, float("nan"))):
            line += f"; normalized {row[names.NORMALIZED_RETURN]:.2f} (0 random, 1 exact physics)"
        lines.append(line + ".")
    else:
        lines.append(f"Training return ({when}): {row[names.TRAIN_RETURN]:.1f} (no test episodes: run.eval_episodes=0).")
    lines.append(f"{n} iterations of {cfg.run.train_episodes} training episodes; metrics at step = env steps "
                 f"({row['env_steps']} so far); where the time went: `time/*`.")
    return "\n\n".join(lines)
