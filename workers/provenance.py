"""Which code a run ran: the git commit, the directory the imported ``tmcl`` came from, and the versions
of the libraries that decide its numbers. Recorded on every MLflow run (tags).

The commit is found without the ``git`` binary (a Ray job's node may not have one), by reading
``.git/HEAD`` and the ref it names, in this order:

1. ``TMCL_GIT_COMMIT`` (and ``TMCL_GIT_DIRTY``), when whoever started the run set it: ``python -m
   workers.runtime_env`` puts them in a job's runtime environment, since Ray's upload always leaves
   ``.git`` out;
2. the checkout the imported ``tmcl`` package lives in (``<root>/platform/tmcl``);
3. the working directory, when it is a checkout of this project.
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import re
import subprocess
from pathlib import Path

LIBRARIES = ("torch", "ray", "mlflow", "gymnasium", "mujoco", "numpy")
COMMIT_TAG = "mlflow.source.git.commit"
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
def tags() -> dict[str, str]:
    """The tags every run gets: the commit (where one is found), where ``tmcl`` came from, versions.
    Read once per process, and early (``tmcl sweep`` calls it before Ray starts): under ``ray job
    submit`` Ray may remove the job's working directory while the job runs."""
    out = {"tmcl.package_dir": str(package_dir())}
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
    """What a checkpoint records of the code that made it: the commit (None where none is found), whether
    its checkout had uncommitted changes, and the libraries' versions; ``tmcl resume`` compares it with the
    code that resumes."""
    t = tags()
    return {"commit": t.get(COMMIT_TAG), "dirty": t.get(DIRTY_TAG), "versions": versions()}


def code_changes(saved: dict | None) -> list[str]:
    """How the code now differs from ``saved`` (``code_identity`` of a checkpoint; None for one written
    before checkpoints recorded it: nothing to compare), one phrase per difference."""
    if not saved:
        return []
    now = code_identity()
    out = []
    if saved.get("commit") != now["commit"]:
        out.append(f"commit {str(saved.get('commit'))[:12]} -> {str(now['commit'])[:12]}")
    for name, version in (saved.get("versions") or {}).items():
        if now["versions"].get(name) != version:
            out.append(f"{name} {version} -> {now['versions'].get(name)}")
    return out
