"""What the benchmarks share: the allocator setting they run under, and how they get it.

glibc reads its malloc thresholds at process start, so a benchmark asked for another setting
re-executes itself with the environment changed (PLATFORM.md, "The allocator matters").
"""

from __future__ import annotations

import os
import sys

TUNED_MALLOC = {
    "MALLOC_MMAP_THRESHOLD_": "33554432",
    "MALLOC_TRIM_THRESHOLD_": "4294967296",
    "MALLOC_TOP_PAD_": "268435456",
}


def malloc_setting() -> str:
    vals = {k: os.environ.get(k) for k in TUNED_MALLOC}
    if all(v is None for v in vals.values()):
        return "glibc default"
    return " ".join(f"{k}={v}" for k, v in vals.items() if v is not None)


def ensure_malloc(mode: str, module: str) -> None:
    """Re-execute ``python -m module`` with the requested malloc environment: "tuned", "default" or
    "inherit" (run as started)."""
    if mode == "inherit" or os.environ.get("TMCL_BENCH_REEXEC"):
        return
    env = dict(os.environ, TMCL_BENCH_REEXEC="1")
    if mode == "tuned":
        if all(os.environ.get(k) == v for k, v in TUNED_MALLOC.items()):
            return
        env.update(TUNED_MALLOC)
    else:
        if not any(k in os.environ for k in TUNED_MALLOC):
            return
        for k in TUNED_MALLOC:
            env.pop(k, None)
    os.execve(sys.executable, [sys.executable, "-m", module, *sys.argv[1:]], env)
