"""MLflow runs -> tidy pandas frames: the one place that knows how runs are laid out.

A run (``workers/runtime/driver.py``, ``sweeps/runner.py``) is named ``<method>-<env>-s<seed>``; its tags are
``env``, ``method``, ``seed``, ``preset`` (in sweeps also ``sweep``, ``variant`` and
``mlflow.parentRunId``); its params are the flat config (``model.num_heads`` ...), plus ``swept.<key>``
in sweeps. Every iteration logs its metrics at step = training env steps so far, ``ref/random_return``
(``test/random_return`` before 2026-12-21: read under today's name, as every renamed metric is) and the
reference returns ``ref/group<i>/random_return``, ``ref/group<i>/true_dynamics_return`` are
logged once at step 0, and MLflow's system metrics (``system/*``) have steps of their own. Artifacts:
``assignment/iter_XXX.csv`` (member, <param name>, head0..), ``model/model.pt``, ``config.yaml``.
A sweep's parent run has the tags ``sweep``, ``env``, ``preset``, ``seeds`` and no ``method``.
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import pandas as pd

from dashboards.errors import SelectionError
from tmcl import metric_names as mn
from tmcl.metric_names import RANDOM_RETURN, current_name, current_names
from workers.infra.provenance import COMMIT_TAG, DIRTY_TAG

# the config keys the figures and tables group or compare by
PARAMS_OF_INTEREST = (
    "model.num_heads",
    "train.segment_len",
    "plan.selection_len",
    "plan.head_selection",
    "model.context_at",
    "train.oracle",
)
NUMERIC_PARAMS = ("model.num_heads", "train.segment_len", "plan.selection_len")
# the config keys that set a run's amount of training data (iterations x episodes per iteration): in both
# frames, so that runs are compared (paired, scaled) at one amount of data
DATA_KEYS = ("run.iterations", "run.train_episodes")
# where the code a run ran came from (workers/infra/provenance.py's tags): the directory the imported tmcl came
# from and where the commit was read (a checkout's path, or TMCL_GIT_COMMIT from whoever started the run)
SOURCE_TAGS = {"package_dir": "tmcl.package_dir", "git_source": "tmcl.git_source",
               # the digest of the source files the run imported (workers.infra.provenance), whatever git said of them
               "source_digest": "tmcl.source_digest", "resumed_sources": "tmcl.resumed_sources"}
# identify a run, not the experiment it runs: left out when configs are compared
RUN_KEYS = ("env", "method", "seed")
SWEPT_PREFIX = "swept."
# logged once at step 0, not per iteration: renamed ones, and the reference returns (ref/group<i>/...);
# every key as this version names it (tmcl.metric_names.current_name: older runs' names mapped)
ONCE = {RANDOM_RETURN: "random_return"}
ONCE_PREFIX = mn.REF
# what a run spends once before its first iteration (workers/runtime/driver.py), logged at step 0 under its own name
ONCE_TIMES = (mn.SETUP_S, mn.REFERENCES_S)


def logged_once(key: str) -> bool:
    return key in ONCE or key in ONCE_TIMES or key.startswith(ONCE_PREFIX)
_ASSIGNMENT = re.compile(r"^assignment/iter_(\d+)\.csv$")
_SELECTION = re.compile(r"^selection/iter_(\d+)\.csv$")




@dataclass
class RunSet:
    """The selected runs of one tracking store, and their frames.

    ``history``: one row per run and iteration: run_id, run_name, env, method, seed, variant, the swept
    keys (as columns, named by their config key), env_steps (the MLflow step), iteration and every
    per-iteration metric under its MLflow name (``test/return``, ``model/loss`` ...).
    ``runs``: one row per run: identity, status, the params of interest and the swept keys, the number
    of iterations, the final (last iteration's) value of every metric and ``random_return``.
    """

    tracking_uri: str
    label: str  # experiment name, sweep name, or "runs"
    source: str  # "experiment" | "sweep" | "runs"
    mlflow_runs: list[Any]
    parent: Any | None = None
    skipped: list[str] = field(default_factory=list)  # unfinished runs left out, as "name (STATUS)"

    @cached_property
    def client(self):
        import mlflow

        from workers.infra.tracking import mlflow_uri

        return mlflow.MlflowClient(mlflow_uri(self.tracking_uri))

    @property
    def run_ids(self) -> list[str]:
        return [r.info.run_id for r in self.mlflow_runs]

    def run(self, run_id: str):
        return next(r for r in self.mlflow_runs if r.info.run_id == run_id)

    def params(self, run_id: str) -> dict[str, str]:
        """The flat config as logged (strings), without the ``swept.*`` copies."""
        return {k: v for k, v in self.run(run_id).data.params.items() if not k.startswith(SWEPT_PREFIX)}

    @cached_property
    def swept_keys(self) -> list[str]:
        keys: list[str] = []
        for r in self.mlflow_runs:
            for k in sorted(r.data.params):
                if k.startswith(SWEPT_PREFIX) and k[len(SWEPT_PREFIX):] not in keys:
                    keys.append(k[len(SWEPT_PREFIX):])
        return keys

    # ----- frames ------------------------------------------------------------------------------------
    has_artifacts = True  # assignment tables and models to draw from (a report rebuilt from CSV has none)

    @property
    def data_keys(self) -> list[str]:
        """The ``DATA_KEYS`` that are not swept (swept ones are columns already)."""
        return [k for k in DATA_KEYS if k not in self.swept_keys]

    @cached_property
    def history(self) -> pd.DataFrame:
        frames = [self._run_history(r) for r in self.mlflow_runs]
        frame = pd.concat(frames, ignore_index=True)
        ident = ["run_id", "run_name", "env", "method", "seed", "variant", *self.swept_keys, *self.data_keys,
                 "env_steps", "iteration"]
        metrics = sorted(c for c in frame.columns if c not in ident)
        return frame[ident + metrics]

    def _run_history(self, r) -> pd.DataFrame:
        info, tags = r.info, r.data.tags
        keys = sorted(k for k in r.data.metrics if not k.startswith("system/") and not logged_once(current_name(k)))
        series = {}
        # a key under an older name goes in first: where a run has both (resumed across versions), today's wins
        for key in sorted(keys, key=lambda k: current_name(k) == k):
            by_step: dict[int, tuple[int, float]] = {}
            for m in self.client.get_metric_history(info.run_id, key):
                # a resumed run may log an iteration twice: the later value wins
                if m.step not in by_step or m.timestamp >= by_step[m.step][0]:
                    by_step[m.step] = (m.timestamp, m.value)
            values = pd.Series({s: v for s, (_, v) in by_step.items()}, dtype=float)
            name = current_name(key)
            series[name] = values.combine_first(series[name]) if name in series else values
        frame = pd.DataFrame(series).sort_index()
        frame = frame[frame["iteration"].notna()] if "iteration" in frame else frame.iloc[0:0]
        frame.index.name = "env_steps"
        frame = frame.reset_index()
        frame["iteration"] = frame["iteration"].astype(int)
        frame["env_steps"] = frame["env_steps"].astype(int)
        ident = {"run_id": info.run_id, "run_name": info.run_name, "env": tags.get("env"),
                 "method": tags.get("method"), "seed": int(tags.get("seed", -1)),
                 "variant": tags.get("variant") or tags.get("method")}
        ident.update({k: parse_value(r.data.params.get(SWEPT_PREFIX + k)) for k in self.swept_keys})
        ident.update({k: parse_value(r.data.params.get(k)) for k in self.data_keys})
        return frame.assign(**ident)

    @cached_property
    def runs(self) -> pd.DataFrame:
        hist = self.history
        last = hist.sort_values(["run_id", "iteration"]).groupby("run_id", sort=False).tail(1).set_index("run_id")
        metrics = [c for c in hist.columns if "/" in c]
        rows = []
        for r in self.mlflow_runs:
            info, tags, params = r.info, r.data.tags, r.data.params
            row: dict[str, Any] = {
                "run_id": info.run_id, "run_name": info.run_name, "experiment_id": info.experiment_id,
                "status": info.status, "env": tags.get("env"), "method": tags.get("method"),
                "seed": int(tags.get("seed", -1)), "variant": tags.get("variant") or tags.get("method"),
                "preset": tags.get("preset"), "sweep": tags.get("sweep"),
                "parent_run_id": tags.get("mlflow.parentRunId"),
                # the code that made it: the commit and whether its checkout had uncommitted changes
                "commit": tags.get(COMMIT_TAG), "git_dirty": tags.get(DIRTY_TAG),
                **{col: tags.get(tag) for col, tag in SOURCE_TAGS.items()},
                "swept": ",".join(k[len(SWEPT_PREFIX):] for k in sorted(params) if k.startswith(SWEPT_PREFIX)),
            }
            row.update({k: parse_value(params.get(k)) for k in PARAMS_OF_INTEREST})
            row.update({k: parse_value(params.get(SWEPT_PREFIX + k)) for k in self.swept_keys
                        if k not in PARAMS_OF_INTEREST})
            row.update({k: parse_value(params.get(k)) for k in self.data_keys})
            n = int((hist["run_id"] == info.run_id).sum())
            row["iterations"] = n
            row["env_steps"] = int(last.at[info.run_id, "env_steps"]) if n else 0
            row.update({m: (last.at[info.run_id, m] if n else float("nan")) for m in metrics})
            logged = current_names(r.data.metrics)
            row.update({name: logged.get(key, float("nan")) for key, name in ONCE.items()})
            row.update({k: v for k, v in logged.items()
                        if (k.startswith(ONCE_PREFIX) and k not in ONCE) or k in ONCE_TIMES})
            rows.append(row)
        frame = pd.DataFrame(rows)
        for k in NUMERIC_PARAMS:  # a family without the key (one without heads) gets <NA>, never None
            if k in frame:
                frame[k] = pd.to_numeric(frame[k], errors="coerce").astype("Int64")
        return frame

    # ----- artifacts ---------------------------------------------------------------------------------
    def assignment(self, run_id: str) -> pd.DataFrame | None:
        """The run's last assignment table (member, <param name>, head0..), or None if it logged none."""
        return self._last_table(run_id, "assignment", _ASSIGNMENT)

    def selection(self, run_id: str) -> pd.DataFrame | None:
        """The run's last test-time head selection table (``selection/iter_NNN.csv``: group, param, member,
        head, steps, fraction, nearest_train_param, assigned, nearest_share), or None if it logged none."""
        return self._last_table(run_id, "selection", _SELECTION)

    def _last_table(self, run_id: str, folder: str, pattern: re.Pattern) -> pd.DataFrame | None:
        """The run's ``folder/iter_NNN.csv`` of the highest iteration, or None if it logged none."""
        found = [(int(m.group(1)), a.path) for a in self.client.list_artifacts(run_id, folder)
                 if (m := pattern.match(a.path))]
        if not found:
            return None
        with tempfile.TemporaryDirectory() as d:
            return pd.read_csv(self._download(run_id, max(found)[1], d))

    def model(self, run_id: str):
        """The run's final dynamics model (``model/model.pt``, any family's), or None if it has none."""
        from tmcl.experiment import load_model

        # not list_artifacts(run_id, "model"): "model" is also the run's MLflow model, which MLflow 3.18's
        # client then looks up in the default tracking store instead of this one
        if "model" not in {a.path for a in self.client.list_artifacts(run_id)}:
            return None
        with tempfile.TemporaryDirectory() as d:
            try:
                path = self._download(run_id, "model/model.pt", d)
            except Exception:  # noqa: BLE001 - MLflow raises its own kinds for a missing file
                return None
            return load_model(path)

    def _download(self, run_id: str, path: str, dst: str) -> str:
        import mlflow

        # MLflow draws a progress bar per file on stderr; the report prints its own steps
        old = os.environ.get("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR")
        os.environ["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"] = "false"
        # a file under a run's MLflow model ("model/...") is looked up through the *default* tracking store
        # (MLflow 3.18's logged-model artifact repository): made this store for the download, or a sweep's
        # report, after the sweep's own mlflow server ended, waited minutes on that server's retries
        from workers.infra.tracking import mlflow_uri

        default = mlflow.get_tracking_uri()
        mlflow.set_tracking_uri(mlflow_uri(self.tracking_uri))
        try:
            return self.client.download_artifacts(run_id, path, dst)
        finally:
            mlflow.set_tracking_uri(default)
            if old is None:
                del os.environ["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"]
            else:
                os.environ["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"] = old

    # ----- where to browse them ----------------------------------------------------------------------
    def run_url(self, run_id: str) -> str | None:
        """The MLflow UI page of a run on an http(s) server; None for a local store."""
        if not self.tracking_uri.startswith(("http://", "https://")):
            return None
        from workers.infra.tracking import runs_page, without_userinfo

        return runs_page(without_userinfo(self.tracking_uri), self.run(run_id).info.experiment_id, run_id)

    @property
    def ui_command(self) -> str | None:
        """How to browse a local store; None for a server (its pages are linked instead)."""
        if self.tracking_uri.startswith(("http://", "https://")):
            return None
        from workers.infra.tracking import masked

        return f"mlflow ui --backend-store-uri {masked(self.tracking_uri)}"

    def log_report(self, folder: str | Path, run_id: str, artifact_path: str = "report") -> None:
        """Every file in ``folder`` as artifacts of run ``run_id`` of this store (through the client: there
        is no active run in this process)."""
        self.client.log_artifacts(run_id, str(folder), artifact_path)


def parse_value(s: str | None) -> Any:
    """A logged param back to a number, bool or None where it was one (params are strings)."""
    if s is None:
        return None
    for cast in (int, float):
        try:
            return cast(s)
        except ValueError:
            pass
    return {"True": True, "False": False, "None": None}.get(s, s)


# ----- selecting runs -----------------------------------------------------------------------------
def select(
    tracking_uri: str | None = None,
    experiment: str | None = None,
    sweep: str | None = None,
    run_ids: Sequence[str] | None = None,
) -> RunSet:
    """The runs of an experiment (by name), of a sweep (its parent run id), or a list of run ids.

    An experiment or a sweep gives its finished experiment runs (a sweep's parent run is not one; runs
    still going or failed are listed in ``skipped``); run ids give exactly those runs. Raises
    :class:`SelectionError` for an unknown experiment or run id and for an empty selection."""
    import mlflow
    from mlflow.exceptions import MlflowException

    from workers.infra.tracking import masked, mlflow_uri, resolve_uri

    if sum(x is not None for x in (experiment, sweep, run_ids)) != 1:
        raise SelectionError("select the runs one way: an experiment name, a sweep's parent run id, or run ids")
    uri = resolve_uri(tracking_uri)
    _check_store(uri)
    client = mlflow.MlflowClient(mlflow_uri(uri))
    shown = masked(uri)

    def get_run(run_id: str):
        try:
            run = client.get_run(run_id)
        except MlflowException:
            run = None
        if run is None or run.info.lifecycle_stage != "active":
            raise SelectionError(f"no run with id {run_id!r} in {shown}") from None
        return run

    parent = None
    if experiment is not None:
        exp = client.get_experiment_by_name(experiment)
        if exp is None:
            names = ", ".join(e.name for e in client.search_experiments()) or "none"
            raise SelectionError(f"no MLflow experiment named {experiment!r} in {shown} (experiments there: {names})")
        found, label = _search(client, [exp.experiment_id]), experiment
        where = f"experiment {experiment!r}"
    elif sweep is not None:
        parent = get_run(sweep)
        if "method" in parent.data.tags or "sweep" not in parent.data.tags:
            raise SelectionError(f"run {sweep} is not a sweep's parent run: select it with --runs {sweep}")
        found = _search(client, [parent.info.experiment_id], f"tags.`mlflow.parentRunId` = '{sweep}'")
        label, where = parent.data.tags["sweep"], f"sweep {parent.data.tags['sweep']!r} (parent run {sweep})"
    else:
        ids = [i.strip() for i in run_ids if i.strip()]
        if not ids:
            raise SelectionError("no run ids given: pass --runs ID[,ID...]")
        found, label, where = [get_run(i) for i in dict.fromkeys(ids)], "runs", "the run ids given"
        for r in found:
            if "method" not in r.data.tags:
                hint = f": it is a sweep's parent run, select it with --sweep {r.info.run_id}" if "sweep" in r.data.tags else ""
                raise SelectionError(f"run {r.info.run_id} is not a tmcl experiment run (no 'method' tag){hint}")
    runs = [r for r in found if "method" in r.data.tags]
    skipped = []
    if run_ids is None:
        skipped = [f"{r.info.run_name} ({r.info.status})" for r in runs if r.info.status != "FINISHED"]
        runs = [r for r in runs if r.info.status == "FINISHED"]
    runs.sort(key=lambda r: (r.data.tags.get("env", ""), r.data.tags.get("method", ""), r.info.run_name))
    if not runs:
        extra = f"; not finished: {', '.join(skipped)}" if skipped else ""
        raise SelectionError(f"{where} in {shown} has no finished tmcl runs{extra}")
    rs = RunSet(uri, label, "experiment" if experiment else "sweep" if sweep else "runs", runs, parent, skipped)
    empty = [r.info.run_name for r in runs if "iteration" not in r.data.metrics]
    if empty:
        raise SelectionError(f"run(s) {', '.join(empty)} logged no iteration: nothing to report")
    return rs


def _search(client, experiment_ids: list[str], filter_string: str = "") -> list:
    runs, token = [], None
    while True:
        page = client.search_runs(experiment_ids, filter_string, max_results=1000, page_token=token)
        runs += list(page)
        token = page.token
        if not token:
            return runs


def _check_store(uri: str) -> None:
    """Reading must not create: MLflow makes a new, empty SQLite store at a path that has none."""
    from workers.infra.tracking import TrackingError, check_reachable, masked

    if uri.startswith("sqlite:///"):
        path = Path(uri[len("sqlite:///"):])
        if not path.is_file():
            raise TrackingError(f"no MLflow store at {path} (from --tracking-uri {masked(uri)}): pass the store "
                                "the runs were tracked in")
    else:
        check_reachable(uri)


# ----- a report's own CSV files (the store gone) ---------------------------------------------------
SHARED_CONFIGS = "configs_shared.csv"  # the keys all runs share, with their value (configs.csv: those that differ)


@dataclass
class CsvRunSet:
    """The runs of an earlier report, rebuilt from the CSV files it wrote beside report.html: ``history.csv``
    and ``runs.csv`` are the two frames as :class:`RunSet` made them, ``configs.csv`` the config keys whose
    value differs between runs, and the keys all runs share come from ``configs_shared.csv`` (reports
    before it: the table of them in report.html). What needs the store's artifacts (assignment tables,
    models) is not there: ``has_artifacts`` is False. Made by :func:`from_csv`."""

    folder: Path
    label: str
    tracking_uri: str  # the store the runs were read from by the report that wrote the CSVs ("" if unknown)
    history: pd.DataFrame
    runs: pd.DataFrame
    configs: dict[str, dict[str, str]]  # run id -> the flat config as logged (strings)
    source: str = "csv"
    parent: Any | None = None
    skipped: list[str] = field(default_factory=list)
    has_artifacts = False
    ui_command = None

    @property
    def run_ids(self) -> list[str]:
        return list(self.runs["run_id"])

    def params(self, run_id: str) -> dict[str, str]:
        return dict(self.configs[run_id])

    def assignment(self, run_id: str) -> None:
        return None

    def selection(self, run_id: str) -> None:
        return None

    def model(self, run_id: str) -> None:
        return None

    def run_url(self, run_id: str) -> None:
        return None


def from_csv(folder: str | Path) -> CsvRunSet:
    """The frames of the report in ``folder`` (see :class:`CsvRunSet`), metric names as this version names
    them; raises :class:`SelectionError` where a file is missing."""
    import html as _html

    folder = Path(folder)
    missing = [f for f in ("history.csv", "runs.csv", "configs.csv") if not (folder / f).is_file()]
    if missing:
        raise SelectionError(f"{folder} has no {', '.join(missing)}: not a folder `tmcl report` wrote")
    history = pd.read_csv(folder / "history.csv")
    runs = pd.read_csv(folder / "runs.csv")
    history.columns = [current_name(c) for c in history.columns]
    runs.columns = [current_name(c) for c in runs.columns]
    page = (folder / "report.html").read_text() if (folder / "report.html").is_file() else ""
    if (folder / SHARED_CONFIGS).is_file():
        shared = pd.read_csv(folder / SHARED_CONFIGS, dtype=str, keep_default_na=False)
        common = dict(zip(shared["key"], shared["value"], strict=True))
    else:  # an older report: the table in its <details> (pandas' to_html: one <td>key</td><td>value</td> a row)
        part = page.split("The keys all runs share</summary>", 1)[1].split("</table>", 1)[0] if page else ""
        common = {_html.unescape(k): _html.unescape(v)
                  for k, v in re.findall(r"<td>(.*?)</td>\s*<td>(.*?)</td>", part, flags=re.S)}
    diff = pd.read_csv(folder / "configs.csv", dtype=str, keep_default_na=False).set_index("run")
    ids = dict(zip(runs["run_name"], runs["run_id"], strict=True))
    configs = {ids[name]: {**common, **{k: v for k, v in row.items() if v != "–"}} for name, row in diff.iterrows()}
    if set(configs) != set(runs["run_id"]):
        raise SelectionError(f"{folder}/configs.csv and runs.csv name different runs")
    # the data keys in both frames, as select() makes them (older reports' CSVs left the unswept ones out)
    for k in DATA_KEYS:
        values = {rid: parse_value(c.get(k)) for rid, c in configs.items()}
        for frame in (runs, history):
            if k not in frame and any(v is not None for v in values.values()):
                frame[k] = frame["run_id"].map(values)
    after = "git_dirty"
    for col in SOURCE_TAGS:  # older reports' runs.csv lacks them: unknown here, not absent from the runs
        if col not in runs:
            at = list(runs.columns).index(after) + 1 if after in runs else len(runs.columns)
            runs.insert(at, col, pd.Series([None] * len(runs), dtype=object))
        after = col
    for k in NUMERIC_PARAMS:
        if k in runs:
            runs[k] = pd.to_numeric(runs[k], errors="coerce").astype("Int64")
    for col in ("seed", "iteration", "env_steps"):
        if col in history:
            history[col] = history[col].astype(int)
    found = re.search(r"<h1>T-MCL report: (.*?)</h1>", page)
    uri = re.search(r"tracking URI <code>(.*?)</code>", page)
    return CsvRunSet(folder, _html.unescape(found.group(1)) if found else folder.name,
                     _html.unescape(uri.group(1)) if uri else "", history, runs, configs)
