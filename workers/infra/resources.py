"""What one experiment asks Ray for: CPUs and GPU shares per actor, and the torch threads they run.

``plan(run, cluster, trial=...)`` is plain arithmetic on the ``run`` section and the cluster's
resources, so it is tested without a cluster; ``cluster_info()`` reads those resources from the
running Ray cluster. Rules:

- **GPUs** (``run.learner_gpus``, ``run.worker_gpus``; None = derived). Derived: one GPU per experiment,
  shared equally by the learner and the workers (collection and fitting never overlap), where the
  cluster has GPUs and ``run.device`` is not ``cpu``; else none. Explicit shares are kept whatever the
  device (a CPU run may reserve GPUs, as the tests do with logical ones).
- **CPUs** (``run.learner_cpus``, ``run.worker_cpus``; None = derived). ``tmcl train`` has the cluster to
  itself: its largest node's CPUs split equally over the actors (whole CPUs above one). A sweep trial
  takes one CPU per actor (its learner 0.9, beside the trial's own 0.1), so trials pack side by side;
  with ``--max-concurrent N`` where that would not fit N trials, each trial gets 1/N of the cluster.
- **Threads** (``run.torch_threads`` overrides): collection and fitting alternate, so the learner runs
  on all the CPUs reserved for its experiment, and each worker on an equal share of them; a job of fewer
  chunks than workers plans each chunk on the idle workers' share too, where the experiment's actors
  share one node (``workers.runtime.pool.chunk_threads``).
- **Refusals**: GPUs asked of a cluster that has none (``run.device=cuda``, or explicit shares), more
  of anything than its largest node has, or a trial whose placement group (packed on one node) no node
  holds, raise :class:`ResourceError` before anything is scheduled: Ray would otherwise wait forever.
- **Waiting** (``ready_cluster``): a command that joins a cluster (``RAY_ADDRESS``) may find it still
  empty (a fresh ``ray up``: GPU workers booting, a head with no CPU for trials). It asks the autoscaler
  for what it needs and waits, up to ``--wait-for-resources`` seconds (``TMCL_RESOURCE_WAIT_S``; default
  900 on a joined cluster, 0 on the command's own local cluster, which nothing joins), until the plan
  holds; then plans on the cluster as it is.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, field

from tmcl.config import RunConfig
from workers.errors import ResourceError

TRIAL_CPUS = 0.1  # a Tune trial's own process: it only orchestrates its actors
WAIT_ENV = "TMCL_RESOURCE_WAIT_S"
JOINED_WAIT_S = 900.0  # a cloud GPU node boots and pulls a multi-GB image in minutes
POLL_S, SAY_EVERY_S = 2.0, 30.0




@dataclass(frozen=True)
class Cluster:
    """The resources of a Ray cluster: totals, and those of its largest node."""

    cpus: float
    gpus: float
    node_cpus: float
    node_gpus: float
    nodes: int = 1
    per_node: tuple[tuple[float, float], ...] = field(default=())  # each alive node's (CPUs, GPUs)


@dataclass(frozen=True)
class Resources:
    learner_cpus: float
    worker_cpus: float
    learner_gpus: float
    worker_gpus: float
    learner_threads: int
    worker_threads: int
    driver_cpus: float = 0.0  # reserved for the experiment's own process (a Tune trial), else 0

    def bundles(self, num_workers: int) -> list[dict[str, float]]:
        """A Tune trial's placement group: the trial itself, its learner, its rollout workers."""

        def bundle(cpus: float, gpus: float) -> dict[str, float]:
            return {"CPU": cpus, **({"GPU": gpus} if gpus else {})}

        return [{"CPU": self.driver_cpus}, bundle(self.learner_cpus, self.learner_gpus)] + [
            bundle(self.worker_cpus, self.worker_gpus) for _ in range(num_workers)
        ]


def _share(total: float, parts: int) -> float:
    """``total`` split in ``parts``: a whole number where each gets at least one, else a fraction (Ray
    takes fractions below 1 only, to 4 decimals), rounded down so that the parts fit in ``total``."""
    share = total / parts
    return float(math.floor(share)) if share >= 1 else math.floor(share * 10_000) / 10_000


def plan(run: RunConfig, cluster: Cluster, trial: bool = False, concurrent: int = 0) -> Resources:
    """The resources of one experiment with this ``run`` section on this cluster (see the module doc).
    ``concurrent``: a sweep's ``--max-concurrent``; where one CPU per actor would not let that many
    trials run at once, derived CPUs are the cluster's split over them."""
    n = run.num_workers
    derived_gpu = 0.0 if run.device == "cpu" or not cluster.gpus else _share(1.0, n + 1)
    if run.device == "cuda" and not cluster.gpus:
        raise ResourceError(
            "run.device=cuda, but this Ray cluster has no GPUs: run on a cluster with GPU nodes "
            "(RAY_ADDRESS), or set run.device=auto (GPUs where there are any) or cpu"
        )
    learner_gpus = run.learner_gpus if run.learner_gpus is not None else derived_gpu
    worker_gpus = run.worker_gpus if run.worker_gpus is not None else derived_gpu
    if trial:
        driver, derived_learner, derived_worker = TRIAL_CPUS, 1.0 - TRIAL_CPUS, 1.0
        budget = cluster.cpus / concurrent if concurrent else math.inf
        if budget < n + 1:
            derived_learner = derived_worker = _share(budget - TRIAL_CPUS, n + 1)
            if derived_worker < 0.01:
                raise ResourceError(f"--max-concurrent {concurrent}: the cluster's {cluster.cpus:g} CPUs cannot hold "
                                    f"{concurrent} trials of {n + 1} actors each: lower it")
    else:
        each = _share(min(cluster.node_cpus, cluster.cpus), n + 1)
        driver, derived_learner, derived_worker = 0.0, each, each
    learner_cpus = run.learner_cpus if run.learner_cpus is not None else derived_learner
    worker_cpus = run.worker_cpus if run.worker_cpus is not None else derived_worker

    for what, need, have in (
        ("learner_gpus", learner_gpus, cluster.node_gpus),
        ("worker_gpus", worker_gpus, cluster.node_gpus),
        ("learner_cpus", learner_cpus, cluster.node_cpus),
        ("worker_cpus", worker_cpus, cluster.node_cpus),
    ):
        if need > have + 1e-9:
            unit = "GPUs" if what.endswith("gpus") else "CPUs"
            raise ResourceError(
                f"run.{what}={need:g}, but the cluster's largest node has {have:g} {unit}"
                + (" (this cluster has no GPUs)" if unit == "GPUs" and not cluster.gpus else "")
                + f": lower run.{what}, or run on a cluster with more {unit}"
            )
    for unit, need, have in (
        ("GPUs", learner_gpus + n * worker_gpus, cluster.gpus),
        ("CPUs", driver + learner_cpus + n * worker_cpus, cluster.cpus),
    ):
        if need > have + 1e-6:
            kind = unit[:3].lower()
            raise ResourceError(
                f"the learner and {n} rollout workers need {need:g} {unit} in all (run.learner_{kind}s + "
                f"run.num_workers x run.worker_{kind}s), but the cluster has {have:g}: lower them"
            )
    resources = _with_threads(driver=driver, learner_cpus=learner_cpus, worker_cpus=worker_cpus,
                              learner_gpus=learner_gpus, worker_gpus=worker_gpus, n=n, node_cpus=cluster.node_cpus)
    if trial and cluster.per_node and not packs(resources.bundles(n), cluster.per_node):
        cpus, gpus = pack_size(resources.bundles(n))
        raise ResourceError(
            f"a trial packs its learner and {n} rollout workers on one node, {cpus:g} CPUs"
            + (f" and {gpus:g} GPUs" if gpus else "") + ", but no node of this cluster has that much (largest: "
            f"{cluster.node_cpus:g} CPUs, {cluster.node_gpus:g} GPUs): lower run.num_workers or run.*_cpus, "
            "or add larger nodes"
        )
    return resources


def pack_size(bundles: list[dict[str, float]]) -> tuple[float, float]:
    """The CPUs and GPUs of a placement group packed on one node (Tune's STRICT_PACK)."""
    return sum(b.get("CPU", 0.0) for b in bundles), sum(b.get("GPU", 0.0) for b in bundles)


def packs(bundles: list[dict[str, float]], per_node: tuple[tuple[float, float], ...]) -> int:
    """How many such placement groups, each packed on one node, the nodes hold at once (a bound: it counts
    each node's totals, not what other work holds of them)."""
    cpus, gpus = pack_size(bundles)
    total = 0
    for node_cpus, node_gpus in per_node:
        fit = [math.floor(have / need + 1e-6) for have, need in ((node_cpus, cpus), (node_gpus, gpus)) if need > 0]
        total += min(fit) if fit else 1
    return total


def env_seconds(name: str, default: float, low: float, high: float) -> float:
    """Seconds from the environment variable ``name`` (``default`` where it is unset), read when used;
    a value that is not a number in [low, high] is refused (ConfigError) naming the variable."""
    raw = os.environ.get(name)
    if raw is None or not raw.strip():
        return float(default)
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (low <= value <= high):
        from tmcl.config import ConfigError

        raise ConfigError(f"{name}={raw[:40]!r}: give seconds between {low:g} and {high:g}, or unset it "
                          f"({default:g} s)")
    return value


def wait_seconds(given: float | None = None) -> float:
    """How long a command waits for the cluster to hold what it needs: ``given`` (``--wait-for-resources``),
    else ``TMCL_RESOURCE_WAIT_S``, else 900 s on a joined cluster (``RAY_ADDRESS``) and 0 on its own."""
    if given is None:
        return env_seconds(WAIT_ENV, JOINED_WAIT_S if os.environ.get("RAY_ADDRESS") else 0.0, 0, 7 * 86400)
    if not (0 <= given <= 7 * 86400):
        from tmcl.config import ConfigError

        raise ConfigError(f"--wait-for-resources {given:g}: give seconds between 0 and 604800 (a week)")
    return float(given)


def ready_cluster(run: RunConfig, trial: bool = False, concurrent: int = 0, trials: int = 1,
                  seconds: float = 0.0, say=None) -> Cluster:
    """The running cluster once it holds this experiment (``trial``: a sweep's trials, ``concurrent`` of
    them at once where given, else one; of ``trials`` in all), waiting up to ``seconds`` for nodes to
    join: the autoscaler is asked for them (``request_resources``, a hint that clusters without one
    ignore), and the wait is reported every 30 s. On a timeout, a plan that still fails is refused with
    its ResourceError; a sweep that has room for some but not all of its concurrent trials goes on, the
    rest queued as Tune does."""
    want = max(1, min(concurrent or 1, trials))
    deadline = time.monotonic() + seconds
    asked, said = False, -math.inf
    say = say or (lambda line: print(line, file=sys.stderr, flush=True))
    try:
        while True:
            cluster = cluster_info()
            try:
                resources = plan(run, cluster, trial=trial, concurrent=concurrent)
                if not trial and min(cluster.node_cpus, cluster.cpus) < 1:
                    raise ResourceError("no node of this cluster has a CPU for the learner (a head started with "
                                        "CPU 0 runs no experiment): add worker nodes")
                room = packs(resources.bundles(run.num_workers), cluster.per_node) if trial else want
                if room >= want:
                    return cluster
                short = f"room for {room} of the {want} trials asked to run at once"
                if time.monotonic() >= deadline:
                    if seconds:  # a cluster nothing joins: Tune queues the others, as ever
                        say(f"[tmcl] after {seconds:g} s the cluster has {short}: the others wait for room")
                    return cluster
            except ResourceError as e:
                if time.monotonic() >= deadline:
                    if seconds:
                        raise ResourceError(
                            f"{e} (after waiting {seconds:g} s for nodes to join: see `ray status`; wait longer "
                            f"with --wait-for-resources SECONDS or {WAIT_ENV})") from None
                    raise
                short = shortfall(cluster, e)
            if not asked:
                _request(run, trial, want)
                asked = True
            now = time.monotonic()
            if now - said >= SAY_EVERY_S:
                say(f"[tmcl] waiting for the cluster ({cluster.nodes} nodes, {cluster.cpus:g} CPUs, "
                    f"{cluster.gpus:g} GPUs: {short}); {deadline - now:.0f} s left")
                said = now
            time.sleep(min(POLL_S, max(0.0, deadline - now)))
    finally:
        if asked:  # the trials' own placement groups carry the demand from here
            _request(None, trial, 0)


def shortfall(cluster: Cluster, refusal: ResourceError) -> str:
    """What a plan refused on ``cluster`` lacks, in a few words (for the wait's progress lines)."""
    if not cluster.cpus:
        return "no node with CPUs for trials has joined (a head with CPU 0 runs none)"
    return str(refusal).split(": ")[0]


def _request(run: RunConfig | None, trial: bool, count: int) -> None:
    """Ask the autoscaler for ``count`` experiments' worth of nodes, each packed on one node (one CPU per
    actor and, where the run wants GPUs, one GPU); ``count=0`` withdraws the request."""
    try:
        from workers.infra.ray_api import request_resources
    except ImportError:
        return
    if run is None or not count:
        request_resources(bundles=[])
        return
    gpus = run.device == "cuda" or bool(run.learner_gpus) or bool(run.worker_gpus)
    bundle = {"CPU": float(run.num_workers + 1), **({"GPU": 1.0} if gpus else {})}
    request_resources(bundles=[bundle] * count)


def from_bundles(bundles: list[dict[str, float]], node_cpus: float) -> Resources:
    """The resources of a Tune trial from its placement group's bundles (as ``Resources.bundles`` laid
    them out), so a trial always runs with what it actually holds."""
    driver, learner, *workers = bundles
    worker = workers[0] if workers else {}
    return _with_threads(
        driver=driver.get("CPU", 0.0), learner_cpus=learner.get("CPU", 0.0), worker_cpus=worker.get("CPU", 0.0),
        learner_gpus=learner.get("GPU", 0.0), worker_gpus=worker.get("GPU", 0.0), n=len(workers), node_cpus=node_cpus,
    )


def _with_threads(driver, learner_cpus, worker_cpus, learner_gpus, worker_gpus, n, node_cpus) -> Resources:
    # each fractional share was rounded down to 1e-4 (_share): 2 cores over a learner and 2 workers are
    # 3 x 0.6666 = 1.9998 CPUs, which are the 2 cores
    slack = (n + 2) * 1e-4
    reserved = driver + learner_cpus + n * worker_cpus
    cap = max(1, int(node_cpus))
    return Resources(
        learner_cpus=float(learner_cpus),
        worker_cpus=float(worker_cpus),
        learner_gpus=float(learner_gpus),
        worker_gpus=float(worker_gpus),
        learner_threads=min(cap, max(1, math.floor(reserved + slack))),
        worker_threads=min(cap, max(1, math.floor(reserved / max(n, 1) + slack))),
        driver_cpus=float(driver),
    )


def cluster_info() -> Cluster:
    """The running Ray cluster's resources (``ray.init`` first)."""
    from workers.infra import ray_api as ray

    total = ray.cluster_resources()
    nodes = [nd.get("Resources", {}) for nd in ray.nodes() if nd.get("Alive")]
    return Cluster(
        cpus=float(total.get("CPU", 0.0)),
        gpus=float(total.get("GPU", 0.0)),
        node_cpus=max((float(r.get("CPU", 0.0)) for r in nodes), default=0.0),
        node_gpus=max((float(r.get("GPU", 0.0)) for r in nodes), default=0.0),
        nodes=len(nodes),
        per_node=tuple((float(r.get("CPU", 0.0)), float(r.get("GPU", 0.0))) for r in nodes),
    )


def given_gpu() -> bool | None:
    """Whether Ray gave this process a GPU share; None outside Ray."""
    try:
        from workers.infra import ray_api as ray
    except ImportError:
        return None
    return bool(ray.get_gpu_ids()) if ray.is_initialized() else None


@dataclass(frozen=True)
class DeviceInfo:
    """What an actor reports of where it computes (its health check's answer, across Ray): its device and
    its name (the GPU's, or the CPU's model and vector capability: timings differ by machine), torch threads,
    the GPU ids Ray gave it, its process and its Ray node (None outside Ray)."""

    device: str
    device_name: str
    threads: int
    gpu_ids: tuple[str, ...] = ()
    pid: int = 0
    node_id: str | None = None

    def describe(self) -> str:
        """The run's ``device.*`` tags: ``cpu (AMD EPYC, AVX2), 1 threads, GPU ids 0``."""
        gpus = f", GPU ids {','.join(self.gpu_ids)}" if self.gpu_ids else ""
        return f"{self.device} ({self.device_name}), {self.threads} threads{gpus}"


def device_info(device, threads: int) -> DeviceInfo:
    """Where an actor on ``device`` with ``threads`` torch threads computes (``DeviceInfo``)."""
    import os

    import torch

    from tmcl.experiment import cpu_name

    name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
    gpu_ids, node_id = [], None
    try:
        from workers.infra import ray_api as ray

        if ray.is_initialized():
            gpu_ids, node_id = [str(g) for g in ray.get_gpu_ids()], ray.get_runtime_context().get_node_id()
    except ImportError:
        pass
    return DeviceInfo(device=str(device), device_name=name, threads=threads, gpu_ids=tuple(gpu_ids), pid=os.getpid(),
                      node_id=node_id)
