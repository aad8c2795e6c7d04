"""The run's final model as an MLflow model that loads without unpickling anything.

MLflow's PyTorch flavor pickles the whole module (and imports code bundled with it) on load, so whoever
can write the artifact store or the model registry could run code on whoever loads a model. This flavor
(``tmcl``) stores only the model's state, tensors and plain data, the file ``model/model.pt`` of a run,
and loads it with ``torch.load(weights_only=True)``: the classes are the installed ``tmcl`` package's,
chosen by the state's ``format`` key, never named by the file. A file that asks the unpickler for anything
else (a pickle that carries code) is refused before it can run.

    from workers.infra.model_flavor import load_model
    model = load_model("runs:/<run id>/model")        # or "models:/<registered name>/<version>"

It is a regular MLflow model (``MLmodel``, a logged model of the run, registrable in the model registry),
with no ``python_function`` flavor: ``mlflow.pytorch.load_model`` and ``mlflow.pyfunc.load_model`` refuse
it rather than load something else.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from tmcl.durable import load_weights
from workers.errors import ModelLoadError

FLAVOR_NAME = "tmcl"
DATA = "data/model.pt"




def save_model(model, path: str | os.PathLike, mlflow_model=None, requirements: list[str] | None = None,
               **_ignored) -> None:
    """Called by ``mlflow.models.Model.log``: ``model``'s state into ``path/data/model.pt``, the ``MLmodel``
    file naming this flavor, and the pip requirements of the code that reads it."""
    from mlflow.models import Model

    from workers.infra import provenance

    path = Path(path)
    (path / "data").mkdir(parents=True)
    state = model.get_state()
    torch.save(state, path / DATA)
    mlflow_model = mlflow_model if mlflow_model is not None else Model()
    mlflow_model.add_flavor(FLAVOR_NAME, data=DATA, format=str(state.get("format")),
                            loader="workers.infra.model_flavor.load_model", torch_version=str(torch.__version__),
                            tmcl_commit=provenance.commit()[0] or "unknown")
    mlflow_model.save(str(path / "MLmodel"))
    if requirements:
        (path / "requirements.txt").write_text("\n".join(requirements) + "\n")


def load_state(path: str | os.PathLike):
    """The model file at ``path``, rebuilt by the installed tmcl; ModelLoadError if it is not a plain
    weights file (names the global it asked for) or not a model's state."""
    from tmcl.experiment import model_from_state

    state = load_weights(path, "model file", "its artifact store or registry was written by someone else than "
                         "tmcl: log the model again from its run", ModelLoadError)
    try:
        return model_from_state(state)
    except (ValueError, KeyError, TypeError, RuntimeError) as e:
        raise ModelLoadError(f"{path} is not a tmcl model state: {e}") from None


def load_model(model_uri: str, dst_path: str | os.PathLike | None = None):
    """The model at ``model_uri`` (``runs:/<id>/model``, ``models:/<name>/<version>``, a local directory),
    against the current tracking URI (``MLFLOW_TRACKING_URI``): downloads it (its ``MLmodel``, weights file
    and requirements; nothing in it is run) and rebuilds the model from the weights (never unpickling code)."""
    import tempfile

    import mlflow.artifacts
    from mlflow.models import Model

    with tempfile.TemporaryDirectory() as d:
        local = Path(model_uri) if os.path.isdir(model_uri) else Path(
            mlflow.artifacts.download_artifacts(artifact_uri=model_uri, dst_path=str(dst_path or d)))
        if not (local / "MLmodel").is_file():
            raise ModelLoadError(f"{model_uri} is not an MLflow model (no MLmodel file)")
        return load_state(local / _data(Model.load(str(local / "MLmodel")), model_uri))


def _data(mlmodel, uri: str) -> str:
    """The weights file the ``tmcl`` flavor of ``mlmodel`` names, inside the model."""
    if FLAVOR_NAME not in mlmodel.flavors:
        raise ModelLoadError(f"{uri} has no {FLAVOR_NAME!r} flavor (flavors: {', '.join(mlmodel.flavors) or 'none'}):"
                             " it is not a model this platform logged")
    data = str(mlmodel.flavors[FLAVOR_NAME].get("data", DATA))
    if Path(data).is_absolute() or ".." in Path(data).parts:
        raise ModelLoadError(f"{uri}: its MLmodel names the data file {data!r}, outside the model")
    return data
