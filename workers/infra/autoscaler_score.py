"""Which node type Ray's autoscaler launches for a demand: spot first, on-demand as the fallback.

docker/cluster.yaml declares two GPU worker types that fit the same trial, ``gpu-spot`` (spot) and
``gpu-ondemand``. Ray's own scorer (``ray.autoscaler._private.resource_demand_scheduler``) ranks the types
that fit by how well the demand fills them, and breaks a tie by the type's name; it ignores which types
failed to launch lately. The head's autoscaler loads this scorer instead (``ray start --head`` with
``RAY_AUTOSCALER_UTILIZATION_SCORER=workers.infra.autoscaler_score.prefer_spot``, in the cluster file's
``head_start_ray_commands``). It keeps Ray's ranking and adds two keys to it:

- a type Ray's availability tracker saw fail to launch lately (no spot capacity in the zone, a quota
  reached: Ray forgets it after ``AUTOSCALER_NODE_AVAILABILITY_MAX_STALENESS_S``, 30 minutes) comes after
  every type that did not, whatever its fit;
- among types that fit equally, a spot type (its name ends in ``-spot``) comes first.

So the sweep's nodes are spot up to ``gpu-spot``'s ``max_workers``, on-demand beyond that, and on-demand
while spot cannot be had. Ray calls it as ``scorer(node_resources, resources, node_type,
node_availability_summary=...)``; a larger tuple wins, ``None`` means the type does not fit.
"""

from __future__ import annotations

from typing import Any

SPOT_SUFFIX = "-spot"


def is_spot(node_type: str) -> bool:
    return node_type.endswith(SPOT_SUFFIX)


def available(node_type: str, node_availability_summary: Any) -> bool:
    """False where Ray's tracker holds a recent failed launch of this type (its summary keeps only recent
    records)."""
    records = getattr(node_availability_summary, "node_availabilities", None) or {}
    record = records.get(node_type)
    return record is None or bool(record.is_available)


def prefer_spot(node_resources: dict, resources: list[dict], node_type: str, *,
                node_availability_summary: Any) -> tuple | None:
    from workers.infra import ray_api

    score = ray_api.utilization_score(node_resources, resources, node_availability_summary)
    if score is None:
        return None
    gpu_ok, *fit = score
    return (gpu_ok, available(node_type, node_availability_summary), *fit, is_spot(node_type))
