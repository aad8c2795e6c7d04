"""Ray behind one door: the only module of the platform that imports Ray (its core, Tune, the autoscaler's
SDK, the job and state clients, and the three private functions the platform relies on), so that a Ray
upgrade touches this file alone. An import-linter contract (pyproject.toml) keeps it so.

Callers import it where they used to import Ray, inside the function that needs it
(``from workers.infra import ray_api as ray``), because importing Ray takes seconds and most commands
(``tmcl config``, ``tmcl report``, a refused argument) never need it. Where the platform depends on one of
Ray's private functions, the function here says what it stands in for, which Ray it was checked against
(``RAY_CHECKED``), and the test that fails when an upgrade changes it.
"""

from __future__ import annotations

from typing import Any

import ray
from ray import tune
from ray.exceptions import ActorUnavailableError, GetTimeoutError, RayActorError, RayError
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy, PlacementGroupSchedulingStrategy

RAY_CHECKED = "2.61.0"  # the Ray the private functions below were read against (docker/constraints.txt pins it)
__version__ = ray.__version__

# the core: a cluster, tasks and actors, objects
init, shutdown, is_initialized = ray.init, ray.shutdown, ray.is_initialized
remote, get, wait, put, kill = ray.remote, ray.get, ray.wait, ray.put, ray.kill
nodes, cluster_resources, get_gpu_ids, get_runtime_context = (ray.nodes, ray.cluster_resources, ray.get_gpu_ids,
                                                             ray.get_runtime_context)
current_placement_group = ray.util.get_current_placement_group

# Tune: a sweep's trials, their resources, reports and checkpoints
Tuner, TuneConfig, RunConfig, FailureConfig, CheckpointConfig = (tune.Tuner, tune.TuneConfig, tune.RunConfig,
                                                                 tune.FailureConfig, tune.CheckpointConfig)
Checkpoint, Callback, PlacementGroupFactory = tune.Checkpoint, tune.Callback, tune.PlacementGroupFactory
grid_search, with_parameters, with_resources = tune.grid_search, tune.with_parameters, tune.with_resources
report, get_checkpoint, get_context = tune.report, tune.get_checkpoint, tune.get_context

# the names this module hands on as Ray's, besides the assignments above and the functions below
__all__ = ["ActorUnavailableError", "GetTimeoutError", "RayActorError", "RayError", "NodeAffinitySchedulingStrategy",
           "PlacementGroupSchedulingStrategy"]


def request_resources(bundles: list[dict[str, float]]) -> None:
    """Ask the autoscaler for nodes that fit ``bundles`` (an empty list withdraws the request)."""
    from ray.autoscaler.sdk import request_resources as request

    request(bundles=bundles)


def jobs_and_alive_nodes(address: str) -> tuple[list, list]:
    """The jobs submitted to the cluster whose dashboard is at ``address``, and its alive nodes (Ray's
    ``JobDetails`` and ``NodeState`` records)."""
    from ray.job_submission import JobSubmissionClient
    from ray.util.state import list_nodes

    jobs = JobSubmissionClient(address).list_jobs()
    alive = list_nodes(address=address, filters=[("state", "=", "ALIVE")], raise_on_missing_output=False)
    return jobs, alive


# Ray's private functions. Each stands in for what `ray job submit`, the autoscaler or `ray up` do
# themselves, where Ray offers no public way to ask; tests/test_ray_api.py runs each one on real input.

def zip_package(module: str, excludes: list[str], out: str) -> None:
    """Zip the package directory ``module`` as ``ray job submit`` uploads a ``py_modules`` entry: with the
    runtime env's ``excludes``, the ``.gitignore`` files honoured, the package's own directory at the top.
    Private: ``ray._private.runtime_env.packaging._zip_files``."""
    from ray._private.runtime_env.packaging import _zip_files

    _zip_files(module, excludes, out, include_gitignore=True, include_parent_dir=True)


def utilization_score(node_resources: dict, resources: list[dict], node_availability_summary: Any) -> tuple | None:
    """Ray's own score of launching a node with ``node_resources`` for the demand ``resources`` (None: it
    does not fit), the default the autoscaler uses when ``RAY_AUTOSCALER_UTILIZATION_SCORER`` is unset.
    Private: ``ray.autoscaler._private.resource_demand_scheduler._resource_based_utilization_scorer``."""
    from ray.autoscaler._private.resource_demand_scheduler import _resource_based_utilization_scorer

    return _resource_based_utilization_scorer(node_resources, resources,
                                              node_availability_summary=node_availability_summary)


def validate_cluster_config(cfg: dict) -> None:
    """Ray's cluster-launcher schema on ``cfg`` with Ray's defaults filled in, as ``ray up`` checks it
    (raises ``jsonschema.ValidationError``, or ValueError/KeyError/RuntimeError from the defaults).
    Private: ``ray.autoscaler._private.util.fillout_defaults`` and ``validate_config``."""
    from ray.autoscaler._private.util import fillout_defaults, validate_config

    validate_config(fillout_defaults(dict(cfg)))
