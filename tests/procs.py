"""Finding the real processes a test started (Ray titles an actor's process by the method it runs)."""

from __future__ import annotations

import psutil


def descendants(pid: int, title: str) -> list[psutil.Process]:
    """Processes below ``pid`` whose command line contains ``title`` (e.g. ``RolloutWorker.sample``)."""
    try:
        children = psutil.Process(pid).children(recursive=True)
    except psutil.Error:
        return []
    return [p for p in children if _has(p, title)]


def with_marker(marker: str) -> list[psutil.Process]:
    """Every process on the machine whose command line contains ``marker`` (e.g. a unique temp dir)."""
    return [p for p in psutil.process_iter() if _has(p, marker)]


def _has(p: psutil.Process, text: str) -> bool:
    try:
        return any(text in part for part in p.cmdline())
    except psutil.Error:
        return False
