"""The runtime environment of ``ray job submit``, as JSON: ``workers/infra/runtime_env.yaml`` with its paths
made absolute, plus what Ray's upload cannot carry (it never includes ``.git``): the checkout's commit
(``TMCL_GIT_COMMIT``) and whether the code uploaded is that commit's (``TMCL_GIT_DIRTY``: ``true`` where a
tracked file has changed or the upload holds a file git does not track; ``TMCL_GIT_UNTRACKED`` names
those files). From the repository root:

    ray job submit --address http://127.0.0.1:8265 --runtime-env-json "$(python -m workers.infra.runtime_env)" -- tmcl ...

``uploaded(env)`` lists what Ray uploads, packaged by Ray's own code with the excludes applied.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
SPEC = Path(__file__).with_name("runtime_env.yaml")
NAMED = 10  # untracked files named in TMCL_GIT_UNTRACKED


def runtime_env(root: Path = ROOT) -> dict:
    env = yaml.safe_load(SPEC.read_text())
    env["py_modules"] = [str((root / m).resolve()) for m in env["py_modules"]]
    env.setdefault("env_vars", {})
    commit = _git(root, "rev-parse", "HEAD")
    if commit:
        env["env_vars"]["TMCL_GIT_COMMIT"] = commit
        # changes that reach the job: the uploaded packages' (a changed benchmark result or doc does not)
        changed = _git(root, "status", "--porcelain", "--untracked-files=no", "--",
                       *(str(Path(m).relative_to(root)) for m in env["py_modules"]))
        untracked = untracked_uploads(env, root)
        env["env_vars"]["TMCL_GIT_DIRTY"] = "true" if changed or untracked else "false"
        if untracked:
            more = f" and {len(untracked) - NAMED} more" if len(untracked) > NAMED else ""
            env["env_vars"]["TMCL_GIT_UNTRACKED"] = ", ".join(untracked[:NAMED]) + more
    return env


def uploaded(env: dict) -> list[str]:
    """Every file Ray uploads for ``env``'s ``py_modules``, relative to the directory above each package
    (``tmcl/...``, ``workers/...``): each package zipped by Ray's packaging with the excludes, as
    ``ray job submit`` does, and the archive's names read back."""
    from workers.infra import ray_api

    files = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, module in enumerate(env["py_modules"]):
            out = Path(tmp) / f"{i}.zip"
            ray_api.zip_package(module, env.get("excludes") or [], str(out))
            with zipfile.ZipFile(out) as z:
                files += [n for n in z.namelist() if not n.endswith("/")]
    return sorted(files)


def untracked_uploads(env: dict, root: Path = ROOT) -> list[str]:
    """The uploaded files git does not track (ignored ones included), as paths in the checkout."""
    modules = [Path(m) for m in env["py_modules"]]
    listed = _git(root, "ls-files", "-z", "--", *(str(m.relative_to(root)) for m in modules))
    if listed is None:
        return []
    tracked = {p for p in listed.split("\0") if p}
    found = []
    for name in uploaded(env):
        top, _, rest = name.partition("/")
        module = next(m for m in modules if m.name == top)
        path = (module / rest).relative_to(root).as_posix()
        if path not in tracked:
            found.append(path)
    return found


def _git(root: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


CREDENTIALS = ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD")  # never in a job's runtime env


def with_region(env: dict, region: str | None) -> dict:
    """``env`` with the job's AWS region (``AWS_DEFAULT_REGION``, and ``AWS_REGION`` which newer SDKs read
    first): every boto3 client of the job's processes is made in it. Without one, a process on an EC2 node
    reads its node's own (``workers.infra.tracking.aws_region``)."""
    if region:
        env["env_vars"]["AWS_DEFAULT_REGION"] = env["env_vars"]["AWS_REGION"] = region
    return env


def cluster_region(path: Path = ROOT / "docker" / "cluster.yaml") -> str | None:
    """The region of the cluster file (``provider.region``, written once there), or None."""
    import yaml

    try:
        cfg = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError):
        return None
    region = (cfg.get("provider") or {}).get("region")
    return str(region) if region else None


def with_password_reference(env: dict, ssm: str | None = None, file: str | None = None) -> dict:
    """``env`` with where the job's processes find the tracking password: an SSM Parameter Store name, read
    on each node with its instance role (``TMCL_TRACKING_PASSWORD_SSM``), or a file on the nodes
    (``TMCL_TRACKING_PASSWORD_FILE``). Only that reference reaches Ray's job table, which anyone holding the
    cluster's token reads in plain text, with the rest of the runtime environment and the entrypoint."""
    if ssm:
        env["env_vars"]["TMCL_TRACKING_PASSWORD_SSM"] = ssm
    if file:
        env["env_vars"]["TMCL_TRACKING_PASSWORD_FILE"] = file
    return env


# what the GPU check (bench/gpu_check.sh) needs beside the packages: the benchmarks, the tests (conftest and
# their helpers) and pyproject.toml (pytest's markers and settings)
GPU_CHECK_FILES = ("bench", "tests", "pyproject.toml")


def gpu_check(env: dict, out: str, root: Path = ROOT) -> dict:
    """``env`` for the GPU check as a job (``ray job submit --entrypoint-num-gpus 1 ... -- bash
    bench/gpu_check.sh``): a working directory of the benchmarks and the tests (copied to a folder of its
    own, which the submission uploads), and ``GPU_CHECK_OUT``, where the script copies the results it
    appended to bench/RESULTS.md (an ``s3://`` prefix the nodes may write, or a path)."""
    import shutil

    staged = Path(tempfile.mkdtemp(prefix="tmcl-gpu-check-"))
    for name in GPU_CHECK_FILES:
        src = root / name
        if src.is_dir():
            shutil.copytree(src, staged / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache"))
        else:
            shutil.copy2(src, staged / name)
    env["working_dir"] = str(staged)
    env["env_vars"]["GPU_CHECK_OUT"] = out
    return env


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m workers.infra.runtime_env", description=__doc__.split("\n\n")[0])
    p.add_argument("--tracking-password-ssm", metavar="PARAMETER",
                   help="the SSM parameter the job's processes read the tracking password from (a cloud cluster: "
                        "setup.py made /tmcl/mlflow/job-password)")
    p.add_argument("--region", metavar="REGION", default=None,
                   help="the job's AWS region (AWS_DEFAULT_REGION in its runtime env; default: provider.region of "
                        "docker/cluster.yaml)")
    p.add_argument("--tracking-password-file", metavar="PATH",
                   help="a file on every node holding the tracking password (mode 600)")
    p.add_argument("--gpu-check", metavar="OUT",
                   help="the GPU check's job: ship bench/ and tests/ too, and copy its results to OUT (s3://...)")
    p.add_argument("--with-tracking-credentials", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.with_tracking_credentials:
        print("python -m workers.infra.runtime_env: --with-tracking-credentials put the password in Ray's job table, "
              "which anyone holding the cluster's token reads: give --tracking-password-ssm PARAMETER (or "
              "--tracking-password-file PATH) and the user in the tracking URI (https://tmcl-job@SERVER:5000)",
              file=sys.stderr)
        return 2
    env = with_password_reference(runtime_env(), args.tracking_password_ssm, args.tracking_password_file)
    env = with_region(env, args.region or cluster_region())
    if args.gpu_check:
        gpu_check(env, args.gpu_check)
    if "TMCL_GIT_COMMIT" not in env["env_vars"]:
        print(f"[tmcl] {ROOT} is not a git checkout (or git is missing): the job's runs get no commit tag",
              file=sys.stderr)
    elif env["env_vars"].get("TMCL_GIT_UNTRACKED"):
        print(f"[tmcl] the upload holds files git does not track ({env['env_vars']['TMCL_GIT_UNTRACKED']}): the "
              "job's runs are tagged tmcl.git_dirty=true", file=sys.stderr)
    print(json.dumps(env))
    return 0


if __name__ == "__main__":
    sys.exit(main())
