"""The images can't be built or run here (no Docker engine). What can be checked without one is checked with
the real tools: the compose files through Docker Compose's own `config` (the compose-go binary), the
Dockerfile through hadolint, the build context through docker-py's .dockerignore matcher, the pins through
the installed distributions' metadata, MLflow's host and auth rules through the installed MLflow."""

import importlib.util
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import ray
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
DOCKERFILE = (DOCKER / "Dockerfile").read_text()
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
# the dev extra installs both tools on Linux x86-64 (CI); elsewhere their tests skip
TOOLS_PLATFORM = sys.platform == "linux" and platform.machine() == "x86_64"
# the only values interpolated into the compose files, neither a secret (tracking.yaml, local.env)
INTERPOLATED = {"TMCL_MLFLOW_BIND", "TMCL_MLFLOW_ALLOWED_HOSTS"}
IMAGE_SERVICES = ("mlflow", "ray-head", "ray-worker", "ray-gpu-worker")
RAY_NODES = ("ray-head", "ray-worker", "ray-gpu-worker")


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


def tool(name: str) -> Path:
    if not TOOLS_PLATFORM:
        pytest.skip(f"{name} ships for Linux x86-64 only")
    if name == "docker-compose":
        # the wheel's Go binary itself: its `docker-compose` script drops the exit status (always 0)
        spec = importlib.util.find_spec("compose")
        assert spec and spec.origin, "compose-go is not installed: pip install -e '.[dev]'"
        path = Path(spec.origin).parent / "docker-compose"
    else:
        path = Path(shutil.which(name, path=os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]])) or "")
    assert path.is_file(), f"{name} is not installed: pip install -e '.[dev]'"
    return path


def compose(tmp_path: Path, *args: str, env_file: str | None = None) -> subprocess.CompletedProcess:
    """`docker compose <args>` on a copy of docker/ without secrets or an env file of the developer's, in an
    environment without the interpolated variables: what a fresh clone gives."""
    copy = tmp_path / "docker"
    shutil.copytree(DOCKER, copy, ignore=shutil.ignore_patterns("secrets", ".env"))
    if env_file:
        shutil.copy(DOCKER / env_file, copy / ".env")
    env = {k: v for k, v in os.environ.items() if k not in INTERPOLATED and not k.startswith("COMPOSE_")}
    return subprocess.run([tool("docker-compose"), *args], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=60)


def resolved(tmp_path: Path, *args: str, env_file: str | None = None) -> dict:
    """The model compose resolves (includes, merges, interpolation); fails on any error or warning."""
    out = compose(tmp_path, *args, "config", "--format", "json", env_file=env_file)
    assert out.returncode == 0 and not out.stderr.strip(), out.stderr
    return json.loads(out.stdout)


@pytest.fixture(scope="module")
def local(tmp_path_factory) -> dict:
    return resolved(tmp_path_factory.mktemp("local"), "-f", "docker/compose.yaml", "--profile", "gpu")


@pytest.fixture(scope="module")
def tracking(tmp_path_factory) -> dict:
    """The tracking server alone, with the example env file as the operator's docker/.env."""
    return resolved(tmp_path_factory.mktemp("tracking"), "-f", "docker/tracking.yaml",
                    env_file="tracking.env.example")


def env_file(name: str) -> dict[str, str]:
    lines = (DOCKER / name).read_text().splitlines()
    return dict(line.split("=", 1) for line in lines if line and not line.startswith("#"))


def ray_start(service: dict) -> list[str]:
    command = service["command"]
    assert command[:2] == ["ray", "start"], command
    return command


def option(command: list[str], name: str) -> str:
    assert name in command, (name, command)
    return command[command.index(name) + 1]


# --- versions -------------------------------------------------------------------------------------------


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


def load_constraints_module():
    spec = importlib.util.spec_from_file_location("docker_constraints", DOCKER / "constraints.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def constraints() -> dict[str, str]:
    pins = {}
    for line in (DOCKER / "constraints.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            name, version = line.split("==")
            assert canonicalize_name(name) not in pins, f"{name} pinned twice"
            pins[canonicalize_name(name)] = version
    return pins


def test_constraints_pin_every_distribution_the_image_installs():
    gen = load_constraints_module()
    # the generator's roots are what the Dockerfile installs with the constraints
    install = next(line for line in DOCKERFILE.splitlines() if "-c docker/constraints.txt" in line)
    quoted = re.findall(r'"([^"]+)"', install)
    assert [q.replace(".[", f"{gen.PROJECT}[") for q in quoted] == list(gen.ROOTS)
    pins = constraints()
    assert gen.PROJECT not in pins, "the project is installed from its source, never from an index"
    assert pins["torch"] == arg("TORCH_VERSION") and pins["ray"] == arg("RAY_VERSION")
    assert all("+" not in v for v in pins.values()), "local build tags (+cpu) pin one build only"
    # every distribution the roots need here is pinned (markers evaluated for Linux x86-64, CPython 3.11)
    needed = gen.closure()
    missing = sorted(set(gen.pins(needed)) - set(pins))
    assert not missing, f"not in docker/constraints.txt: {missing}; regenerate it (docker/README.md)"
    # every pin satisfies the project's ranges, and the ranges of every pinned distribution whose metadata
    # is the one installed here (the same version)
    requirements = [Requirement(r) for r in PYPROJECT["project"]["dependencies"]]
    requirements += [Requirement(r) for r in PYPROJECT["project"]["optional-dependencies"]["test"]]
    for name, dist in needed.items():
        if pins.get(name) == gen.pins({name: dist}).get(name):
            requirements += [Requirement(r) for r in dist.requires or []]
    for req in requirements:
        name = canonicalize_name(req.name)
        if name in pins and (req.marker is None or req.marker.evaluate({"extra": ""})):
            assert req.specifier.contains(pins[name], prereleases=True), f"{name}=={pins[name]} vs {req}"


# --- the Dockerfile -------------------------------------------------------------------------------------


def test_dockerfile_passes_hadolint():
    out = subprocess.run([tool("hadolint"), "--no-color", "docker/Dockerfile"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_tracking_servers_slim_image_passes_hadolint_and_installs_pinned():
    """docker/mlflow.Dockerfile: MLflow's server alone (no Ray, no torch), every version from the constraints,
    MLflow's the tested one; the compose file's tracking server and the cloud head run it."""
    out = subprocess.run([tool("hadolint"), "--no-color", "docker/mlflow.Dockerfile"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    text = (DOCKER / "mlflow.Dockerfile").read_text()
    installs = re.findall(r"pip install [^\n]*", text)
    assert installs and all("-c constraints.txt" in i for i in installs)
    assert "ray" not in " ".join(installs) and "torch" not in " ".join(installs)
    assert re.search(r"^FROM python:3\.11-slim$", text, re.M)
    copied = {c for line in re.findall(r"^COPY (.+) \S+$", text, re.M) for c in line.split()}
    ignore = (ROOT / ".dockerignore").read_text().split()
    assert all(f"!{c}" in ignore for c in copied), copied  # the build context sends what it copies
    version = constraints()["mlflow"]
    assert f"tmcl-mlflow:{version}" in (DOCKER / "tracking.yaml").read_text()


def test_stage_declares_the_args_it_uses():
    # an ARG set before FROM is visible to FROM only (Dockerfile reference, "Understand how ARG and FROM
    # interact"): a RUN using it must declare it again inside the stage
    stage = DOCKERFILE.split("\nFROM ", 1)[1].split("\n", 1)[1]
    declared = set(re.findall(r"^ARG (\w+)", stage, re.M))
    used = set(re.findall(r"\$\{(\w+)", stage)) | set(re.findall(r"os\.environ\['(\w+)'\]", stage))
    local = {"index"}  # a shell variable of the torch step
    assert used - local <= declared, used - local - declared


def test_torch_build_follows_the_variant():
    stage = DOCKERFILE.split("\nFROM ", 1)[1]
    # the CPU image takes PyTorch's CPU wheel index unless told otherwise; the GPU image PyPI's CUDA wheel
    assert re.search(r'\[ "\$\{VARIANT\}" = "-gpu" \]; then index=https://pypi\.org/simple;\s*\\\s*'
                     r"else index=https://download\.pytorch\.org/whl/cpu", stage)
    assert '--index-url "$index" "torch==${TORCH_VERSION}"' in stage
    # and the build fails unless torch is a CUDA build exactly when VARIANT=-gpu
    check = stage.split("python -c", 1)[1]
    assert "(torch.version.cuda is not None) == gpu" in check and "os.environ['VARIANT'] == '-gpu'" in check
    # every pip install is pinned: torch by version, the rest by the constraints
    for install in re.findall(r"pip install [^\n]*", stage):
        assert "-c docker/constraints.txt" in install or "--no-deps" in install and "torch==" in install


def test_image_copies_every_package():
    for pkg in ("platform", "workers", "sweeps", "dashboards"):
        assert re.search(rf"^COPY .* {pkg} \./{pkg}$", DOCKERFILE, re.M), pkg


def test_volume_mount_points_belong_to_the_image_user(local):
    # a new, empty named volume is filled with what the image has at its mount point, owner included: the
    # mount points must exist in the image, owned by ray (uid 1000), the user the containers run as
    made = re.search(r"mkdir -p ([^\n&\\]+)", DOCKERFILE).group(1).split()
    owned = re.search(r"chown ray:users ([^\n&\\]+)", DOCKERFILE).group(1).split()
    for name in IMAGE_SERVICES:
        for volume in local["services"][name]["volumes"]:
            assert volume["target"] in made and volume["target"] in owned, (name, volume["target"])
    assert re.findall(r"^USER (\S+)", DOCKERFILE, re.M)[-1].split(":")[0] == "1000"


def test_build_context_sends_only_what_the_image_copies():
    from docker.utils.build import PatternMatcher

    lines = (ROOT / ".dockerignore").read_text().splitlines()
    ignore = PatternMatcher([line for line in lines if line.strip() and not line.startswith("#")])
    for path in (".venv/bin/python", ".git/HEAD", "docker/secrets/ray_auth_token", "docker/.env", ".env",
                 "mlflow.db", "mlruns/0/meta.yaml", "mlartifacts/1/a", "results/cpu-study/mlflow.db",
                 "runs/a", "reports/index.html", "ray_results/x", "platform/tmcl/__pycache__/cli.cpython-311.pyc",
                 "tmcl_platform.egg-info/PKG-INFO"):
        assert ignore.matches(path), f"{path} would be sent to the builder"
    for source in re.findall(r"^COPY --chown=\S+ (.+) \S+$", DOCKERFILE, re.M):
        for src in source.split():
            files = [src] if (ROOT / src).is_file() else [
                str(p.relative_to(ROOT)) for p in (ROOT / src).rglob("*") if p.is_file() and not any(part == "__pycache__" or part.endswith(".egg-info") for part in p.parts)]
            assert files, src
            sent = [f for f in files if not ignore.matches(f)]
            assert sent == files, f"COPY {src}: .dockerignore leaves out {sorted(set(files) - set(sent))[:5]}"


# --- the compose files ----------------------------------------------------------------------------------


def test_compose_has_the_cluster_services(local):
    services = local["services"]
    assert set(services) == {"postgres", "mlflow", "ray-head", "ray-worker", "ray-gpu-worker"}
    server = services["mlflow"]["entrypoint"][-1]
    assert "postgresql://mlflow@postgres" in server and "--app-name basic-auth" in server
    assert "--artifacts-destination /mlflow/artifacts" in server
    for name in ("mlflow", "ray-head", "ray-worker"):
        assert "/mlflow/artifacts" in {v["target"] for v in services[name]["volumes"] if v["source"] == "mlflow-artifacts"}
        assert services[name]["image"] == ("tmcl-platform:cpu" if name != "mlflow" else f"tmcl-mlflow:{constraints()['mlflow']}")
    assert "--head" in ray_start(services["ray-head"])
    assert option(ray_start(services["ray-worker"]), "--address") == "ray-head:6379"
    gpu = services["ray-gpu-worker"]
    assert gpu["image"] == "tmcl-platform:gpu" and gpu["build"]["args"]["VARIANT"] == "-gpu"
    assert gpu["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]


def test_ray_nodes_declare_their_cpus_and_an_object_store_that_fits_shm(local):
    for name in RAY_NODES:
        service = local["services"][name]
        command = ray_start(service)
        cpus = float(option(command, "--num-cpus"))
        if name != "ray-head":  # the head runs the driver next to its one trial: no limit, one logical CPU
            assert cpus == float(service["deploy"]["resources"]["limits"]["cpus"]), name
        # Ray keeps its object store in /dev/shm only if it fits (else slow disk, or no start)
        assert 75 * 2**20 <= int(option(command, "--object-store-memory")) < int(service["shm_size"]), name


def test_services_restart_and_mlflow_reports_health(local, tracking):
    for model in (local, tracking):
        for name, service in model["services"].items():
            assert service.get("restart") in ("unless-stopped", "always", "on-failure"), name
        check = model["services"]["mlflow"]["healthcheck"]
        assert check["test"][0] == "CMD" and "http://localhost:5000/health" in check["test"][-1]
    assert local["services"]["ray-head"]["depends_on"]["mlflow"]["condition"] == "service_healthy"
    # /health answers with no user under the basic-auth app and whatever the Host header (installed MLflow)
    from mlflow.server.auth import is_unprotected_route
    from mlflow.server.security_utils import is_health_endpoint

    assert is_unprotected_route("/health") and is_health_endpoint("/health")


def test_worker_replicas_survive_a_profile(tmp_path, local):
    plain = resolved(tmp_path, "-f", "docker/compose.yaml")
    assert "ray-gpu-worker" not in plain["services"]
    for model in (plain, local):
        assert model["services"]["ray-worker"]["deploy"]["replicas"] >= 2


def test_secrets_are_files_given_only_where_used(local, tracking):
    texts = {p.name: p.read_text() for p in (DOCKER / "compose.yaml", DOCKER / "tracking.yaml")}
    for name, text in texts.items():
        # nothing interpolated but the two non-secret settings, and never with a default
        assert set(re.findall(r"(?<!\$)\$\{(\w+)", text)) <= INTERPOLATED, name
        assert ":-" not in text and "PASSWORD:" not in text.replace("POSTGRES_PASSWORD_FILE:", ""), name
    assert set(env_file("local.env")) == set(env_file("tracking.env.example")) == INTERPOLATED
    for model in (local, tracking):
        assert all(Path(s["file"]).parent.name == "secrets" for s in model["secrets"].values())
        uses = {n: {s["source"] for s in svc.get("secrets", [])} for n, svc in model["services"].items()}
        assert uses["postgres"] == {"postgres_password"}
        assert uses["mlflow"] == {"postgres_password", "mlflow_admin_password", "mlflow_flask_secret"}
        for name, service in model["services"].items():
            if name in RAY_NODES:
                assert uses[name] == {"ray_auth_token", "mlflow_admin_password"}
            assert not any(re.search(r"PASSWORD$|SECRET|TOKEN$", k) for k in service.get("environment", {})), name
            assert "RAY_AUTH_TOKEN" not in json.dumps(service) or name in RAY_NODES
        # every password a process needs it reads from its file, in the shell that execs it
        assert model["services"]["mlflow"]["entrypoint"][-1].count("$(cat /run/secrets/") == 3
    auth = (DOCKER / "mlflow-auth.ini").read_text()
    assert not re.search(r"^admin_password", auth, re.M) and "default_permission = NO_PERMISSIONS" in auth
    ignored = (ROOT / ".gitignore").read_text().split()
    assert ".env" in ignored and "docker/.env" in ignored and "docker/secrets/" in ignored


def allowed(service: dict) -> list[str]:
    """The server's allowed hosts, read as MLflow reads them (mlflow server passes --allowed-hosts on in
    this variable); none on the command line, where it would hide the variable."""
    assert "--allowed-hosts" not in service["entrypoint"][-1]
    return [h.strip() for h in service["environment"]["MLFLOW_SERVER_ALLOWED_HOSTS"].split(",")]


def test_local_cluster_publishes_on_the_loopback_and_allows_its_names(local):
    from mlflow.server.security_utils import is_allowed_host_header

    for name, service in local["services"].items():
        for port in service.get("ports", []):
            assert port["host_ip"] == "127.0.0.1", (name, port)
    hosts = allowed(local["services"]["mlflow"])
    for host in ("mlflow:5000", "localhost:5000", "127.0.0.1:5000"):
        assert is_allowed_host_header(hosts, host), host
    assert not is_allowed_host_header(hosts, "evil.example:5000")


def test_tracking_server_on_its_own_host(tmp_path, tracking):
    from mlflow.server.security_utils import is_allowed_host_header

    assert tracking["name"] == "tmcl-tracking" and set(tracking["services"]) == {"postgres", "mlflow"}
    example = env_file("tracking.env.example")
    mlflow = tracking["services"]["mlflow"]
    assert [p["host_ip"] for p in mlflow["ports"]] == [example["TMCL_MLFLOW_BIND"]]
    assert allowed(mlflow) == example["TMCL_MLFLOW_ALLOWED_HOSTS"].split(",")
    # the address the nodes use passes MLflow's check: the Host header carries the port
    assert is_allowed_host_header(allowed(mlflow), f"{example['TMCL_MLFLOW_BIND']}:5000")
    # with no env file it refuses to start rather than publish on a default address
    out = compose(tmp_path, "-f", "docker/tracking.yaml", "config")
    assert out.returncode != 0 and "TMCL_MLFLOW_" in out.stderr


def test_mlflow_host_patterns_as_the_readme_says():
    # docker/README.md describes these matching rules of the installed MLflow
    from mlflow.server.security_utils import is_allowed_host_header as ok

    assert ok(["10.0.*"], "10.0.1.5:5000") and not ok(["10.*"], "10.example.com:5000")
    assert not ok(["*.internal"], "mlflow.ec2.internal:5000") and ok(["*.internal:5000"], "mlflow.ec2.internal:5000")
    assert not ok(["mlflow.internal"], "mlflow.internal:5000")

