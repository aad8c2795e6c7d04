"""The images can't be built here (no Docker engine): check that what they pin agrees with the project."""

import json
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
    server = services["mlflow"]["entrypoint"][-1]
    assert "postgresql://mlflow@postgres" in server and "--app-name basic-auth" in server
    assert "--artifacts-destination /mlflow/artifacts" in server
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


def test_compose_is_safe_and_reachable():
    text = (ROOT / "docker" / "compose.yaml").read_text()
    services = yaml.safe_load(text)["services"]
    # secrets: files, each only where it is used, never on a command line, in the environment or defaulted
    assert ":-" not in text and "PASSWORD:" not in text.replace("POSTGRES_PASSWORD_FILE:", "")
    declared = yaml.safe_load(text)["secrets"]
    assert all(v["file"].startswith("./secrets/") for v in declared.values())
    node = yaml.safe_load(text)["x-node"]
    uses = {name: set(s.get("secrets", node["secrets"] if name.startswith("ray-") else [])) for name, s in services.items()}
    assert uses["postgres"] == {"postgres_password"}
    assert uses["mlflow"] == {"postgres_password", "mlflow_admin_password", "mlflow_flask_secret"}
    assert uses["ray-head"] == uses["ray-worker"] == {"ray_auth_token", "mlflow_admin_password"}
    assert all("RAY_AUTH_TOKEN" not in json.dumps(s) for n, s in services.items() if not n.startswith("ray-"))
    # nothing interpolated from the host's environment (a secret there would land in the command lines); every
    # password a process needs it reads from its file, in the shell that execs it
    assert "${" not in text
    assert services["mlflow"]["entrypoint"][-1].count("$$(cat /run/secrets/") == 3
    auth = (ROOT / "docker" / "mlflow-auth.ini").read_text()
    assert not re.search(r"^admin_password", auth, re.M) and "default_permission = NO_PERMISSIONS" in auth
    # the names the clients use are allowed hosts (MLflow 3 answers 403 to others)
    allowed = services["mlflow"]["entrypoint"][-1].split("--allowed-hosts", 1)[1].split()[0].split(",")
    assert {"mlflow:5000", "localhost:5000"} <= set(allowed)
    # published ports on the loopback only
    for name, service in services.items():
        for port in service.get("ports", []):
            assert port.startswith("127.0.0.1:"), (name, port)
    gpu = services["ray-gpu-worker"]
    assert gpu["image"] == "tmcl-platform:gpu" and gpu["build"]["args"]["VARIANT"] == "-gpu"
    assert gpu["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
    ignored = (ROOT / ".gitignore").read_text().split()
    assert ".env" in ignored and "docker/.env" in ignored and "docker/secrets/" in ignored
    excludes = yaml.safe_load((ROOT / "workers" / "runtime_env.yaml").read_text())["excludes"]
    assert {".env", "docker/.env", "docker/secrets", ".git"} <= set(excludes)


def test_cluster_launcher_has_gpu_workers():
    cfg = yaml.safe_load((ROOT / "docker" / "cluster.yaml").read_text())
    nodes = cfg["available_node_types"]
    assert any(n["resources"].get("GPU", 0) >= 1 for n in nodes.values())
    assert nodes[cfg["head_node_type"]]["resources"] == {"CPU": 0}
