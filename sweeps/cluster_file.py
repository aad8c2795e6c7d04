"""Check a cluster-launcher file before ``ray up``: what is left to edit, Ray's own schema, what a fresh
cluster of it can run. From the repository root:

    python -m sweeps.cluster_file docker/cluster.yaml [--sweep paper --env halfcheetah --preset paper
                                                       --max-concurrent 2 --set KEY=VALUE ...]

It prints, for the sweep, what the cluster holds at submission (the head alone, before any worker has
joined: the sweep waits, ``--wait-for-resources``) and once the autoscaler has added the nodes the sweep
asks for (``--max-concurrent`` trials, one node each where a node holds one; spot types first, as the
head's scorer ``workers.infra.autoscaler_score.prefer_spot`` picks them): the trials at once and what each
holds. Exit 2, one line per problem, where the file cannot work or costs while idle: values still
``REPLACE_ME``, a schema error, an outdated machine image (``latest_dlami``), GPU workers kept up
(``min_workers`` above 0: they bill while idle), a spot type not named ``*-spot`` or spot and on-demand
GPU types without the head's scorer, workers without an instance profile (they could not write the
bucket), or a sweep no node of it could hold.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from tmcl.config import ConfigError
from workers.infra import resources as res

PLACEHOLDER = "REPLACE_ME"


@dataclass(frozen=True)
class NodeType:
    name: str
    cpus: float
    gpus: float
    min_workers: int
    max_workers: int
    spot: bool = False


@dataclass
class Report:
    problems: list[str]
    lines: list[str]


def placeholders(value: Any, where: str = "") -> list[str]:
    """The places in ``value`` (a loaded YAML tree) whose strings still hold ``REPLACE_ME``."""
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in placeholders(v, f"{where}.{k}" if where else str(k))]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in placeholders(v, f"{where}[{i}]")]
    return [where] if isinstance(value, str) and PLACEHOLDER in value else []


def node_types(cfg: dict[str, Any]) -> tuple[NodeType, list[NodeType]]:
    """The head's node type and the workers' node types, with their declared resources."""
    types = cfg.get("available_node_types") or {}
    head_name = cfg.get("head_node_type")

    def node(name: str) -> NodeType:
        t = types[name]
        r = t.get("resources") or {}
        market = ((t.get("node_config") or {}).get("InstanceMarketOptions") or {}).get("MarketType", "")
        return NodeType(name, float(r.get("CPU", 0)), float(r.get("GPU", 0)), int(t.get("min_workers", 0)),
                        int(t.get("max_workers", 0)), str(market).lower() == "spot")

    return node(head_name), [node(n) for n in types if n != head_name]


def cluster_of(nodes: list[NodeType]) -> res.Cluster:
    """The resources a cluster of these nodes reports (``workers.infra.resources.cluster_info``)."""
    return res.Cluster(cpus=sum(n.cpus for n in nodes), gpus=sum(n.gpus for n in nodes),
                       node_cpus=max((n.cpus for n in nodes), default=0.0),
                       node_gpus=max((n.gpus for n in nodes), default=0.0), nodes=len(nodes),
                       per_node=tuple((n.cpus, n.gpus) for n in nodes))


def check(path: str | Path, sweep: str = "paper", envs: list[str] | None = None, preset: str = "paper",
          max_concurrent: int = 0, overrides: list[str] | None = None) -> Report:
    """Everything above, as problems (each one line naming what to change) and the plan's lines."""
    path = Path(path)
    try:
        cfg = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        return Report([f"{path}: cannot be read as YAML ({str(e).splitlines()[0]})"], [])
    if not isinstance(cfg, dict):
        return Report([f"{path}: not a cluster-launcher file (no mapping at the top)"], [])
    problems = [f"{path}: {where} is still {PLACEHOLDER}: edit it (see its EDIT comment)"
                for where in placeholders(cfg)]
    problems += _schema(cfg, path)
    if problems and any("schema" in p for p in problems):
        return Report(problems, [])
    head, workers = node_types(cfg)
    for name, t in cfg["available_node_types"].items():
        image = str((t.get("node_config") or {}).get("ImageId", "")).lower()
        if cfg.get("provider", {}).get("type") == "aws" and image in ("", "latest_dlami"):
            problems.append(f"{path}: available_node_types.{name}.node_config.ImageId is {image or 'unset'}: in "
                            "this Ray version that is an old Ubuntu 18.04 / CUDA 11 image; set a current AMI ID")
    problems += _costs(cfg, path, workers)
    problems += _versions_and_region(cfg, path)
    for w in workers:
        t = cfg["available_node_types"][w.name]
        if cfg.get("provider", {}).get("type") == "aws" and "IamInstanceProfile" not in (t.get("node_config") or {}):
            problems.append(f"{path}: available_node_types.{w.name}.node_config has no IamInstanceProfile: its trials "
                            "could not write an s3:// --storage-path (only the head gets Ray's default role)")
    lines, plan_problems = _plan(head, workers, sweep, envs or ["halfcheetah"], preset, max_concurrent,
                                 list(overrides or []), int(cfg.get("max_workers", 2)))
    return Report(problems + [f"{path}: {p}" for p in plan_problems], lines)


ROOT = Path(__file__).resolve().parents[1]


def image_ray_version() -> str | None:
    """The Ray the cluster's image installs (docker/Dockerfile's RAY_VERSION)."""
    import re

    found = re.search(r"^ARG RAY_VERSION=(\S+)", (ROOT / "docker" / "Dockerfile").read_text(), re.M)
    return found.group(1) if found else None


def _versions_and_region(cfg: dict[str, Any], path: Path) -> list[str]:
    """The client's Ray is the image's (Ray's client and cluster must match), and the registry the nodes
    log in to and pull from is of the provider's region (the region is written once, in provider.region)."""
    import re

    from workers.infra import ray_api as ray

    problems = []
    image = image_ray_version()
    if image and ray.__version__ != image:
        problems.append(f"{path}: this client has Ray {ray.__version__}, the cluster's image {image}: install the "
                        "client with `make setup` (docker/constraints.txt pins the image's versions)")
    region = str((cfg.get("provider") or {}).get("region", ""))
    docker = cfg.get("docker") or {}
    texts = [str(docker.get(k, "")) for k in ("image", "head_image", "worker_image")]
    texts += [str(c) for c in cfg.get("initialization_commands") or []]
    for text in texts:
        for host_region in re.findall(r"\.dkr\.ecr\.([a-z0-9-]+)\.amazonaws\.com", text):
            if region and host_region != region:
                problems.append(f"{path}: the registry {host_region} is not provider.region {region}: use the "
                                "registry of the cluster's region (or move the cluster)")
                return problems
    for text in cfg.get("initialization_commands") or []:
        if re.search(r"--region\s+[a-z]{2}-[a-z]+-\d", str(text)):
            problems.append(f"{path}: initialization_commands name a region: read the node's own from the instance "
                            "metadata (as the committed file does), so that provider.region is the only one")
    return problems


def _schema(cfg: dict[str, Any], path: Path) -> list[str]:
    """Ray's own cluster-launcher schema, on the file with Ray's defaults filled in (as ``ray up`` does)."""
    import jsonschema

    from workers.infra import ray_api

    try:
        ray_api.validate_cluster_config(cfg)
    except jsonschema.ValidationError as e:
        where = ".".join(str(p) for p in e.absolute_path) or "the top level"
        return [f"{path}: Ray's cluster schema refuses {where}: {e.message}"]
    except (ValueError, KeyError, RuntimeError) as e:
        return [f"{path}: Ray's cluster schema refuses it: {e}"]
    return []


def _plan(head: NodeType, workers: list[NodeType], sweep: str, envs: list[str], preset: str, max_concurrent: int,
          overrides: list[str], total_workers: int) -> tuple[list[str], list[str]]:
    from sweeps.runner import plan_trials
    from tmcl.config import ExperimentConfig
    from tmcl.sweeps import get

    trials = plan_trials(get(sweep), envs, preset, 1, overrides)
    run = ExperimentConfig.model_validate(trials[0]["cfg"]).run
    cmd = f"tmcl sweep {sweep} --env {','.join(envs)} --preset {preset}" + "".join(f" --set {o}" for o in overrides)
    lines = [f"{cmd}: {len(trials)} trials per seed"]
    try:
        res.plan(run, cluster_of([head]), trial=True, concurrent=max_concurrent)
        lines.append(f"  at submission (the head, node type {head.name}, alone): trials can start on the head")
    except res.ResourceError as e:
        lines.append(f"  at submission (the head, node type {head.name}, alone): the sweep waits for workers "
                     f"(--wait-for-resources), since {res.shortfall(cluster_of([head]), e)}")
    want = max_concurrent or len(trials)
    added, r, e = autoscaled(run, head, workers, want, max_concurrent, total_workers)
    if r is None:
        return lines, [f"once the autoscaler has added every worker it may ({_names(added) or 'none'}), the sweep "
                       f"is refused: {e}"]
    joined = [head, *added]
    cpus, gpus = res.pack_size(r.bundles(run.num_workers))
    at_once = min(res.packs(r.bundles(run.num_workers), cluster_of(joined).per_node), want)
    lines.append(f"  once the autoscaler has added {_names(added)}: {at_once} trials at once, each {cpus:g} CPUs and "
                 f"{gpus:g} GPU on one node (learner {r.learner_cpus:g} CPU + {r.learner_gpus:g} GPU, "
                 f"{run.num_workers} rollout worker(s) {r.worker_cpus:g} CPU + {r.worker_gpus:g} GPU each)")
    if at_once < want and max_concurrent:
        lines.append(f"  --max-concurrent {max_concurrent}: the cluster's workers hold {at_once} at once (max_workers); "
                     "the others wait for room")
    fallback = [w for w in workers if w.gpus and not w.spot and w.max_workers]
    if any(w.spot for w in added) and fallback:
        lines.append(f"  where spot cannot be had: on demand instead, up to "
                     f"{', '.join(f'{w.max_workers} x {w.name}' for w in fallback)}")
    if not gpus:
        lines.append("  (no GPU per trial: add GPU workers, or the trials run on CPUs)")
    return lines, []


def _names(nodes: list[NodeType]) -> str:
    counts: dict[str, int] = {}
    for n in nodes:
        counts[n.name] = counts.get(n.name, 0) + 1
    by_name = {n.name: n for n in nodes}
    return ", ".join(f"{k} x {name} ({by_name[name].cpus:g} CPUs, {by_name[name].gpus:g} GPU"
                     f"{', spot' if by_name[name].spot else ''})" for name, k in counts.items())


def autoscaled(run, head: NodeType, workers: list[NodeType], want: int, max_concurrent: int,
               total_workers: int) -> tuple[list[NodeType], Any, Exception | None]:
    """The workers the autoscaler adds for ``want`` trials at once: one node at a time, spot types first
    (``workers.infra.autoscaler_score.prefer_spot``), each type up to its ``max_workers`` and all up to the
    cluster's ``max_workers``, until the plan holds ``want`` trials. Returns them, the plan on them (None
    where none holds a trial) and the last refusal."""
    order = sorted((w for w in workers if w.max_workers), key=lambda w: not w.spot)
    added: list[NodeType] = []
    best, error = None, None
    while True:
        joined = [head, *added]
        try:
            r = res.plan(run, cluster_of(joined), trial=True, concurrent=max_concurrent)
            best, error = r, None
            if res.packs(r.bundles(run.num_workers), cluster_of(joined).per_node) >= want:
                return added, r, None
        except res.ResourceError as e:
            best, error = None, e
        nxt = next((w for w in order if sum(a.name == w.name for a in added) < w.max_workers), None)
        if nxt is None or len(added) >= total_workers:
            return added, best, error
        added.append(nxt)


def _costs(cfg: dict[str, Any], path: Path, workers: list[NodeType]) -> list[str]:
    """Nothing GPU kept up while idle; spot types named so that the head's scorer puts them first, which
    the head's start command loads where spot and on-demand GPU types are both declared."""
    problems = []
    for w in workers:
        if w.gpus and w.min_workers:
            problems.append(f"{path}: available_node_types.{w.name}.min_workers is {w.min_workers}: those GPU nodes "
                            "bill from `ray up` to `ray down`, idle or not; set 0 (the autoscaler adds them when a "
                            "sweep asks, and a sweep waits for them)")
        if w.spot != w.name.endswith("-spot"):
            problems.append(f"{path}: available_node_types.{w.name}: " + (
                "a spot type (InstanceMarketOptions) whose name does not end in -spot: rename it, so that the "
                "head's autoscaler launches it first" if w.spot else
                "a name ending in -spot without InstanceMarketOptions {MarketType: spot}: add it, or rename"))
    gpu = [w for w in workers if w.gpus]
    if any(w.spot for w in gpu) and any(not w.spot for w in gpu):
        commands = " ".join(str(c) for c in cfg.get("head_start_ray_commands") or [])
        if "RAY_AUTOSCALER_UTILIZATION_SCORER=workers.infra.autoscaler_score.prefer_spot" not in commands:
            problems.append(f"{path}: head_start_ray_commands start the head without "
                            "RAY_AUTOSCALER_UTILIZATION_SCORER=workers.infra.autoscaler_score.prefer_spot: Ray's own "
                            "scorer picks between the spot and the on-demand GPU types by name, never falling back")
    return problems


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sweeps.cluster_file", description=__doc__.split("\n\n")[0])
    p.add_argument("path", help="the cluster-launcher YAML (e.g. docker/cluster.yaml)")
    p.add_argument("--sweep", default="paper")
    p.add_argument("--env", default="halfcheetah", metavar="ENV[,ENV...]")
    p.add_argument("--preset", default="paper")
    p.add_argument("--max-concurrent", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    try:
        report = check(args.path, args.sweep, [e for e in args.env.split(",") if e], args.preset, args.max_concurrent,
                       args.set)
    except ConfigError as e:
        print(f"python -m sweeps.cluster_file: {e}", file=sys.stderr)
        return 2
    for line in report.lines:
        print(line)
    for problem in report.problems:
        print(problem, file=sys.stderr)
    if report.problems:
        print(f"{len(report.problems)} problem(s): fix them before `ray up`", file=sys.stderr)
        return 2
    print(f"{args.path}: ready for `ray up`")
    return 0


if __name__ == "__main__":
    sys.exit(main())
