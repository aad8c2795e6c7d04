"""Ray behind one door (workers/infra/ray_api.py): no other module of the platform imports Ray (the
import-linter contract, run here as `make lint` runs it), and each private Ray function the door wraps
still does, on the installed Ray, what the platform relies on. A Ray upgrade that moves or changes one of
them fails here, naming it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import jsonschema
import pytest
import yaml

from workers.infra import ray_api

ROOT = Path(__file__).resolve().parents[1]
DOOR = "ray-door"  # the contract's id in pyproject.toml


def test_only_the_door_imports_ray_and_the_contract_catches_another(tmp_path):
    lint = Path(sys.executable).with_name("lint-imports")
    out = subprocess.run([str(lint), "--no-cache", "--contract", DOOR], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "KEPT" in out.stdout
    # the same contract on a copy of the tree with one more `import ray` (in the runtime room) is broken
    copy = tmp_path / "tree"
    for top in ("platform", "workers", "sweeps", "dashboards", "tmcl_cli", "bench"):
        shutil.copytree(ROOT / top, copy / top, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", copy / "pyproject.toml")
    figures = copy / "workers" / "runtime" / "figures.py"
    figures.write_text(figures.read_text() + "\n\ndef _late():\n    import ray  # noqa: F401\n")
    env = {**os.environ, "PYTHONPATH": f"{copy / 'platform'}{os.pathsep}{copy}"}
    broken = subprocess.run([str(lint), "--no-cache", "--contract", DOOR], cwd=copy, capture_output=True,
                            text=True, timeout=300, env=env)
    assert broken.returncode != 0, broken.stdout + broken.stderr
    assert "workers.runtime.figures -> ray" in broken.stdout


def test_the_package_zip_is_what_ray_job_submit_uploads(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "mod.py").write_text("x = 1\n")
    (pkg / "big.bin").write_bytes(b"\0" * 10)
    (pkg / ".gitignore").write_text("ignored.txt\n")
    (pkg / "ignored.txt").write_text("no")
    out = tmp_path / "pkg.zip"
    ray_api.zip_package(str(pkg), ["*.bin"], str(out))
    names = {n for n in zipfile.ZipFile(out).namelist() if not n.endswith("/")}
    assert {"pkg/__init__.py", "pkg/sub/mod.py"} <= names  # the package's own directory at the top
    assert not {"pkg/big.bin", "pkg/ignored.txt"} & names  # the excludes and the .gitignore honoured


def test_rays_utilization_score_ranks_a_fitting_node_and_refuses_one_too_small():
    from ray.autoscaler._private.node_provider_availability_tracker import NodeAvailabilitySummary

    none_failed = NodeAvailabilitySummary(node_availabilities={})
    score = ray_api.utilization_score({"CPU": 4, "GPU": 1}, [{"CPU": 2, "GPU": 1}], none_failed)
    assert isinstance(score, tuple) and score[0] is True  # first: the GPU is used (what prefer_spot keeps)
    assert ray_api.utilization_score({"CPU": 1}, [{"CPU": 2}], none_failed) is None


def test_rays_cluster_schema_takes_the_committed_file_and_refuses_a_wrong_key():
    cfg = yaml.safe_load((ROOT / "docker" / "cluster.yaml").read_text())
    ray_api.validate_cluster_config(cfg)
    with pytest.raises(jsonschema.ValidationError):
        ray_api.validate_cluster_config({**cfg, "max_workers": "many"})


def test_the_door_names_the_ray_its_private_functions_were_read_against():
    pinned = next(line.split("==")[1].strip() for line in (ROOT / "docker" / "constraints.txt").read_text().splitlines()
                  if line.startswith("ray"))
    assert ray_api.RAY_CHECKED == pinned.split(";")[0].split("[")[0], (
        "docker/constraints.txt pins another Ray: read the private functions in workers/infra/ray_api.py against it "
        "(tests/test_ray_api.py runs each) and set RAY_CHECKED")
