"""What keeps a cloud cluster from billing while idle, decided without a cloud: the head's idle stop
(workers.infra.idle_stop, from the job and node lists Ray reports; docker/aws/idle-stop.sh is its shell glue on
the head's host) and the autoscaler's choice of spot first, on-demand as the fallback
(workers.infra.autoscaler_score.prefer_spot, through Ray's own node-type selection)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from workers.infra import idle_stop
from workers.infra.autoscaler_score import prefer_spot

ROOT = Path(__file__).resolve().parents[1]
HEAD = {"state": "ALIVE", "is_head_node": True}
WORKER = {"state": "ALIVE", "is_head_node": False}


def test_the_cluster_is_idle_only_with_no_job_running_and_no_worker_up():
    assert idle_stop.busy([], [HEAD]) is None
    assert idle_stop.busy([{"status": "SUCCEEDED"}, {"status": "STOPPED"}, {"status": "FAILED"}], [HEAD]) is None
    assert idle_stop.busy([{"status": "RUNNING", "submission_id": "raysubmit_1"}], [HEAD]) == \
        "1 job(s) running (raysubmit_1)"
    assert idle_stop.busy([{"status": "PENDING", "job_id": "02000000"}], [HEAD]).startswith("1 job(s)")
    assert idle_stop.busy([], [HEAD, WORKER]) == "1 worker node(s) up"
    assert idle_stop.busy([], [HEAD, {**WORKER, "state": "DEAD"}]) is None


def test_the_head_stops_after_the_idle_limit_and_any_use_starts_the_count_again():
    d = idle_stop.decide(None, 1000.0, None, 60)
    assert not d.stop and d.idle_since == 1000.0  # first seen idle now
    d = idle_stop.decide(None, 1000.0 + 59 * 60, d.idle_since, 60)
    assert not d.stop and d.line == "idle for 59 min of 60"
    d = idle_stop.decide(None, 1000.0 + 60 * 60, d.idle_since, 60)
    assert d.stop and "stopping the head" in d.line
    used = idle_stop.decide("1 worker node(s) up", 1000.0 + 61 * 60, d.idle_since, 60)
    assert not used.stop and used.idle_since is None and used.line == "in use: 1 worker node(s) up"
    assert idle_stop.decide(None, 1000.0, 5000.0, 60).idle_since == 1000.0  # a clock set back: counted from now
    off = idle_stop.decide(None, 10 ** 9, 0.0, 0)
    assert not off.stop and off.idle_since is None


def test_the_limit_and_its_off_switch(monkeypatch):
    assert idle_stop.minutes_from_env({}) == idle_stop.DEFAULT_MINUTES
    assert idle_stop.minutes_from_env({idle_stop.ENV: "0"}) == 0
    assert idle_stop.minutes_from_env({idle_stop.ENV: "off"}) == 0
    assert idle_stop.minutes_from_env({idle_stop.ENV: "15"}) == 15
    for bad in ("-1", "soon", "nan", "99999"):
        with pytest.raises(ValueError, match=f"{idle_stop.ENV}='{bad}': give minutes between 0"):
            idle_stop.minutes_from_env({idle_stop.ENV: bad})
    # the cluster file sets it in Ray's container, where the check runs
    cfg = yaml.safe_load((ROOT / "docker" / "cluster.yaml").read_text())
    assert f"--env {idle_stop.ENV}=60" in cfg["docker"]["run_options"]


def test_the_command_keeps_its_state_and_never_stops_a_head_whose_ray_does_not_answer(tmp_path, monkeypatch, capsys):
    state = tmp_path / "since"
    monkeypatch.setattr(idle_stop, "ray_state", lambda address: ([], [HEAD]))
    monkeypatch.setattr(idle_stop.time, "time", lambda: 10_000.0)
    assert idle_stop.main(["--state", str(state), "--minutes", "30"]) == 1
    assert state.read_text().strip() == "10000"
    monkeypatch.setattr(idle_stop.time, "time", lambda: 10_000.0 + 30 * 60)
    assert idle_stop.main(["--state", str(state), "--minutes", "30"]) == 0
    assert "idle stop: idle for 30 min" in capsys.readouterr().out
    monkeypatch.setattr(idle_stop, "ray_state", lambda address: ([{"status": "RUNNING"}], [HEAD]))
    assert idle_stop.main(["--state", str(state), "--minutes", "30"]) == 1 and not state.exists()

    def down(address):
        raise ConnectionError("refused")

    monkeypatch.setattr(idle_stop, "ray_state", down)
    assert idle_stop.main(["--state", str(state), "--minutes", "30"]) == 2
    assert "Ray does not answer" in capsys.readouterr().out
    monkeypatch.setenv(idle_stop.ENV, "0")
    assert idle_stop.main(["--state", str(state)]) == 1


def test_the_heads_boot_installs_the_idle_stop_and_its_shutdown_terminates_the_head():
    cfg = yaml.safe_load((ROOT / "docker" / "cluster.yaml").read_text())
    head = cfg["available_node_types"][cfg["head_node_type"]]["node_config"]
    assert head["InstanceInitiatedShutdownBehavior"] == "terminate"
    assert "/etc/cron.d/tmcl-idle-stop" in head["UserData"] and "setup/idle-stop.sh" in head["UserData"]
    script = (ROOT / "docker" / "aws" / "idle-stop.sh").read_text()
    assert "docker exec tmcl python -m workers.infra.idle_stop" in script and "shutdown -h now" in script
    assert "/opt/tmcl/keep-up" in script
    guide = (ROOT / "docs" / "cluster.md").read_text()
    assert "/opt/tmcl/keep-up" in guide and "TMCL_IDLE_STOP_MINUTES" in guide


# ----- spot first, on-demand as the fallback ----------------------------------------------------------
def _choose(failed: tuple[str, ...] = (), demand: int = 1, existing: dict | None = None) -> dict:
    """Ray's own node-type selection (get_nodes_for) with the cluster file's worker types and this scorer."""
    from functools import partial

    from ray.autoscaler._private.node_provider_availability_tracker import (
        NodeAvailabilityRecord,
        NodeAvailabilitySummary,
        UnavailableNodeInformation,
    )
    from ray.autoscaler._private.resource_demand_scheduler import get_nodes_for

    cfg = yaml.safe_load((ROOT / "docker" / "cluster.yaml").read_text())
    types = {k: v for k, v in cfg["available_node_types"].items() if k != cfg["head_node_type"]}
    summary = NodeAvailabilitySummary(node_availabilities={
        t: NodeAvailabilityRecord(t, False, 0.0, UnavailableNodeInformation("InsufficientInstanceCapacity", "no"))
        for t in failed})
    scorer = partial(prefer_spot, node_availability_summary=summary)
    added, _ = get_nodes_for(types, existing or {}, cfg["head_node_type"], 10, [{"CPU": 2, "GPU": 1}] * demand,
                             scorer)
    return dict(added)


def test_the_autoscaler_launches_spot_first_and_on_demand_where_spot_cannot_be_had():
    assert _choose(demand=4) == {"gpu-spot": 4}
    assert _choose(failed=("gpu-spot",), demand=2) == {"gpu-ondemand": 2}
    assert _choose(demand=6) == {"gpu-spot": 4, "gpu-ondemand": 2}  # spot at its max_workers
    assert _choose(demand=1, existing={"gpu-spot": 4}) == {"gpu-ondemand": 1}
    cfg = yaml.safe_load((ROOT / "docker" / "cluster.yaml").read_text())
    assert "RAY_AUTOSCALER_UTILIZATION_SCORER=workers.infra.autoscaler_score.prefer_spot" in " ".join(
        cfg["head_start_ray_commands"])


def test_rays_scorer_key_loads_this_scorer():
    from ray.autoscaler._private.loader import load_function_or_class

    assert load_function_or_class("workers.infra.autoscaler_score.prefer_spot") is prefer_spot
