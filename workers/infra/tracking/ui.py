"""How MLflow's UI opens the platform's experiments: as model training, on the runs table, at the page a command
prints.
"""

from __future__ import annotations

from workers.infra.tracking.uris import masked, without_userinfo

# MLflow's UI opens an experiment by its kind: without this tag MLflow 3.18 takes it for a GenAI project
# (an overview of traces); custom model development opens on the runs table. The key and value are the
# UI's own (mlflow/server/js: ExperimentKind.CUSTOM_MODEL_DEVELOPMENT); the Python package has no constant.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"


MODEL_TRAINING = "custom_model_development"


# MLflow 3.18's UI opens every experiment as its sidebar's GenAI / Model training switch says (GenAI until a
# browser picks the other; the URL parameter below picks it too), whatever the experiment's kind tag: the
# pages the platform prints name it (docs/tracking.md)
MODEL_TRAINING_VIEW = "workflowType=machine_learning"


def runs_page(base_url: str, experiment_id: str, run_id: str | None = None) -> str:
    """The UI page of an experiment's runs table (or of one run) at ``base_url``, in the model-training view."""
    page = f"{base_url.rstrip('/')}/#/experiments/{experiment_id}/runs"
    return f"{page}/{run_id}?{MODEL_TRAINING_VIEW}" if run_id else f"{page}?{MODEL_TRAINING_VIEW}"


def browse_hint(uri: str, experiment_id: str) -> str:
    """How to browse a store: ``mlflow ui`` for a local one, then the runs page (MLflow's default port);
    a server's runs page directly."""
    if uri.startswith(("http://", "https://")):
        return f"browse it: {runs_page(without_userinfo(uri), experiment_id)}"
    return (f"browse it: mlflow ui --backend-store-uri {masked(uri)}\n"
            f"  then open {runs_page('http://127.0.0.1:5000', experiment_id)}")
