"""Reference returns of a run's env and planner, computed once and cached on the driver's disk.

MPC with the true dynamics depends only on the env, the planner's configuration, the episode length and
the episodes' seeds, not on the method or the model, so the runs of a sweep that share those (every method
of one seed) compute it once. The cache lives in ``$TMCL_CACHE_DIR`` (default ``~/.cache/tmcl``): per key a
JSON file with the returns and a ``.pt`` file with the episodes' observations and actions (tensors, read
with ``weights_only``; the model errors on shared episodes are taken on them), written atomically; delete
the folder to recompute.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from tmcl.durable import atomic_save, atomic_write_text

# raise when the reference planner or the envs' physics change what a cached entry means
VERSION = 1


def cache_dir() -> Path:
    root = os.environ.get("TMCL_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "tmcl"
    )
    return Path(root) / "references"


def key(entry: dict[str, Any]) -> str:
    import torch

    text = json.dumps({"version": VERSION, "torch": torch.__version__, **entry}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def load(k: str) -> dict[str, Any] | None:
    """The cached ``{"returns": [...], "episodes": [{"obs", "act"}, ...], "seconds": what computing it took}``
    under key ``k``, or None (also for an unreadable or incomplete entry, recomputed then)."""
    import torch

    d = cache_dir()
    try:
        meta = json.loads((d / f"{k}.json").read_text())
        returns = [float(x) for x in meta["returns"]]
        episodes = torch.load(d / f"{k}.pt", map_location="cpu", weights_only=True)["episodes"]
        if len(episodes) != len(returns) or not all(
            isinstance(e["obs"], torch.Tensor) and isinstance(e["act"], torch.Tensor) for e in episodes
        ):
            return None
    except Exception:  # noqa: BLE001 - a missing, truncated or foreign entry is recomputed, never trusted
        return None
    return {"returns": returns, "episodes": [{"obs": e["obs"], "act": e["act"]} for e in episodes],
            "seconds": float("nan") if meta.get("seconds") is None else float(meta["seconds"])}


def store(k: str, entry: dict[str, Any], result: dict[str, Any]) -> None:
    """Cache ``result`` (returns and episodes) under key ``k`` (a cache that cannot be written is skipped:
    it only saves time). The episodes go first: an entry is complete once its JSON file exists."""
    try:
        d = cache_dir()
        d.mkdir(parents=True, exist_ok=True)
        atomic_save({"episodes": result["episodes"]}, d / f"{k}.pt")
        atomic_write_text(d / f"{k}.json", json.dumps(
            {**entry, "returns": result["returns"], "seconds": result.get("seconds")}, indent=1))
    except OSError as e:
        print(f"[tmcl] could not cache a reference return in {cache_dir()}: {e}")
