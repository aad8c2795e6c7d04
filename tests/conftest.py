"""Session-wide test settings, and the Ray cluster that the fault tests' runs join."""

import os
import secrets
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from procs import flags, kill_all, node_ports, ray_start, with_marker


def pytest_configure(config):
    # Ray 2.61 turns token authentication on for every cluster: a `ray start` without a token refuses to
    # start, and a client of a token cluster needs its token. One token for the session, as a user's
    # ~/.ray/auth_token would be, seen by every node and `tmcl` command the tests start; the mode is named
    # too, so that a Ray whose default is still "disabled" runs the same way. The tests of a missing or wrong
    # token (test_job_submit) set their own.
    os.environ.setdefault("RAY_AUTH_MODE", "token")
    os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(32))
    # the reference returns' cache (workers/runtime/references.py) of this session's runs, and of the `tmcl`
    # processes and Ray workers they start, in a folder of its own rather than the user's ~/.cache
    os.environ.setdefault("TMCL_CACHE_DIR", tempfile.mkdtemp(prefix="tmcl-test-cache-"))
    # no test asks an EC2 instance metadata service off this machine (boto3 and workers.infra.tracking.aws_region
    # both honour this); the test of the region from the metadata serves its own on 127.0.0.1
    os.environ.setdefault("AWS_EC2_METADATA_DISABLED", "true")


RUNTIME_COMMANDS = ("train", "sweep", "resume")


def runtime_process(argv) -> str | None:
    """What a process started with ``argv`` is, when it is a part of the runtime (a Ray node, an MLflow
    server, a `tmcl` run); None for anything else."""
    args = [str(a) for a in ([argv] if isinstance(argv, str | os.PathLike) else argv)]
    names = [Path(a).name for a in args]
    if "tmcl_cli" in args or (names and names[0] == "tmcl"):
        sub = next((a for a in args[args.index("tmcl_cli") + 1 if "tmcl_cli" in args else 1:]
                    if not a.startswith("-")), "")
        listing = any(a in ("-h", "--help", "--list") for a in args)  # prints and exits
        return f"`tmcl {sub}`" if sub in RUNTIME_COMMANDS and not listing else None
    for i, name in enumerate(names[:3]):
        if name == "ray" and "start" in args[i + 1:i + 2]:
            return "a Ray node (`ray start`)"
        if name in ("raylet", "gcs_server"):
            return f"a Ray node ({name}: ray.init)"
        if name == "mlflow" and "server" in args[i + 1:i + 2]:
            return "an MLflow server"
    return None


_UNMARKED: list[str] = []  # the unmarked test now running, which the guard below watches (none: it watches none)


class _GuardedPopen(subprocess.Popen):
    """``subprocess.Popen`` while an unmarked test runs: it fails the test that starts a part of the runtime.
    One class for the session, whose check reads ``_UNMARKED``: a library that subclasses ``Popen`` as it is
    first imported (Ray's ``ConsolePopen``) may do so during an unmarked test and keep this class as its base,
    and then its later processes, under tests marked runtime, must not be refused in that test's name."""

    def __init__(self, args, *a, **k):
        what = runtime_process(args)
        if what is not None and _UNMARKED:
            pytest.fail(f"{_UNMARKED[0]} starts {what}: mark it runtime (@pytest.mark.runtime, or pytestmark in its "
                        "file), so that `make test-fast` leaves it out", pytrace=False)
        super().__init__(args, *a, **k)


@pytest.fixture(autouse=True)
def _runtime_marked(request, monkeypatch):
    """A test that starts a part of the runtime (``runtime_process``) must carry the ``runtime`` marker, so
    that `make test-fast` (``-m 'not runtime'``) leaves it out: an unmarked one fails when it starts it."""
    if request.node.get_closest_marker("runtime") is not None:
        yield
        return
    if "ray_cluster" in request.fixturenames:
        pytest.fail(f"{request.node.nodeid} joins the session's Ray cluster: mark it runtime", pytrace=False)
    monkeypatch.setattr(subprocess, "Popen", _GuardedPopen)
    _UNMARKED[:] = [request.node.nodeid]
    try:
        yield
    finally:
        _UNMARKED.clear()


@pytest.fixture(scope="session")
def ray_cluster():
    """``ray start --head`` on 127.0.0.1 for the session, as a user runs a cluster: ``{"RAY_ADDRESS": ...}``
    for the `tmcl` commands that join it. A command that starts a cluster of its own (the default) spends
    ~9 s of 2 cores on Ray's start and stop; one that joins this one ~1 s, which over the fault tests' dozens
    of runs is minutes. The tests of a command's own cluster (its start, SIGTERM, a leftover cluster) do not
    use it. Stopped by PID, never with `ray stop` (which would stop every cluster on the machine)."""
    tmp = Path(tempfile.mkdtemp(prefix="tmclt-", dir="/tmp"))  # short: Ray's socket paths have a limit
    (ports,) = node_ports(("--port", "--ray-client-server-port"))
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    try:
        # no GPUs on any machine (Ray would count a GPU machine's): the tests of a cluster without them
        ray_start(["--head", "--node-ip-address", "127.0.0.1", *flags(ports), "--num-gpus", "0", "--include-dashboard=false",
                   "--disable-usage-stats", f"--temp-dir={tmp}"], env)
        # no node ever joins it: a refusal is immediate, not after the wait for joining nodes a command
        # on a joined cluster makes by default (workers/infra/resources.py, ready_cluster)
        yield {"RAY_ADDRESS": f"127.0.0.1:{ports['--port']}", "TMCL_RESOURCE_WAIT_S": "0"}
    finally:
        kill_all(with_marker(str(tmp)))  # every process of this cluster names its temp dir
        shutil.rmtree(tmp, ignore_errors=True)
