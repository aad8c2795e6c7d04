"""Session-wide test settings, and the Ray cluster that the fault tests' runs join."""

import os
import secrets
import shutil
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
    # the reference returns' cache (workers/references.py) of this session's runs, and of the `tmcl`
    # processes and Ray workers they start, in a folder of its own rather than the user's ~/.cache
    os.environ.setdefault("TMCL_CACHE_DIR", tempfile.mkdtemp(prefix="tmcl-test-cache-"))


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
        # on a joined cluster makes by default (workers/resources.py, ready_cluster)
        yield {"RAY_ADDRESS": f"127.0.0.1:{ports['--port']}", "TMCL_RESOURCE_WAIT_S": "0"}
    finally:
        kill_all(with_marker(str(tmp)))  # every process of this cluster names its temp dir
        shutil.rmtree(tmp, ignore_errors=True)
