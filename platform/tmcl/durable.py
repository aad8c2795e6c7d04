"""Durable files: one atomic-write helper for every file that must survive a kill.

``atomic_write(path, write)`` writes a temp file in the same directory (with the mode the umask gives any
new file, not mkstemp's 0600), flushes and fsyncs it, renames it over ``path`` and fsyncs the directory, so that a process killed at any moment (or a machine that loses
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

from tmcl.errors import DiskFullError, InUseError, OutputPathError, StateFileError

TEMP_SUFFIX = ".tmp"
LOCK_FILE = ".tmcl.lock"  # in a run's or a sweep's directory: its owner's advisory lock and PID


def check_format(state: Any, expected: str, what: str, error: type[Exception] = ValueError) -> dict[str, Any]:
    """``state`` if it is a dict whose ``"format"`` is ``expected``; else ``error`` naming ``what`` it is not,
    the format found and the one expected (every saved state's first check: models, stores, checkpoints)."""
    if isinstance(state, dict) and state.get("format") == expected:
        return state
    found = state.get("format") if isinstance(state, dict) else type(state).__name__
    raise error(f"not a {what} (format {found!r}, expected {expected!r})")


def load_weights(path: str | os.PathLike, what: str, fix: str, error: type[Exception] = StateFileError) -> Any:
    """``torch.load(path, weights_only=True)``: tensors and plain data, never unpickled objects. Anything
    else is one line of ``error``: the file, that it is not a ``what`` this version of tmcl wrote, and
    ``fix``; never torch's own text, which advises loading an untrusted file with ``weights_only=False``."""
    import pickle
    import re

    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        asked = re.search(r"GLOBAL ([\w.]+)", str(e))
        holds = f"it asks for the Python object {asked.group(1)}" if asked else "it holds Python objects"
        raise error(f"refused {path}: not a {what} this version of tmcl wrote ({holds}, which only unpickling, "
                    f"that is running its code, would rebuild; it was not loaded): {fix}") from None
    except FileNotFoundError:
        raise error(f"no {what} at {path}: {fix}") from None
    except Exception as e:  # noqa: BLE001 - torch raises many kinds on a truncated or foreign file
        first = (str(e).strip().splitlines() or [""])[0][:160]
        reason = type(e).__name__ + (f": {first}" if first and "weights_only" not in first else "")
        raise error(f"{path} is corrupt or not a {what} this version of tmcl wrote ({reason}): {fix}") from None


def atomic_write(
    path: str | os.PathLike, write: Callable[[IO[bytes]], Any], before_rename: Callable[[Path], Any] | None = None
) -> None:
    """Call ``write(f)`` on a temp file beside ``path``, then make it ``path`` atomically and durably.
    ``before_rename(temp)`` runs once the temp file is complete and synced (a hook for fault tests)."""
    path = Path(path)
    if not path.parent.is_dir():
        make_dirs(path.parent)  # each created directory made durable in its parent
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
    except OSError as e:
        raise _full(e, path) or e from None
    watched = None
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp's 0600 would differ from every other file written here
        with os.fdopen(fd, "wb") as f:
            watched = _Watched(f)
            write(watched)
            f.flush()
            os.fsync(f.fileno())
        if before_rename is not None:
            before_rename(Path(tmp))
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        # a writer that turns the disk's error into its own (torch.save: "unexpected pos") is seen through
        full = _full(e, path) or (watched is not None and watched.error is not None and _full(watched.error, path))
        if full:
            raise full from None
        raise
    fsync_dir(path.parent)


def _umask() -> int:
    """The process's umask: from /proc on Linux, else read by setting it and putting it back at once."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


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


def make_dirs(path: str | os.PathLike) -> list[Path]:
    """Create the directory ``path`` and its missing parents, each made durable in its parent; returns the
    directories it created, outermost first (``remove_if_empty`` takes them back). Raises OSError (ENOENT
    under /proc, EACCES, ENOTDIR, EROFS, ...) as mkdir does."""
    path = Path(path).absolute()
    missing = []
    p = path
    while not p.exists():
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        d.mkdir()
        fsync_dir(d.parent)
    if not path.is_dir():
        raise NotADirectoryError(f"{path} is not a directory")
    return list(reversed(missing))


def remove_if_empty(created: list[Path]) -> None:
    """Remove the directories ``make_dirs`` created, innermost first, as far as they are still empty."""
    for d in reversed(created):
        try:
            d.rmdir()
        except OSError:
            return


def make_output_dir(path: str | os.PathLike, what: str, fix: str) -> list[Path]:
    """``make_dirs`` for an output the platform is about to write, with any OSError as one line naming
    ``what`` (e.g. "the run directory"), the path, the reason and ``fix`` (OutputPathError)."""
    try:
        created = make_dirs(path)
    except OSError as e:
        reason = e.strerror or str(e)
        where = f" ({e.filename})" if getattr(e, "filename", None) and str(e.filename) != str(path) else ""
        raise OutputPathError(f"cannot create {what} {path}: {reason}{where}; {fix}") from None
    try:  # a directory that exists but takes no file (/sys/..., read-only, another user's) fails here, not later
        fd, probe = tempfile.mkstemp(dir=path, prefix=".tmcl-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        remove_if_empty(created)
        raise OutputPathError(f"cannot write in {what} {path}: {e.strerror or e}; {fix}") from None
    return created






def _full(e: BaseException, path: Path) -> DiskFullError | None:
    import errno

    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
        return DiskFullError(
            f"no space left on the disk that holds {path.absolute().parent} (writing {path.name}; the previous {path.name}, if "
            "any, is intact): free space there, then resume (`tmcl resume <run dir>`, or `tmcl sweep --resume "
            "<sweep dir>`)")
    return None


class _Watched:
    """A file that remembers the error of a failed ``write`` (what the caller's writer made of it aside)."""

    def __init__(self, f: IO[bytes]):
        self._f, self.error = f, None

    def write(self, data) -> int:
        try:
            return self._f.write(data)
        except OSError as e:
            self.error = e
            raise

    def __getattr__(self, name: str):
        return getattr(self._f, name)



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


class Owner:
    """This process's claim on a run's or a sweep's directory: an advisory lock (``fcntl.flock``) on
    ``<dir>/.tmcl.lock``, which holds the owner's PID. The OS releases it when the process ends, however it
    ends (a kill included), so a directory whose lock is free has no live owner. ``release`` removes the
    file (while still holding it) and gives the lock up. The descriptor is not inherited by child processes."""

    def __init__(self, path: Path, fd: int):
        self.path, self._fd = path, fd

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
            os.close(self._fd)  # closing the descriptor releases the lock
            self._fd = None


def claim(directory: str | os.PathLike, what: str = "run") -> Owner:
    """Take ownership of ``directory`` (which exists) for this process, or raise InUseError naming the PID
    that holds it ("run in use by PID n"): two processes never drive one run or sweep. Creating the lock
    file is also the directory's probe write: one that cannot be written is refused here."""
    import fcntl

    directory = Path(directory)
    path = directory / LOCK_FILE
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644 & ~_umask())
        except OSError as e:
            raise OutputPathError(f"cannot write in {directory} (its {what}'s lock {LOCK_FILE}: "
                                  f"{e.strerror or e}); pick another directory") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            finally:
                os.close(fd)
            raise InUseError(f"{what} in use by PID {holder}: {directory} is driven by another process; wait for "
                             "it to end (or stop it), then try again") from None
        try:  # the file locked is still the one at the path (not one an ending owner removed meanwhile)
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return Owner(path, fd)


def make_unique_dir(path: str | os.PathLike) -> tuple[Path, list[Path]]:
    """A new directory at ``path``, or at ``path-2``, ``path-3`` ... where one exists already: created with
    an exclusive ``mkdir``, so two processes that pick the same name (two runs started in the same second)
    get two directories. Returns it and the directories created (``make_dirs``)."""
    path = Path(path)
    created = make_dirs(path.parent)
    for n in range(1, 10_000):
        candidate = path if n == 1 else path.with_name(f"{path.name}-{n}")
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        fsync_dir(candidate.parent)
        return candidate, [*created, candidate.absolute()]
    raise OutputPathError(f"cannot create a new directory beside {path}: 10,000 of that name exist")


def to_cpu(tree: Any) -> Any:
    """``tree`` (dicts, lists, tuples of tensors and plain data) with every tensor a detached CPU copy: what
    a state handed out for a checkpoint (or across Ray) holds, whichever device it was computed on."""
    import torch

    if isinstance(tree, torch.Tensor):
        return tree.detach().to("cpu", copy=True)
    if isinstance(tree, dict):
        return {k: to_cpu(v) for k, v in tree.items()}
    if isinstance(tree, list | tuple):
        return type(tree)(to_cpu(v) for v in tree)
    return tree
