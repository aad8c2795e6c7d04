"""The images can't be built here (no Docker engine): check that what they pin agrees with the project."""

import re
import sys
import tomllib
from pathlib import Path

import ray
import yaml
from packaging.specifiers import SpecifierSet

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = (ROOT / "docker" / "Dockerfile").read_text()
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def arg(name: str) -> str:
    m = re.search(rf"^ARG {name}=(\S*)$", DOCKERFILE, re.M)
    assert m, f"Dockerfile has no ARG {name}"
    return m.group(1)


def dependency(name: str) -> SpecifierSet:
    for dep in PYPROJECT["project"]["dependencies"]:
        m = re.match(rf"^{re.escape(name)}(\[[^\]]*\])?(.*)$", dep)
        if m:
            return SpecifierSet(m.group(2))
    raise AssertionError(f"{name} is not a dependency")


def test_ray_version_matches_project_and_installed():
    version = arg("RAY_VERSION")
    assert version in dependency("ray")
    assert version == ray.__version__, "the image's Ray must be the Ray the project is tested with"


def test_python_and_torch_versions_match():
    tag = arg("PYTHON_TAG")
    assert re.fullmatch(r"py3\d+", tag)
    image_python = f"3.{tag[3:]}"
    assert image_python in SpecifierSet(PYPROJECT["project"]["requires-python"])
    assert image_python == f"{sys.version_info.major}.{sys.version_info.minor}"
    torch_version = arg("TORCH_VERSION")
    assert torch_version in dependency("torch")
    assert f"torch=={torch_version}" in (ROOT / "Makefile").read_text()
    assert "FROM rayproject/ray:${RAY_VERSION}-${PYTHON_TAG}${VARIANT}" in DOCKERFILE
    assert "MUJOCO_GL=egl" in DOCKERFILE


def test_image_copies_every_package():
    for pkg in ("platform", "workers", "sweeps", "dashboards"):
        assert re.search(rf"^COPY .* {pkg} \./{pkg}$", DOCKERFILE, re.M), pkg


def test_compose_has_the_cluster_services():
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert {"postgres", "mlflow", "ray-head", "ray-worker"} <= set(services)
    assert "postgresql://" in services["mlflow"]["command"]
    assert "--artifacts-destination /mlflow/artifacts" in services["mlflow"]["command"]
    for name in ("mlflow", "ray-head", "ray-worker"):
        assert "mlflow-artifacts:/mlflow/artifacts" in services[name]["volumes"]
        assert services[name]["image"] == "tmcl-platform:cpu"
    assert "ray start --head" in services["ray-head"]["command"]
    assert "ray-head:6379" in services["ray-worker"]["command"]


def test_cluster_launcher_config():
    cfg = yaml.safe_load((ROOT / "docker" / "cluster.yaml").read_text())
    assert cfg["head_node_type"] in cfg["available_node_types"]
    assert cfg["docker"]["image"].endswith("tmcl-platform:gpu")
    assert any("ray start --head" in c for c in cfg["head_start_ray_commands"])
