"""Reference returns of a run's env and planner, computed once and cached on the driver's disk.

MPC with the true dynamics depends only on the env, the planner's configuration, the episode length and
the episodes' seeds, not on the method or the model, so the runs of a sweep that share those (every method
of one seed) compute it once. The cache lives in ``$TMCL_CACHE_DIR`` (default ``~/.cache/tmcl``), one JSON
file per key, written atomically; delete the folder to recompute.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from tmcl.durable import atomic_write_text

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


def load(k: str) -> list[float] | None:
    """The cached returns under key ``k``, or None (also for an unreadable entry, recomputed then)."""
    path = cache_dir() / f"{k}.json"
    try:
        return [float(x) for x in json.loads(path.read_text())["returns"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def store(k: str, entry: dict[str, Any], returns: list[float]) -> None:
    """Cache ``returns`` under key ``k`` (a cache that cannot be written is skipped: it only saves time)."""
    try:
        d = cache_dir()
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_text(d / f"{k}.json", json.dumps({**entry, "returns": returns}, indent=1))
    except OSError as e:
        print(f"[tmcl] could not cache a reference return in {cache_dir()}: {e}")
