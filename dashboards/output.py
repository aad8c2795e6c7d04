"""Where a report's files go: ``--out DIR`` receives only the report's own files, never through a link,
and never over a file that no report of this tool wrote there.

DIR keeps a manifest, ``.tmcl-report.json``: the name and sha256 of every file a report wrote there. Before
anything is written (``check``) each name the report is about to write is looked at in DIR, without following
links (``os.lstat``):

- a symbolic link, or anything else that is not a regular file (a directory, a fifo): refused, always;
- a regular file the manifest lists with the same sha256: the earlier report's, replaced;
- a regular file the manifest does not list, or one edited since (another sha256): refused unless ``force``.

A folder without a manifest whose report.html begins as this tool's reports begin (``HEADER``: the study
folders of docs/results were written before there was a manifest) counts as an earlier report's: its files of
a report's names (``is_report_name``) are taken as that report's. Each file is then written under a temporary
name in DIR (created exclusively, never a link) and renamed over its name (``os.replace`` replaces a link at
the destination instead of following it), the manifest last."""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
import uuid
from collections.abc import Iterable
from pathlib import Path

from .errors import ReportOutputError

MANIFEST = ".tmcl-report.json"
# how report.html begins (report._html); a folder holding such a report.html and no manifest is an earlier
# report's
HEADER = b'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">\n<title>T-MCL report: '
# the files every report writes (report.build): looked at before the runs are read, the others once made
ALWAYS = ("history.csv", "runs.csv", "results.csv", "results.md", "configs.csv", "configs_shared.csv",
          "groups.csv", "groups.md", "report.html")
_NAMES = re.compile(
    r"(history|runs|results|results_normalized|configs|configs_shared|groups|scaling|scaling_paired|"
    r"assignment_scores|times|paired|criteria|selection_summary|model_errors)\.(csv|md)"
    r"|(assignment|context|scaling|selection)_[A-Za-z0-9_-]+\.(png|csv|md)"
    r"|(unseen_returns|model_error|train_returns|method_ablations|hyperparameter_ablations|phase_times|scaling)"
    r"\.png|report\.html")
_SHOWN = 3  # names listed in a refusal, then a count


def is_report_name(name: str) -> bool:
    """A name a report of this tool may write (report.build)."""
    return _NAMES.fullmatch(name) is not None


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _refuse(out: Path, what: str) -> ReportOutputError:
    return ReportOutputError(f"--out {out}: {what}")


def _names(found: list[str]) -> str:
    more = f" (and {len(found) - _SHOWN} more)" if len(found) > _SHOWN else ""
    return ", ".join(found[:_SHOWN]) + more


def _lstat(path: Path) -> os.stat_result | None:
    try:
        return os.lstat(path)
    except FileNotFoundError:
        return None


def earlier(out: Path, force: bool = False) -> dict[str, str]:
    """The files an earlier report wrote in ``out``: name -> sha256 (from its manifest, else from a legacy
    report.html's folder, else none)."""
    path = out / MANIFEST
    st = _lstat(path)
    if st is not None:
        if not stat.S_ISREG(st.st_mode):
            raise _refuse(out, f"{MANIFEST} is {_kind(path, st)}, not the manifest this tool writes: remove it "
                               "or pick another --out")
        try:
            files = json.loads(path.read_text())["files"]
            if not isinstance(files, dict) or not all(isinstance(v, str) for v in files.values()):
                raise ValueError
            return {str(k): v for k, v in files.items()}
        except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError):
            if force:
                return {}
            raise _refuse(out, f"{MANIFEST} is not a manifest this tool wrote (unreadable): remove it, or give "
                               "--force to replace the report's files there") from None
    html = out / "report.html"
    st = _lstat(html)
    if st is None or not stat.S_ISREG(st.st_mode):
        return {}
    with open(html, "rb") as f:
        if f.read(len(HEADER)) != HEADER:
            return {}
    found = {}
    for entry in os.scandir(out):  # every regular file of a report's name: the earlier report's
        if is_report_name(entry.name) and entry.is_file(follow_symlinks=False):
            found[entry.name] = sha256(Path(entry.path))
    return found


def _kind(path: Path, st: os.stat_result) -> str:
    if stat.S_ISLNK(st.st_mode):
        return f"a symbolic link (to {os.readlink(path)})"
    if stat.S_ISDIR(st.st_mode):
        return "a directory"
    return "not a regular file"


def check(out: Path, names: Iterable[str], known: dict[str, str], force: bool = False) -> None:
    """Refuse (ReportOutputError) where writing ``names`` into ``out`` would write through a link or replace
    a file no earlier report wrote (``known``: ``earlier``), unless ``force`` for the latter."""
    foreign, edited = [], []
    for name in sorted(set(names) | {MANIFEST}):
        path = out / name
        st = _lstat(path)
        if st is None:
            continue
        if not stat.S_ISREG(st.st_mode):
            raise _refuse(out, f"{name} is {_kind(path, st)}; a report writes only its own files, never through "
                               "a link: remove it or pick another --out")
        if name == MANIFEST:
            continue
        if name not in known:
            foreign.append(name)
        elif sha256(path) != known[name]:
            edited.append(name)
    if force:
        return
    if foreign:
        it = "it" if len(foreign) == 1 else "them"
        raise _refuse(out, f"it holds {_names(foreign)}, which no report of this tool wrote there (none in "
                           f"{MANIFEST}): move {it} away, pick another --out, or give --force to replace {it}")
    if edited:
        it = "it" if len(edited) == 1 else "them"
        raise _refuse(out, f"{_names(edited)} changed since a report of this tool wrote {it} there: move {it} "
                           f"away, pick another --out, or give --force to replace {it}")


def _write(out: Path, name: str, data: bytes) -> None:
    """``data`` into ``out/name``: a new file under a temporary name (never a link: O_EXCL, O_NOFOLLOW), then
    renamed over ``name``."""
    tmp = out / f".{name}.{uuid.uuid4().hex[:12]}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, out / name)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def write(made: Path, out: Path, known: dict[str, str]) -> None:
    """Every file of the folder ``made`` into ``out`` (checked with ``check``), then the manifest: these files
    and the earlier report's others still there unchanged."""
    files = dict(known)
    written = {}
    for src in sorted(made.iterdir()):
        data = src.read_bytes()
        _write(out, src.name, data)
        written[src.name] = hashlib.sha256(data).hexdigest()
    for name in list(files):
        st = _lstat(out / name)
        if name in written or st is None or not stat.S_ISREG(st.st_mode):
            files.pop(name)
    files.update(written)
    body = {"tool": "tmcl report", "note": "the files a report of tmcl wrote in this folder, with their sha256: "
                                           "it replaces these and no others (tmcl report --force)",
            "files": dict(sorted(files.items()))}
    _write(out, MANIFEST, (json.dumps(body, indent=1) + "\n").encode())
