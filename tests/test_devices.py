"""Device and resource mistakes caught without a GPU (CI has none).

- Fitting and planning run with ``torch.set_default_device("meta")`` in force: a tensor made without an
  explicit device lands on ``meta`` and fails as soon as it meets real data.
- What the learner hands out is CPU tensors that share no memory with the model.
- The resources each actor asks Ray for, planned from a cluster's resources, and checked on a real local
  Ray cluster started with logical GPUs (``ray.init(num_gpus=2)``), computing on the CPU.
- ``run.device=cuda`` on a cluster without GPUs is refused with exit 2 before any MLflow run exists.

Ray and MLflow are imported inside the tests that use them, so that the CUDA tests (``-m cuda``) run on
a GPU machine that has torch and the algorithm's dependencies only.
"""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch

from tmcl import config
from tmcl.experiment import DeviceError, resolve_device
from tmcl.planning.rollout import matmul_precision
from workers.infra import resources as res
from workers.runtime.learner import Learner
from workers.runtime.pool import chunk_threads
from workers.runtime.rollout import RolloutWorker

from runs import tmcl

SMOKE_SETS = ["run.device=cpu"]


def smoke(*sets: str, method: str = "tmcl"):
    return config.resolve("pendulum", method, "smoke", 0, [*SMOKE_SETS, *sets])


@contextlib.contextmanager
def default_device_meta():
    torch.set_default_device("meta")
    try:
        yield
    finally:
        torch.set_default_device(None)


def tensors(tree):
    if isinstance(tree, torch.Tensor):
        yield tree
    elif isinstance(tree, dict):
        for v in tree.values():
            yield from tensors(v)
    elif isinstance(tree, list | tuple):
        for v in tree:
            yield from tensors(v)


@pytest.mark.parametrize(
    "method,sets",
    [
        ("tmcl", []),  # window segments, oracle, CaDM losses, backward model, adaptive selection
        ("tmcl", ["train.segments=random", "plan.selection_context=per_step"]),
        ("mh_pets", []),  # averaged heads in the planner
    ],
)
def test_collect_fit_and_plan_with_meta_as_the_default_device(method, sets):
    cfg = smoke("train.warmup_iterations=0", *sets, method=method).model_dump(mode="json")
    learner = Learner(cfg)
    worker = RolloutWorker(cfg, 0)
    seeds = [11, 12]
    with default_device_meta():
        first = worker.sample(split="train", test_group=None, seeds=seeds, noise_seed=1, random_actions=True,
                              weights_version=-1, weights=None)
        learner.add(first.episodes)
        fit = learner.fit(0)
        weights = learner.get_weights()
        planned = worker.sample(split="test", test_group=0, seeds=seeds, noise_seed=2, random_actions=False,
                                weights_version=0, weights=weights)
        learner.add(planned.episodes)
        fit = learner.fit(1)
        state, model_state = learner.get_state(), learner.model_state()
    assert fit.oracle == (method == "tmcl") and fit.assignment.table.shape[0] == 2  # a typed FitResult
    assert planned.planned_actions == 2 * 20
    handed_out = [weights, state, model_state, [fit.assignment.counts, fit.assignment.table]]
    assert all(t.device.type == "cpu" for t in tensors(handed_out))
    # copies, not views of the model: changing what was handed out leaves the learner as it was
    before = {k: v.clone() for k, v in learner.model.state_dict().items()}
    for t in tensors(handed_out):
        if t.is_floating_point():
            t.add_(1.0)
    assert all(torch.equal(v, learner.model.state_dict()[k]) for k, v in before.items())


def test_a_checkpoint_state_restores_into_a_new_learner_and_fits_the_same():
    cfg = smoke("train.warmup_iterations=0").model_dump(mode="json")
    a, worker = Learner(cfg), RolloutWorker(cfg, 0)
    a.add(worker.sample(split="train", test_group=None, seeds=[5, 6], noise_seed=1, random_actions=True,
                        weights_version=-1, weights=None).episodes)
    a.fit(0)
    b = Learner(cfg)
    b.set_state(a.get_state())
    assert a.fit(1).losses == b.fit(1).losses


def test_device_resolution_without_a_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # as torch sees a CPU-only machine
    assert resolve_device("auto", None).type == "cpu"
    assert resolve_device("auto", True).type == "cpu"  # a (logical) GPU share, but torch sees none
    assert resolve_device("cpu", True).type == "cpu"
    for given in (None, True, False):
        with pytest.raises(DeviceError, match="run.device=cuda"):
            resolve_device("cuda", given)


def test_tf32_only_inside_a_cuda_plan_and_restored():
    flag = torch.backends.cuda.matmul
    assert flag.allow_tf32 is False
    with matmul_precision(torch.device("cpu"), True):
        assert flag.allow_tf32 is False
    with matmul_precision(torch.device("cuda"), False):
        assert flag.allow_tf32 is False
    with matmul_precision(torch.device("cuda"), True):
        assert flag.allow_tf32 is True
    assert flag.allow_tf32 is False


# ----- resources -----------------------------------------------------------------------------------
TWO_CORES = res.Cluster(cpus=2, gpus=0, node_cpus=2, node_gpus=0)
GPU_NODE = res.Cluster(cpus=64, gpus=8, node_cpus=64, node_gpus=8)


def run_section(*sets: str):
    return smoke(*sets).run


def test_resources_on_a_two_core_machine_match_the_cores():
    r = res.plan(run_section("run.device=auto"), TWO_CORES)
    assert (r.learner_cpus, r.worker_cpus, r.learner_gpus, r.worker_gpus) == (1, 1, 0, 0)
    assert (r.learner_threads, r.worker_threads) == (2, 2)  # fitting and collection alternate
    r = res.plan(run_section("run.num_workers=3"), TWO_CORES)
    assert r.worker_cpus == 0.5 and (r.learner_threads, r.worker_threads) == (2, 1)
    # the main job's two workers: three shares of 0.6666 CPU (Ray's 4 decimals) are still the 2 cores, so
    # the learner fits on both (it fitted on one until 2026-12-22)
    r = res.plan(run_section("run.num_workers=2"), TWO_CORES)
    assert r.worker_cpus == r.learner_cpus == 0.6666 and (r.learner_threads, r.worker_threads) == (2, 1)
    r = res.plan(run_section("run.num_workers=6"), res.Cluster(cpus=3, gpus=0, node_cpus=3, node_gpus=0))
    assert (r.learner_threads, r.worker_threads) == (3, 1)
    trial = res.plan(run_section(), TWO_CORES, trial=True)
    assert trial.bundles(1) == [{"CPU": 0.1}, {"CPU": 0.9}, {"CPU": 1.0}]
    assert (trial.learner_threads, trial.worker_threads) == (2, 2)


def test_resources_on_a_gpu_node():
    r = res.plan(run_section("run.device=auto", "run.num_workers=3"), GPU_NODE)
    assert r.learner_gpus == r.worker_gpus == 0.25  # one GPU per experiment
    assert r.learner_cpus == r.worker_cpus == 16 and (r.learner_threads, r.worker_threads) == (64, 21)
    with pytest.raises(res.ResourceError, match="need 10 GPUs in all"):
        res.plan(run_section("run.learner_gpus=1", "run.worker_gpus=1", "run.num_workers=9"), GPU_NODE)
    trial = res.plan(run_section("run.learner_gpus=0.5", "run.worker_gpus=0.25"), GPU_NODE, trial=True)
    assert trial.bundles(1) == [{"CPU": 0.1}, {"CPU": 0.9, "GPU": 0.5}, {"CPU": 1.0, "GPU": 0.25}]
    assert res.from_bundles(trial.bundles(1), 64) == trial
    # device=cpu asks for no GPU unless told to; explicit shares are kept whatever the device
    assert res.plan(run_section("run.device=cpu"), GPU_NODE).learner_gpus == 0
    assert res.plan(run_section("run.device=cpu", "run.worker_gpus=0.5"), GPU_NODE).worker_gpus == 0.5
    r = res.plan(run_section("run.torch_threads=3"), GPU_NODE)
    assert r.learner_threads == 64  # the override is applied in the process (set_threads), not here


@pytest.mark.parametrize("workers", [1, 2, 3, 6, 7, 12])
@pytest.mark.parametrize("cluster", [TWO_CORES, GPU_NODE, res.Cluster(cpus=3, gpus=1, node_cpus=3, node_gpus=1)])
def test_derived_resources_fit_the_cluster(cluster, workers):
    r = res.plan(run_section("run.device=auto", f"run.num_workers={workers}"), cluster)
    assert r.learner_cpus + workers * r.worker_cpus <= cluster.node_cpus
    assert r.learner_gpus + workers * r.worker_gpus <= (1 if cluster.gpus else 0)  # one GPU per experiment
    assert (r.learner_gpus > 0) == (cluster.gpus > 0)
    for share in (r.learner_cpus, r.worker_cpus, r.learner_gpus, r.worker_gpus):
        assert share < 1 or share == int(share)


@pytest.mark.parametrize(
    "sets,match",
    [
        (["run.device=cuda"], "no GPUs"),
        (["run.device=auto", "run.learner_gpus=0.5"], "has 0 GPUs"),
        (["run.device=cpu", "run.worker_cpus=4"], "largest node has 2 CPUs"),
        (["run.device=cpu", "run.worker_cpus=1", "run.num_workers=2"], "CPUs in all"),
    ],
)
def test_resources_the_cluster_lacks_are_refused(sets, match):
    with pytest.raises(res.ResourceError, match=match):
        res.plan(run_section(*sets), TWO_CORES)


@pytest.mark.parametrize(
    "sets,match",
    [
        (["run.device=cuda", "run.learner_gpus=0"], "GPU share for every actor"),
        (["run.worker_gpus=1.5"], "whole numbers"),
        (["run.worker_gpus=-1"], "run.worker_gpus"),
        (["run.device=gpu"], "run.device"),
    ],
)
def test_bad_resource_settings_are_refused(sets, match):
    with pytest.raises(config.ConfigError, match=match):
        smoke(*sets)


@pytest.mark.runtime
def test_logical_gpus_reserved_per_actor_while_computing_on_the_cpu(tmp_path, monkeypatch):
    """A real local cluster with 2 logical GPUs: explicit shares on a CPU run place the learner and the
    workers on GPUs (Ray gives each its ids) and the experiment runs to the end on the CPU; with
    device=auto the derived shares (one GPU per experiment) are held, and torch finds no CUDA there."""
    import mlflow
    import ray

    from workers.infra.tracking import Tracker
    from workers.runtime.driver import Experiment

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    # the Tracker's mlflow.set_tracking_uri exports MLFLOW_TRACKING_URI: restored after the test, so that
    # later tests' subprocesses don't inherit this store
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    # logical GPUs that torch cannot use, on any machine: two device ids no machine has (a GPU machine's real
    # one hidden), which Ray then leaves to the actors as they are: a CPU build of torch, as they can tell
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "998,999")
    monkeypatch.setenv("RAY_EXPERIMENTAL_NOSET_CUDA_VISIBLE_DEVICES", "1")
    ray.init(address="local", num_cpus=2, num_gpus=2, include_dashboard=False)
    try:
        cluster = res.cluster_info()
        assert (cluster.gpus, cluster.node_gpus) == (2, 2)
        for sets, shares in [
            (["run.device=cpu", "run.learner_gpus=1", "run.worker_gpus=0.5", "run.num_workers=2"], (1, 0.5)),
            (["run.device=auto", "run.num_workers=1", "run.iterations=1"], (0.5, 0.5)),
        ]:
            cfg = smoke(*sets)
            r = res.plan(cfg.run, cluster)
            assert (r.learner_gpus, r.worker_gpus) == shares
            tracker = Tracker(uri, "devices")
            tracker.start(cfg.run_name, {}, cfg.flat(), cfg.to_yaml())
            exp = Experiment(cfg, tmp_path / f"run-{cfg.run.device}", tracker, r, progress=False)
            try:
                learner, workers = exp.devices["learner"], exp.devices["workers"]
                assert learner.device == "cpu" and all(w.device == "cpu" for w in workers)
                assert len(learner.gpu_ids) == 1 and all(len(w.gpu_ids) == 1 for w in workers)
                if shares == (1, 0.5):  # the learner holds a whole GPU: the workers share the other
                    assert {w.gpu_ids[0] for w in workers}.isdisjoint(learner.gpu_ids)
                    summary = exp.run(None)
                    assert [row["iteration"] for row in summary.history] == [0, 1]
            finally:
                exp.shutdown()
                tracker.end("FINISHED")
            run = mlflow.MlflowClient(uri).get_run(tracker.run_id)
            assert "GPU ids" in run.data.tags["device.learner"] and run.data.tags["device.learner"].startswith("cpu")
            assert f"{shares[0]:g} GPU" in run.data.tags["resources"]
        # run.device=cuda on a cluster with (logical) GPUs but a CPU build of torch: the actors' own check
        cfg = smoke("run.device=cuda")
        tracker = Tracker(uri, "devices")
        tracker.start(cfg.run_name, {}, cfg.flat(), cfg.to_yaml())
        with pytest.raises(DeviceError, match="torch sees no CUDA device"):
            Experiment(cfg, tmp_path / "run-cuda", tracker, res.plan(cfg.run, cluster), progress=False)
        tracker.end("FAILED")
    finally:
        ray.shutdown()


@pytest.mark.runtime
def test_cuda_on_a_cluster_without_gpus_exits_2_before_any_mlflow_run(tmp_path, ray_cluster):
    import mlflow

    out = tmcl("train", "--env", "pendulum", "--preset", "smoke", "--no-progress", "--set", "run.device=cuda",
               "--run-dir", "run", cwd=tmp_path, timeout=120, env=ray_cluster)  # the session's cluster: no GPUs
    assert out.returncode == 2, out.stderr[-2000:]
    assert "GPUs" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "run").exists()
    db = tmp_path / "mlflow.db"
    if db.exists():  # nothing may be tracked
        c = mlflow.MlflowClient(f"sqlite:///{db}")
        assert not [r for e in c.search_experiments() for r in c.search_runs([e.experiment_id])]


@pytest.mark.parametrize("native", [False, True])
def test_bfloat16_planning_is_refused_where_the_device_has_no_bf16_kernels(monkeypatch, native):
    import tmcl.experiment as experiment

    monkeypatch.setattr(experiment, "native_bfloat16", lambda device: native)
    cpu = torch.device("cpu")
    for method in ("tmcl", "pets", "grbal", "rebal"):  # every method that plans
        if native:
            experiment.check_plan_dtype(smoke("plan.dtype=bfloat16", method=method), cpu)
        else:
            with pytest.raises(DeviceError, match=r"plan.dtype=bfloat16, but this CPU.*set plan.dtype=float32"):
                experiment.check_plan_dtype(smoke("plan.dtype=bfloat16", method=method), cpu)
    # PEARL does not plan (and refuses plan.* settings): a bf16 plan section (e.g. a preset's) is not its business
    bf16_plan = smoke("plan.dtype=bfloat16").plan
    experiment.check_plan_dtype(smoke(method="pearl").model_copy(update={"plan": bf16_plan}), cpu)
    experiment.check_plan_dtype(smoke(), cpu)  # float32 is never refused
    if not native:  # a rollout worker on such a node refuses it at its first health check, as the driver
        # starts it (a cluster of other machines): a DeviceError the driver reads as one, not a dead actor's text
        worker = RolloutWorker(smoke("plan.dtype=bfloat16").model_dump(), 0)
        with pytest.raises(DeviceError, match="plan.dtype=bfloat16"):
            worker.ping()


def test_cpu_name_says_torchs_vector_capability():
    from tmcl.experiment import cpu_name

    assert torch.backends.cpu.get_cpu_capability() in cpu_name()


def _cpu_bf16() -> bool:
    from tmcl.planning import native_bfloat16

    return native_bfloat16("cpu")


BF16_ARGS = {"train": ["train", "--env", "pendulum", "--run-dir", "run", "--no-progress", "--set", "plan.dtype=bfloat16"],
             "sweep": ["sweep", "ablate-heads", "--env", "pendulum", "--seeds", "1", "--storage-path", "tune", "--set",
                       "plan.dtype=bfloat16"],
             "dtype-sweep": ["sweep", "dtype", "--env", "pendulum", "--seeds", "1", "--storage-path", "tune"]}


@pytest.mark.skipif(_cpu_bf16(), reason="this CPU has bf16 kernels (oneDNN): nothing to refuse here; "
                    "test_bfloat16_plans_where_this_cpu_has_bf16_kernels runs instead")
@pytest.mark.runtime
@pytest.mark.parametrize("command", list(BF16_ARGS))
def test_bfloat16_where_this_cpu_has_no_bf16_kernels_exits_2_before_any_mlflow_run(tmp_path, ray_cluster, command):
    """Refused (exit 2, nothing written) on a CPU without bf16 kernels. ``dtype-sweep``: the bfloat16 comes
    from the sweep's own variant, next to a float32 one, not from --set."""
    import mlflow

    out = tmcl(*BF16_ARGS[command], "--preset", "smoke", "--set", "run.device=cpu",
               cwd=tmp_path, timeout=600, env=ray_cluster)  # the session's cluster: one machine, this one
    assert out.returncode == 2, out.stderr[-2000:]
    assert "plan.dtype=bfloat16" in out.stderr and "plan.dtype=float32" in out.stderr
    if command == "dtype-sweep":  # --set cannot help there
        assert "This sweep's own variants set plan.dtype=bfloat16" in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "tune").exists()
    db = tmp_path / "mlflow.db"
    if db.exists():  # nothing may be tracked
        c = mlflow.MlflowClient(f"sqlite:///{db}")
        assert not [r for e in c.search_experiments() for r in c.search_runs([e.experiment_id])]


@pytest.mark.skipif(not _cpu_bf16(), reason="this CPU has no bf16 kernels (oneDNN): a bf16 plan is refused here "
                    "(test_bfloat16_where_this_cpu_has_no_bf16_kernels_exits_2_before_any_mlflow_run)")
@pytest.mark.runtime
def test_bfloat16_plans_where_this_cpu_has_bf16_kernels(tmp_path, ray_cluster):
    out = tmcl(*BF16_ARGS["train"], "--preset", "smoke", "--set", "run.device=cpu", cwd=tmp_path, timeout=600,
               env=ray_cluster)
    assert out.returncode == 0, out.stderr[-2000:]


# ----- on a GPU (make gpu-check) ---------------------------------------------------------------------
needs_cuda = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


def collected(cfg: dict, n: int = 4) -> list[dict]:
    worker = RolloutWorker({**cfg, "run": {**cfg["run"], "device": "cpu"}}, 0)
    return worker.sample(split="train", test_group=None, seeds=list(range(n)), noise_seed=1, random_actions=True,
                         weights_version=-1, weights=None).episodes


def with_cuda(fn):
    for m in needs_cuda:
        fn = m(fn)
    return fn


@with_cuda
def test_learner_on_cuda_hands_out_cpu_state_that_a_cpu_learner_reproduces():
    cfg = smoke("train.warmup_iterations=0").model_dump(mode="json")
    cfg["run"]["device"] = "cuda"
    gpu = Learner(cfg)
    assert next(gpu.model.parameters()).device.type == "cuda"
    gpu.add(collected(cfg))
    fit = gpu.fit(0)
    assert all(map(torch.isfinite, map(torch.tensor, fit.losses.values())))
    state = gpu.get_state()
    assert all(t.device.type == "cpu" for t in tensors([state, gpu.get_weights(), gpu.model_state()]))
    cpu = Learner({**cfg, "run": {**cfg["run"], "device": "cpu"}})
    cpu.set_state(state)
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(2, 8, 3, generator=g), torch.rand(2, 8, 1, generator=g) * 2 - 1
    hist = (torch.randn(8, 10, 3, generator=g), torch.rand(8, 10, 1, generator=g), torch.ones(8, 10))
    with torch.no_grad():
        a = cpu.model.predict(obs, act, cpu.model.encode_context(*hist))
        b = gpu.model.predict(*(x.cuda() for x in (obs, act)), gpu.model.encode_context(*(h.cuda() for h in hist)))
    for x, y in zip(a, b, strict=True):
        assert torch.allclose(x, y.cpu(), rtol=1e-4, atol=1e-4)


@with_cuda
def test_cuda_fit_syncs_with_the_host_at_most_once_per_epoch():
    """Host syncs counted by torch's sync debug mode: four more epochs add at most four syncs."""
    import warnings

    counts = []
    for epochs in (1, 5):
        cfg = smoke("train.warmup_iterations=0", f"train.epochs={epochs}").model_dump(mode="json")
        cfg["run"]["device"] = "cuda"
        learner = Learner(cfg)
        learner.add(collected(cfg, 8))
        learner.fit(0)  # warm-up: first-use allocations and kernel loads
        torch.cuda.synchronize()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            torch.cuda.set_sync_debug_mode("warn")
            try:
                learner.trainer.fit(learner.store, 1)
            finally:
                torch.cuda.set_sync_debug_mode("default")
        counts.append(sum("synchroniz" in str(w.message) for w in caught))
    assert counts[1] - counts[0] <= 4, counts


@with_cuda
def test_rollout_worker_plans_on_cuda():
    cfg = smoke().model_dump(mode="json")
    cfg["run"]["device"] = "cuda"
    worker = RolloutWorker(cfg, 0)
    assert worker.agent.prev_plan.device.type == "cuda" and worker.agent.noise.generator.device.type == "cuda"
    weights = Learner({**cfg, "run": {**cfg["run"], "device": "cpu"}}).get_weights()
    out = worker.sample(split="test", test_group=0, seeds=[1, 2], noise_seed=3, random_actions=False,
                        weights_version=0, weights=weights)
    assert out.planned_actions == 2 * 20 and worker.agent.hist_obs.device.type == "cuda"


@pytest.mark.runtime
def test_a_cuda_sweep_on_a_cluster_without_gpus_exits_2_before_its_parent_run(tmp_path, ray_cluster):
    import mlflow

    out = tmcl("sweep", "compare", "--env", "pendulum", "--preset", "smoke", "--seeds", "1",
               "--set", "run.device=cuda", "--storage-path", str(tmp_path / "results"),
               cwd=tmp_path, timeout=120, env=ray_cluster)  # the session's cluster: it has no GPUs
    assert out.returncode == 2, out.stderr[-2000:]
    assert "no GPUs" in out.stderr and "Traceback" not in out.stderr
    db = tmp_path / "mlflow.db"
    if db.exists():
        c = mlflow.MlflowClient(f"sqlite:///{db}")
        assert not [r for e in c.search_experiments() for r in c.search_runs([e.experiment_id])]


def test_a_job_of_fewer_chunks_than_workers_plans_on_the_idle_actors_threads():
    # (chunks, workers, the experiment's threads, a worker's own) -> threads per chunk (None: its own)
    assert chunk_threads(1, 2, 2, 1) == 2  # the main job's training chunk on a 2-core machine
    assert chunk_threads(2, 2, 2, 1) is None and chunk_threads(5, 2, 2, 1) is None
    assert chunk_threads(1, 1, 2, 2) is None  # one worker has every thread already
    assert chunk_threads(2, 4, 8, 2) == 4 and chunk_threads(3, 4, 8, 2) is None  # 8 // 3 = 2, its own
    assert chunk_threads(1, 3, 3, 1) == 3


def test_a_chunk_on_borrowed_threads_plans_the_same_episodes():
    """The planner's result does not depend on its thread count (MKL's sgemm splits rows, not sums), so a
    chunk on the idle workers' threads gives what it gives on its own worker's one; and the worker goes
    back to its own threads after it."""
    cfg = smoke("train.warmup_iterations=0", "plan.candidates=64", "run.episode_len=15").model_dump(mode="json")
    learner, worker = Learner(cfg), RolloutWorker(cfg, 0, threads=1)
    first = worker.sample(split="train", test_group=None, seeds=[11, 12], noise_seed=1, random_actions=True,
                          weights_version=-1, weights=None)
    learner.add(first.episodes)
    learner.fit(0)
    job = dict(split="test", test_group=0, seeds=[21, 22], noise_seed=2, random_actions=False, weights_version=0,
               weights=learner.get_weights(), model_error_steps=(1, 5))
    own, borrowed = worker.sample(**job), worker.sample(**job, threads=2)
    assert (own.threads, borrowed.threads, torch.get_num_threads()) == (1, 2, 1)
    for a, b in zip(own.episodes, borrowed.episodes, strict=True):
        for key in ("obs", "act", "reward"):
            assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), key
    assert own.model_error.to_dict() == borrowed.model_error.to_dict()
