"""The run's MLflow side: one run per experiment, written by the driver alone (workers and the learner return
plain data).
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from workers.infra.tracking.ui import EXPERIMENT_KIND_TAG, MODEL_TRAINING
from workers.infra.tracking.uris import mlflow_uri

QUIET_ENV = "TMCL_QUIET"  # set by the CLI unless --verbose; inherited by the processes Ray starts here


def quiet() -> bool:
    return os.environ.get(QUIET_ENV) == "1"


def quiet_mlflow() -> None:
    """MLflow's INFO lines (system metrics monitor, run URLs) only with ``tmcl --verbose``; so is the
    traceback its SQLAlchemy store logs for a database error it then raises (a locked or full SQLite
    store), which the command reports in one line (``store_fault``), and the warning of the system-metrics
    thread that lost the same race to a full or locked store or an unreachable server: the run's own next
    write reports it in that line (seen as a second line beside it on a loaded machine)."""
    if quiet():
        import logging

        logging.getLogger("mlflow").setLevel(logging.WARNING)
        logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)
        logging.getLogger("mlflow.system_metrics").setLevel(logging.ERROR)


def experiment_of(uri: str, run_id: str) -> str:
    """The experiment id of run ``run_id`` in the store ``uri``."""
    import mlflow

    return mlflow.MlflowClient(mlflow_uri(uri)).get_run(run_id).info.experiment_id


def describe(client, run_id: str, text: str) -> None:
    """``text`` (Markdown) as the run's description, which MLflow's UI shows on the run's Overview."""
    from mlflow.utils.mlflow_tags import MLFLOW_RUN_NOTE

    client.set_tag(run_id, MLFLOW_RUN_NOTE, text)


def open_client(uri: str):
    """An MlflowClient of ``uri``. A SQLite store is opened under a lock beside it (``<db>.tmcl-init.lock``),
    so that the first process to reach a new store creates its schema while others wait (two runs started
    at once on a fresh store would both try, and one fail), and in WAL mode, in which its readers and its
    one writer do not block each other."""
    import mlflow

    if not uri.startswith("sqlite:///"):
        return mlflow.MlflowClient(uri)
    import fcntl
    import sqlite3

    db = Path(uri[len("sqlite:///"):])
    fd = os.open(f"{db}.tmcl-init.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # held for the schema's creation (seconds), never for a run
        client = mlflow.MlflowClient(uri)
        client.search_experiments(max_results=1)  # the store (and its schema) made now, under the lock
        with contextlib.closing(sqlite3.connect(db, timeout=30)) as con:
            if con.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
                con.execute("PRAGMA journal_mode=WAL")
    finally:
        os.close(fd)
    return client


class Tracker:
    """One MLflow run: params, tags, metrics, artifacts, status."""

    def __init__(self, uri: str, experiment: str):
        import mlflow

        quiet_mlflow()
        self.mlflow = mlflow
        self.uri, self.experiment = uri, experiment
        bare = mlflow_uri(uri)  # a server's password in MLflow's variables, never in what MLflow shows
        mlflow.set_tracking_uri(bare)
        self.client = open_client(bare)
        self.run_id: str | None = None

    def start(
        self,
        run_name: str,
        tags: Mapping[str, str],
        params: Mapping[str, Any],
        config_yaml: str,
        run_id: str | None = None,
        parent_run_id: str | None = None,
    ) -> str:
        """Create the run (or reopen ``run_id``), with params, tags and ``config.yaml`` on creation."""
        mlflow = self.mlflow
        if run_id is not None:
            run = mlflow.start_run(run_id=run_id, log_system_metrics=True)
            self.run_id = run.info.run_id
            return self.run_id
        exp = self._experiment()
        all_tags = dict(tags)
        if parent_run_id:
            all_tags["mlflow.parentRunId"] = parent_run_id
        run = mlflow.start_run(
            experiment_id=exp.experiment_id, run_name=run_name, tags=all_tags, log_system_metrics=True
        )
        self.run_id = run.info.run_id
        mlflow.log_params({k: param_text(v) for k, v in params.items()})
        mlflow.log_text(config_yaml, "config.yaml")
        return self.run_id

    def complete(self, tags: Mapping[str, str], params: Mapping[str, Any], config_yaml: str) -> None:
        """What ``start`` logs on creation, logged where a run adopted on resume lacks it (its creator was
        killed between the run's creation and its params or config.yaml)."""
        run = self.client.get_run(self.run_id)
        missing = {k: param_text(v) for k, v in params.items() if k not in run.data.params}
        if missing:
            self.mlflow.log_params(missing)
        absent = {k: v for k, v in tags.items() if k not in run.data.tags}
        if absent:
            self.mlflow.set_tags(absent)
        if not any(a.path == "config.yaml" for a in self.client.list_artifacts(self.run_id)):
            self.mlflow.log_text(config_yaml, "config.yaml")

    def create_parent(self, name: str, tags: Mapping[str, str], params: Mapping[str, Any]) -> str:
        """A sweep's parent run, through the client (no active run in this process, so nothing leaks
        into the trials' processes); children name it in ``mlflow.parentRunId``."""
        exp = self._experiment()
        run = self.client.create_run(exp.experiment_id, run_name=name, tags=dict(tags))
        for k, v in params.items():
            self.client.log_param(run.info.run_id, k, param_text(v))
        return run.info.run_id

    def _experiment(self):
        """The experiment (created when missing), marked as model training (``EXPERIMENT_KIND_TAG``): one
        the platform made before this tag, or one MLflow's UI took for a GenAI project, gets it now."""
        exp = self.mlflow.set_experiment(self.experiment)
        if exp.tags.get(EXPERIMENT_KIND_TAG) != MODEL_TRAINING:
            self.client.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, MODEL_TRAINING)
        return exp

    def describe(self, text: str, run_id: str | None = None) -> None:
        """The description of this run (or of ``run_id``): ``describe``."""
        describe(self.client, run_id or self.run_id, text)

    def supersede(self, parent_run_id: str, trial: str) -> list[str]:
        """End as KILLED the runs an earlier attempt of the same sweep trial left RUNNING (a trial killed
        before its first checkpoint is restarted from scratch in a new run); each gets the tag
        ``superseded_by`` naming this run. Returns their ids."""
        exp = self.client.get_experiment_by_name(self.experiment)
        found = self.client.search_runs(
            [exp.experiment_id],
            f"tags.`mlflow.parentRunId` = '{parent_run_id}' and tags.trial = '{trial}' "
            "and attributes.status = 'RUNNING'",
            max_results=1000,
        )
        old = [r.info.run_id for r in found if r.info.run_id != self.run_id]
        for rid in old:
            self.client.set_tag(rid, "superseded_by", self.run_id)
            self.client.set_terminated(rid, "KILLED")
        return old

    def end_children(self, parent_run_id: str, status: str) -> list[str]:
        """End with ``status`` every run of this experiment whose parent is ``parent_run_id`` and which is
        still RUNNING (the trials an interrupted sweep stopped before they could end their own runs).
        Returns their ids."""
        exp = self.client.get_experiment_by_name(self.experiment)
        found = self.client.search_runs(
            [exp.experiment_id],
            f"tags.`mlflow.parentRunId` = '{parent_run_id}' and attributes.status = 'RUNNING'",
            max_results=10000,
        )
        for r in found:
            self.client.set_terminated(r.info.run_id, status)
        return [r.info.run_id for r in found]

    def log_to(self, run_id: str, tables: Mapping[str, Any], status: str) -> None:
        """Tables (pandas) as CSV artifacts of another run, then end it with ``status``."""
        for path, frame in tables.items():
            buf = io.StringIO()
            frame.to_csv(buf, index=False)
            self.client.log_text(run_id, buf.getvalue(), path)
        self.client.set_terminated(run_id, status)

    def metrics(self, values: Mapping[str, float], step: int) -> None:
        self.mlflow.log_metrics({k: float(v) for k, v in values.items()}, step=step)

    def logged_steps(self, key: str) -> set[int]:
        return {m.step for m in self.client.get_metric_history(self.run_id, key)}

    def all_logged_steps(self) -> dict[str, set[int]]:
        """Every metric of this run and the steps it was logged at."""
        keys = self.client.get_run(self.run_id).data.metrics
        return {k: self.logged_steps(k) for k in keys}

    def tag(self, key: str, value: str) -> None:
        self.mlflow.set_tag(key, value)

    def text(self, text: str, path: str) -> None:
        self.mlflow.log_text(text, path)

    def figure(self, fig, path: str) -> None:
        self.mlflow.log_figure(fig, path)

    def artifact(self, local: str | os.PathLike, folder: str | None = None) -> None:
        self.mlflow.log_artifact(str(local), folder)

    def model(self, model, name: str = "model", registered_name: str | None = None) -> str:
        """``model`` as an MLflow model of this run (``runs:/<run id>/<name>``) in the ``tmcl`` flavor
        (``workers.infra.model_flavor``: its state only, loaded without unpickling); registered in the model
        registry as ``registered_name`` when given. Returns the model URI."""
        from mlflow.models import Model

        from workers.infra import model_flavor

        info = Model.log(None, name=name, flavor=model_flavor, model=model, registered_model_name=registered_name,
                         requirements=model_requirements())
        return info.model_uri

    def csv(self, frame, path: str) -> None:
        buf = io.StringIO()
        frame.to_csv(buf, index=False)
        self.mlflow.log_text(buf.getvalue(), path)

    def end(self, status: str = "FINISHED") -> None:
        if self.mlflow.active_run() is not None:
            self.mlflow.end_run(status=status)

    def detach(self) -> None:
        """Forget the active run without a word to the server (which does not answer): MLflow ends whatever
        run is active at the interpreter's exit as FINISHED, and a server back by then would take that
        for the run's end. The run stays RUNNING, for ``tmcl resume`` to complete. Its system-metrics
        thread is stopped without the flush that would wait on the server. (MLflow's own API has no
        call for this: the fluent run stack is reached here, the one place that does.)"""
        from mlflow.tracking import fluent

        stack = fluent._active_run_stack.get()
        if not stack:
            return
        run = stack.pop()
        monitor = fluent.run_id_to_system_metrics_monitor.pop(run.info.run_id, None)
        if monitor is not None:
            monitor._shutdown_event.set()


# what loading a run's model imports: tmcl's own dependencies (tmcl itself is installed from this project)
MODEL_REQUIREMENTS = ("torch", "numpy", "pydantic", "gymnasium", "mujoco")


def model_requirements() -> list[str]:
    """The logged model's pip requirements, pinned to the versions installed here (torch without a local
    label such as ``+cpu``: each machine takes its own build). Given explicitly, MLflow skips inferring them,
    which would load the model in a subprocess."""
    from importlib.metadata import version

    return [f"{name}=={version(name).split('+')[0]}" for name in MODEL_REQUIREMENTS]


def param_text(v: Any) -> str:
    """A value as MLflow stores it as a param (a string, cut at MLflow's limit)."""
    s = str(v)
    return s if len(s) <= 6000 else s[:5997] + "..."
