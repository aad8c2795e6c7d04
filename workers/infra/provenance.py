"""Which code a run ran: the git commit, the directory the imported ``tmcl`` came from, a digest of the
source files themselves (whatever git says of them: an edit on the same commit changes it), and the
versions of the libraries that decide its numbers. Recorded on every MLflow run (tags).

The commit is found without the ``git`` binary (a Ray job's node may not have one), by reading
``.git/HEAD`` and the ref it names, in this order:

1. ``TMCL_GIT_COMMIT`` (and ``TMCL_GIT_DIRTY``), when whoever started the run set it: ``python -m
   workers.infra.runtime_env`` puts them in a job's runtime environment, since Ray's upload always leaves
   ``.git`` out;
2. the checkout the imported ``tmcl`` package lives in (``<root>/platform/tmcl``);
3. the working directory, when it is a checkout of this project.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import importlib.util
import os
import re
import subprocess
from pathlib import Path

LIBRARIES = ("torch", "ray", "mlflow", "gymnasium", "mujoco", "numpy")
# the packages a run imports: their files are the source a run's digest covers, whatever git says of them
PACKAGES = ("tmcl", "workers", "sweeps", "dashboards", "tmcl_cli")
COMMIT_TAG = "mlflow.source.git.commit"
SOURCE_TAG = "tmcl.source_digest"
DIRTY_TAG = "tmcl.git_dirty"
_HASH = re.compile(r"^[0-9a-f]{40}$")


def package_dir() -> Path:
    import tmcl

    return Path(tmcl.__file__).resolve().parent


def read_commit(root: Path) -> str | None:
    """The commit checked out in the repository at ``root``, from its ``.git`` files, or None."""
    git = root / ".git"
    if git.is_file():  # a worktree or submodule: "gitdir: <path>"
        text = git.read_text().strip()
        if not text.startswith("gitdir:"):
            return None
        git = (root / text.split(":", 1)[1].strip()).resolve()
    try:
        head = (git / "HEAD").read_text().strip()
    except OSError:
        return None
    if _HASH.match(head):
        return head
    if not head.startswith("ref:"):
        return None
    ref = head.split(":", 1)[1].strip()
    for base in (git, _common_dir(git)):
        path = base / ref
        if path.is_file():
            value = path.read_text().strip()
            return value if _HASH.match(value) else None
        packed = base / "packed-refs"
        if packed.is_file():
            for line in packed.read_text().splitlines():
                parts = line.split()
                if len(parts) == 2 and parts[1] == ref and _HASH.match(parts[0]):
                    return parts[0]
    return None


def _common_dir(git: Path) -> Path:
    common = git / "commondir"
    return (git / common.read_text().strip()).resolve() if common.is_file() else git


def _is_project(root: Path) -> bool:
    pyproject = root / "pyproject.toml"
    return pyproject.is_file() and 'name = "tmcl-platform"' in pyproject.read_text()


def commit() -> tuple[str | None, str]:
    """(commit, where it was read from)."""
    if os.environ.get("TMCL_GIT_COMMIT"):
        return os.environ["TMCL_GIT_COMMIT"], "TMCL_GIT_COMMIT"
    pkg = package_dir()
    checkout = pkg.parents[1]
    if pkg.parent.name == "platform" and _is_project(checkout):
        found = read_commit(checkout)
        if found:
            return found, str(checkout)
    try:
        cwd = Path.cwd()
    except FileNotFoundError:  # a Ray job's unpacked working directory, already removed
        return None, ""
    if _is_project(cwd):
        found = read_commit(cwd)
        if found:
            return found, str(cwd)
    return None, ""


def dirty(root: str) -> bool | None:
    """Whether the checkout at ``root`` has uncommitted changes (None: no git binary there)."""
    try:
        out = subprocess.run(["git", "-C", root, "status", "--porcelain", "--untracked-files=no"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return bool(out.stdout.strip()) if out.returncode == 0 else None


def versions() -> dict[str, str]:
    import tmcl

    found = {"tmcl": tmcl.__version__}
    for name in LIBRARIES:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found


@functools.cache
def source_files() -> dict[str, str]:
    """The SHA-256 of every file of the packages a run imports (``PACKAGES``; compiled caches left out), by
    its path from the package's parent (``tmcl/planning/noise.py``). Read once per process, as it starts:
    what a run has imported is what it runs."""
    out: dict[str, str] = {}
    for name in PACKAGES:
        spec = importlib.util.find_spec(name)
        for location in (spec.submodule_search_locations or []) if spec else []:
            root = Path(location)
            for path in sorted(root.rglob("*")):
                if path.is_file() and "__pycache__" not in path.parts and path.suffix not in (".pyc", ".pyo"):
                    out[f"{name}/{path.relative_to(root).as_posix()}"] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def source_digest(files: dict[str, str] | None = None) -> str:
    """One SHA-256 over ``files`` (default: ``source_files()``), each path with its file's digest."""
    files = source_files() if files is None else files
    return hashlib.sha256("".join(f"{k}\0{v}\n" for k, v in sorted(files.items())).encode()).hexdigest()


def source_changes(saved: dict[str, str], now: dict[str, str] | None = None, limit: int = 8) -> str:
    """The files that differ between ``saved`` and ``now`` (default: ``source_files()``), by name: changed,
    added, removed (at most ``limit`` names, then a count)."""
    now = source_files() if now is None else now
    parts = []
    for what, found in (("changed", [k for k in saved if k in now and saved[k] != now[k]]),
                        ("added", [k for k in now if k not in saved]),
                        ("removed", [k for k in saved if k not in now])):
        if found:
            shown = ", ".join(sorted(found)[:limit]) + (f" and {len(found) - limit} more" if len(found) > limit else "")
            parts.append(f"{what} {shown}")
    return "; ".join(parts)


@functools.cache
def tags() -> dict[str, str]:
    """The tags every run gets: the commit (where one is found), where ``tmcl`` came from, versions.
    Read once per process, and early (``tmcl sweep`` calls it before Ray starts): under ``ray job
    submit`` Ray may remove the job's working directory while the job runs."""
    out = {"tmcl.package_dir": str(package_dir()), SOURCE_TAG: source_digest()}
    sha, source = commit()
    if sha:
        out[COMMIT_TAG] = sha
        out["tmcl.git_source"] = source
        if source == "TMCL_GIT_COMMIT" and os.environ.get("TMCL_GIT_DIRTY") in ("true", "false"):
            out[DIRTY_TAG] = os.environ["TMCL_GIT_DIRTY"]
            if os.environ.get("TMCL_GIT_UNTRACKED"):  # uploaded files git does not track
                out["tmcl.git_untracked"] = os.environ["TMCL_GIT_UNTRACKED"][:5000]
        elif source != "TMCL_GIT_COMMIT":
            state = dirty(source)
            if state is not None:
                out[DIRTY_TAG] = str(state).lower()
    out.update({f"versions.{k}": v for k, v in versions().items()})
    return out


def code_identity() -> dict[str, object]:
    """What a checkpoint (and a sweep's state file) records of the code that made it: the commit (None where
    none is found), whether its checkout had uncommitted changes, the libraries' versions, and the source
    itself (``source``: its digest; ``files``: each file's); ``tmcl resume`` and ``tmcl sweep --resume``
    compare it with the code that resumes."""
    t = tags()
    return {"commit": t.get(COMMIT_TAG), "dirty": t.get(DIRTY_TAG), "versions": versions(),
            "source": source_digest(), "files": source_files()}


def code_changes(saved: dict | None) -> list[str]:
    """How the code now differs from ``saved`` (``code_identity`` of a checkpoint; None for one written
    before checkpoints recorded it: nothing to compare; one without ``source``, before they recorded the
    source: its commit and versions compared), one phrase per difference."""
    if not saved:
        return []
    now = code_identity()
    out = []
    if saved.get("commit") != now["commit"]:
        out.append(f"commit {str(saved.get('commit'))[:12]} -> {str(now['commit'])[:12]}")
    if saved.get("source") and saved["source"] != now["source"]:
        which = source_changes(saved.get("files") or {}) if saved.get("files") else ""
        out.append(f"source {saved['source'][:12]} -> {str(now['source'])[:12]}" + (f" ({which})" if which else ""))
    for name, version in (saved.get("versions") or {}).items():
        if now["versions"].get(name) != version:
            out.append(f"{name} {version} -> {now['versions'].get(name)}")
    return out
