"""Durable files: one atomic-write helper for every file that must survive a kill.

``atomic_write(path, write)`` writes a temp file in the same directory, flushes and fsyncs it, renames it
over ``path`` and fsyncs the directory, so that a process killed at any moment (or a machine that loses
power after the call returned) leaves either the old file or the new one, never a part. A kill before the
rename leaves a temp file named ``.<name>.<random>.tmp``; ``remove_stale_temps`` deletes those, and the
runtime calls it when a run starts or resumes.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

TEMP_SUFFIX = ".tmp"


def atomic_write(
    path: str | os.PathLike, write: Callable[[IO[bytes]], Any], before_rename: Callable[[Path], Any] | None = None
) -> None:
    """Call ``write(f)`` on a temp file beside ``path``, then make it ``path`` atomically and durably.
    ``before_rename(temp)`` runs once the temp file is complete and synced (a hook for fault tests)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        if before_rename is not None:
            before_rename(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def atomic_save(obj: Any, path: str | os.PathLike, before_rename: Callable[[Path], Any] | None = None) -> None:
    """``torch.save(obj, path)``, atomically and durably."""
    import torch

    atomic_write(path, lambda f: torch.save(obj, f), before_rename)


def atomic_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Copy the file ``src`` to ``dst``, atomically and durably."""

    def copy(f: IO[bytes]) -> None:
        with open(src, "rb") as s:
            shutil.copyfileobj(s, f)

    atomic_write(dst, copy)


def unwritable(path: str | os.PathLike) -> str | None:
    """Why the directory ``path`` cannot be created or written (its nearest existing ancestor is a file,
    or not writable), or None when it can."""
    existing = Path(path).absolute()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} is not a directory"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is not writable"
    return None


def fsync_dir(directory: str | os.PathLike) -> None:
    """Make a rename in ``directory`` durable (where the platform can open a directory)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def remove_stale_temps(directory: str | os.PathLike) -> list[Path]:
    """Delete the temp files that a kill during ``atomic_write`` left in ``directory``; returns them."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stale = [p for p in directory.glob(f".*{TEMP_SUFFIX}") if p.is_file()]
    for p in stale:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    return stale
