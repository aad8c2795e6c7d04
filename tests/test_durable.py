"""Durable writes: a failure or a SIGKILL in the middle of a write leaves the old file whole, and the
temp file it leaves is cleaned away."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest
import torch

from tmcl.data import TrajectoryStore
from tmcl.durable import atomic_copy, atomic_save, atomic_write, atomic_write_text, remove_stale_temps


def leftovers(directory):
    return sorted(p.name for p in directory.iterdir() if p.name.startswith("."))


def test_a_failing_writer_leaves_the_old_file_and_no_temp(tmp_path):
    path = tmp_path / "state.pt"
    atomic_save({"x": torch.arange(3)}, path)

    def half_then_fail(f):
        f.write(b"partial bytes")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, half_then_fail)
    assert torch.equal(torch.load(path, weights_only=True)["x"], torch.arange(3))
    assert leftovers(tmp_path) == []


def test_a_full_run_directory_is_told_apart_from_a_full_store(tmp_path):
    """The run directory's disk full (its own one line, naming that disk) is not the MLflow store's, though
    its ENOSPC is the context it was raised over; a store's full database or a bare ENOSPC is the store's."""
    import errno
    import sqlite3

    from tmcl.durable import DiskFullError
    from workers.infra.tracking import store_fault

    def no_space(f):
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(DiskFullError, match=f"no space left on the disk that holds {tmp_path}") as run_dir_full:
        atomic_write(tmp_path / "latest.pt", no_space)
    assert store_fault(run_dir_full.value) is None
    assert store_fault(OSError(errno.ENOSPC, "No space left on device")) == "full"
    try:
        try:
            raise sqlite3.OperationalError("database or disk is full")
        except sqlite3.OperationalError as e:
            raise RuntimeError("logging failed") from e
    except RuntimeError as e:
        assert store_fault(e) == "full"


def test_a_sigkill_mid_write_leaves_the_old_file_and_a_temp_that_is_cleaned(tmp_path):
    path = tmp_path / "run.json"
    atomic_write_text(path, "old")
    code = (
        "import os, signal, sys\n"
        "from tmcl.durable import atomic_write\n"
        "def die(f):\n"
        "    f.write(b'new, half written')\n"
        "    f.flush()\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
        "atomic_write(sys.argv[1], die)\n"
    )
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, timeout=60)
    assert out.returncode == -signal.SIGKILL
    assert path.read_text() == "old"
    stale = leftovers(tmp_path)
    assert len(stale) == 1 and stale[0].startswith(".run.json.") and stale[0].endswith(".tmp")
    assert [p.name for p in remove_stale_temps(tmp_path)] == stale
    assert leftovers(tmp_path) == [] and path.read_text() == "old"


def test_copy_and_the_store_and_model_saves_are_atomic(tmp_path):
    src = tmp_path / "a.bin"
    atomic_write(src, lambda f: f.write(b"\x00\x01" * 1000))
    atomic_copy(src, tmp_path / "b.bin")
    assert (tmp_path / "b.bin").read_bytes() == src.read_bytes()
    store = TrajectoryStore(2, 1)
    store.add(torch.zeros(4, 2), torch.zeros(3, 1), torch.zeros(3), 1.0)
    store.save(tmp_path / "store.pt")
    assert len(TrajectoryStore.load(tmp_path / "store.pt")) == 3
    assert leftovers(tmp_path) == []


def test_atomic_files_follow_the_umask_and_create_their_directories(tmp_path):
    """Like every other file: 0644 under umask 022, 0664 under 002 (not mkstemp's 0600)."""
    import os

    from tmcl.durable import atomic_write_text, make_dirs, remove_if_empty

    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a" / "b" / "f.txt", "x")
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        assert (tmp_path / "a" / "b" / "f.txt").stat().st_mode & 0o777 == plain.stat().st_mode & 0o777 == 0o644
        os.umask(0o002)
        atomic_write_text(tmp_path / "g.txt", "x")
        assert (tmp_path / "g.txt").stat().st_mode & 0o777 == 0o664
    finally:
        os.umask(old)
    created = make_dirs(tmp_path / "x" / "y" / "z")
    assert created == [tmp_path / "x", tmp_path / "x" / "y", tmp_path / "x" / "y" / "z"]
    (tmp_path / "x" / "keep").write_text("")
    remove_if_empty(created)  # the empty ones go, innermost first, up to one that is not empty
    assert not (tmp_path / "x" / "y").exists() and (tmp_path / "x").is_dir()


def test_one_owner_per_directory_until_its_process_ends(tmp_path):
    """``claim``: a second process is refused with the owner's PID while the owner lives, and takes the
    directory once the owner is gone (killed: the OS releases the lock)."""
    from tmcl.durable import LOCK_FILE, claim
    from tmcl.errors import InUseError

    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from tmcl.durable import claim; claim(sys.argv[1]); print('owned', "
         "flush=True); sys.stdin.read()", str(tmp_path)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "owned"
        with pytest.raises(InUseError, match=f"run in use by PID {holder.pid}: "):
            claim(tmp_path)
        assert (tmp_path / LOCK_FILE).read_text().strip() == str(holder.pid)
    finally:
        holder.kill()
        holder.wait(timeout=60)
    mine = claim(tmp_path)  # the dead owner's lock is free
    assert (tmp_path / LOCK_FILE).read_text().strip() == str(__import__("os").getpid())
    with pytest.raises(InUseError):  # one owner, even within one process
        claim(tmp_path)
    mine.release()
    claim(tmp_path).release()


def test_default_names_give_two_directories_to_two_runs_of_one_second(tmp_path):
    from tmcl.durable import make_unique_dir

    a, _ = make_unique_dir(tmp_path / "runs" / "tmcl-pendulum-s0-20261223-101010")
    b, _ = make_unique_dir(tmp_path / "runs" / "tmcl-pendulum-s0-20261223-101010")
    assert a != b and a.is_dir() and b.is_dir() and b.name == "tmcl-pendulum-s0-20261223-101010-2"


class _Plain:
    """A class of the test's own: a file holding an object of it is not one tmcl wrote."""


class _Payload:
    """Unpickled, it creates the file ``marker``: a pickle with code."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        from pathlib import Path

        return (Path.touch, (self.marker,))


def _bad_files(tmp_path):
    """(what it asks the unpickler for, path) of files a load must refuse: pickled payloads (an object of a
    class of this test, one whose unpickling runs code, a numpy scalar) and a truncated checkpoint (None)."""
    import numpy as np

    from workers.runtime import checkpoint as ckpt

    marker = tmp_path / "pwned"
    plain, payload = tmp_path / "plain.pt", tmp_path / "payload.pt"
    scalar, truncated = tmp_path / "scalar.pt", tmp_path / "truncated.pt"
    torch.save({"format": ckpt.FORMAT, "x": _Plain()}, plain)
    torch.save({"format": ckpt.FORMAT, "x": _Payload(marker)}, payload)
    torch.save({"format": ckpt.FORMAT, "x": np.float64(1.5)}, scalar)
    ckpt.save(truncated, {"x": torch.arange(1000)})
    truncated.write_bytes(truncated.read_bytes()[:300])
    return marker, [("test_durable._Plain", plain), ("getattr", payload), ("numpy", scalar), (None, truncated)]


def test_a_refused_checkpoint_or_model_file_is_one_line_without_torchs_advice(tmp_path):
    from tmcl.errors import StateFileError
    from tmcl.experiment import load_model
    from workers.infra import model_flavor
    from workers.runtime import checkpoint as ckpt

    marker, files = _bad_files(tmp_path)
    for asked, path in files:
        for load, error, what in ((ckpt.load, ckpt.CheckpointError, "checkpoint"),
                                  (load_model, StateFileError, "model file"),
                                  (model_flavor.load_state, model_flavor.ModelLoadError, "model file")):
            with pytest.raises(error) as e:
                load(path)
            msg = str(e.value)
            assert len(msg.splitlines()) == 1 and "weights_only" not in msg and "trust" not in msg, msg
            assert str(path) in msg and f"not a {what} this version of tmcl wrote" in msg, msg
            if asked is None:
                assert msg.startswith(f"{path} is corrupt or not a {what}"), msg
            else:
                assert msg.startswith(f"refused {path}: not a {what}"), msg
                assert f"it asks for the Python object {asked}" in msg and "it was not loaded" in msg, msg
            assert msg.endswith(("`tmcl train`", "train the run again", "log the model again from its run")), msg
    assert not marker.exists()

