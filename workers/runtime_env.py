"""The runtime environment of ``ray job submit``, as JSON: ``workers/runtime_env.yaml`` with its paths
made absolute, plus the commit of this checkout (``TMCL_GIT_COMMIT``, ``TMCL_GIT_DIRTY``), which Ray's
upload cannot carry (it always leaves ``.git`` out). From the repository root:

    ray job submit --address http://<head>:8265 --runtime-env-json "$(python -m workers.runtime_env)" -- tmcl ...
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
SPEC = Path(__file__).with_name("runtime_env.yaml")


def runtime_env(root: Path = ROOT) -> dict:
    env = yaml.safe_load(SPEC.read_text())
    env["working_dir"] = str((root / env["working_dir"]).resolve())
    env["py_modules"] = [str((root / m).resolve()) for m in env["py_modules"]]
    env.setdefault("env_vars", {})
    commit = _git(root, "rev-parse", "HEAD")
    if commit:
        env["env_vars"]["TMCL_GIT_COMMIT"] = commit
        status = _git(root, "status", "--porcelain", "--untracked-files=no")
        env["env_vars"]["TMCL_GIT_DIRTY"] = "true" if status else "false"
    return env


def _git(root: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


if __name__ == "__main__":
    env = runtime_env()
    if "TMCL_GIT_COMMIT" not in env["env_vars"]:
        print(f"[tmcl] {ROOT} is not a git checkout (or git is missing): the job's runs get no commit tag",
              file=sys.stderr)
    print(json.dumps(env))
