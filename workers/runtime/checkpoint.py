"""Checkpoints of one experiment: written atomically, read only as tensors and plain data.

``RUN_DIR/checkpoints/latest.pt`` is the state after the last completed iteration: the learner's state
(model with normalizer, optimizer, generators, trajectory store), the iteration, the env-step count, the
metric history and the MLflow run id. A driver killed at any moment leaves either the previous or the
new file, never a half-written one (``tmcl.durable``: temp file, fsync, rename, fsync of the directory).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tmcl.durable import (  # noqa: F401
    atomic_copy,
    atomic_save,
    atomic_write,
    atomic_write_text,
    check_format,
    load_weights,
    remove_stale_temps,
)
from workers.errors import CheckpointError

FORMAT = "tmcl-checkpoint-1"
LATEST = "latest.pt"
FINAL = "final.pt"




def checkpoint_dir(run_dir: Path) -> Path:
    return Path(run_dir) / "checkpoints"


def save(path: Path, state: dict[str, Any], before_rename=None) -> None:
    atomic_save({"format": FORMAT, **state}, path, before_rename)


def clean(run_dir: Path) -> None:
    """Remove the temp files of writes that a kill interrupted, in the run directory and its checkpoints."""
    for d in (Path(run_dir), checkpoint_dir(run_dir)):
        remove_stale_temps(d)


def load(path: Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(
            f"no checkpoint at {path}: the run has not completed an iteration yet (start it again with "
            "`tmcl train ...`), or this is not a run directory"
        )
    state = load_weights(path, "checkpoint", "restore it from a copy, or start the run again with `tmcl train`",
                         CheckpointError)
    return check_format(state, FORMAT, f"tmcl checkpoint at {path}", CheckpointError)
