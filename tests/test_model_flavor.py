"""The logged model loads without unpickling: its weights file replaced by a pickle that carries code is
refused before the code runs, through the MLflow model (``workers.infra.model_flavor.load_model``) and through the
run directory's ``model/model.pt`` (``tmcl.experiment.load_model``). Real MLflow (SQLite, local artifacts)."""

from __future__ import annotations

from pathlib import Path

import mlflow
import pytest
import torch

from tmcl import config
from tmcl.errors import StateFileError
from tmcl.experiment import load_model, make_model
from workers.infra import model_flavor
from workers.infra.tracking import Tracker


class _Planted:
    """Unpickled, it creates the file ``marker``: what a planted model could do on whoever loads it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _plant(path: Path, marker: Path) -> None:
    """Replace ``path`` with a torch file whose pickle calls ``Path.touch(marker)`` when unpickled, after
    checking that it is live: an unrestricted ``torch.load`` of it creates the file."""
    torch.save({"format": "ensemble", "payload": _Planted(marker)}, path)
    torch.load(path, weights_only=False)
    assert marker.exists()
    marker.unlink()


@pytest.fixture
def logged(tmp_path, monkeypatch):
    """A T-MCL model logged as run ``model`` and registered as ``m``, in a fresh SQLite store."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    before = mlflow.get_tracking_uri()  # put back after (Tracker sets the process's tracking URI)
    monkeypatch.chdir(tmp_path)  # the store's default artifact root (./mlruns) under tmp_path
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    cfg = config.resolve("pendulum", "tmcl", "smoke")
    model = make_model(cfg)
    tracker = Tracker(uri, "flavor")
    run_id = tracker.start("r", {}, {}, "")
    try:
        model_uri = tracker.model(model, "model", "m")
    finally:
        tracker.end()
    yield model, run_id, model_uri, tracker
    mlflow.set_tracking_uri(before)


def test_the_logged_model_loads_by_run_and_by_registry_and_predicts_the_same(logged):
    model, run_id, model_uri, tracker = logged
    for uri in (f"runs:/{run_id}/model", "models:/m/1", model_uri):
        got = model_flavor.load_model(uri)
        assert type(got) is type(model)
        for k, v in model.state_dict().items():
            assert torch.equal(v, got.state_dict()[k]), (uri, k)
    # MLflow's own loaders refuse it rather than unpickle something else
    import mlflow.pytorch

    with pytest.raises(Exception, match="flavor"):
        mlflow.pytorch.load_model(f"runs:/{run_id}/model")


def test_a_planted_pickle_in_the_artifact_store_is_refused_before_it_runs(logged, tmp_path):
    _, run_id, model_uri, tracker = logged
    info = tracker.client.get_logged_model(model_uri.split("/")[-1])
    weights = Path(info.artifact_location.removeprefix("file://")) / model_flavor.DATA
    assert weights.is_file()
    marker = tmp_path / "pwned"
    _plant(weights, marker)
    with pytest.raises(model_flavor.ModelLoadError, match="refused .*model.pt: not a model file this version of tmcl wrote"):
        model_flavor.load_model(f"runs:/{run_id}/model")
    assert not marker.exists()


def test_an_mlmodel_pointing_outside_the_model_is_refused(logged, tmp_path):
    _, run_id, model_uri, tracker = logged
    info = tracker.client.get_logged_model(model_uri.split("/")[-1])
    mlmodel = Path(info.artifact_location.removeprefix("file://")) / "MLmodel"
    mlmodel.write_text(mlmodel.read_text().replace("data: data/model.pt", "data: ../../../secret.pt"))
    with pytest.raises(model_flavor.ModelLoadError, match="outside the model"):
        model_flavor.load_model(f"runs:/{run_id}/model")


def test_a_planted_pickle_as_the_run_directorys_model_file_is_refused(tmp_path):
    cfg = config.resolve("pendulum", "tmcl", "smoke")
    path = tmp_path / "model.pt"
    make_model(cfg).save(path)
    assert load_model(path) is not None
    marker = tmp_path / "pwned"
    _plant(path, marker)
    with pytest.raises(StateFileError, match="refused .*model.pt: not a model file this version of tmcl wrote"):
        load_model(path)
    with pytest.raises(model_flavor.ModelLoadError, match="not a model file this version of tmcl wrote"):
        model_flavor.load_state(path)
    assert not marker.exists()


def test_a_truncated_model_file_is_one_clear_error(tmp_path):
    path = tmp_path / "model.pt"
    make_model(config.resolve("pendulum", "tmcl", "smoke")).save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(model_flavor.ModelLoadError, match="is corrupt or not a model file"):
        model_flavor.load_state(path)
