"""What went wrong with a store, told from the exception a tracking call raised, in the one line a command stops
with.
"""

from __future__ import annotations

import os
import re
import urllib.error
import urllib.parse
import urllib.request

from workers.errors import TrackingError
from workers.infra.tracking.sources import ANY_PASSWORD_ENV, PASSWORD_FILE_ENV, basic_auth
from workers.infra.tracking.uris import masked


def unreachable(e: BaseException | None) -> bool:
    """Whether ``e`` is a tracking request that failed for want of an answer (refused, reset or timed out,
    after MLflow's client retried it): the cause MLflow wraps, found through the exception's chain."""
    import requests

    lost = (requests.exceptions.ConnectionError, requests.exceptions.Timeout, requests.exceptions.RetryError,
            ConnectionError, TimeoutError)
    return any(isinstance(x, lost) for x in _chain(e))


def _chain(e: BaseException | None):
    """``e`` and the exceptions behind it, as Python shows the chain: the cause, else the context unless
    it was raised over with ``from None`` (the run directory's own DiskFullError over its ENOSPC names
    that disk, not the store's)."""
    seen: set[int] = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        yield e
        e = e.__cause__ or (None if e.__suppress_context__ else e.__context__)


def store_fault(e: BaseException | None) -> str | None:
    """What went wrong with a local store under a run, found through the exception's chain: "locked" (SQLite:
    another process held the database past the wait), "full" (no space for the database or the artifacts),
    "io" (a disk I/O error); None for anything else."""
    import errno

    for x in _chain(e):
        text = str(x).lower()
        if isinstance(x, OSError) and x.errno in (errno.ENOSPC, errno.EDQUOT):
            return "full"
        if type(x).__name__ == "OperationalError" or "sqlite" in type(x).__module__:
            if "database is locked" in text:
                return "locked"
            if "database or disk is full" in text:
                return "full"
            if "disk i/o error" in text:
                return "io"
    return None


def store_fault_error(kind: str, uri: str, run_dir, resume: str) -> TrackingError:
    """The one line a run that its store failed under stops with: the cause, what is kept, how to go on."""
    why = {"locked": (f"the MLflow store {masked(uri)} stayed locked by another process past SQLite's wait",
                      "the other process lets go of it (or, for runs at once, serve the store with `mlflow server`)"),
           "full": (f"no space left for the MLflow store {masked(uri)} (its database or artifacts)",
                    "space is free there again"),
           "io": (f"a disk I/O error under the MLflow store {masked(uri)}", "the disk is sound again")}[kind]
    return TrackingError(f"{why[0]}; the run stopped, its last checkpoint in {run_dir} and the MLflow run RUNNING: "
                         f"once {why[1]}, `{resume}` completes it")


def outage_error(uri: str, run_dir, resume: str, what: str = "run") -> TrackingError:
    """What a run (``what="sweep"``: a sweep's driver) that lost its tracking server for longer than MLflow's
    retries says as it stops."""
    import os

    retries = os.environ.get("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "7")
    kept = (f"the run stopped, its last checkpoint in {run_dir}" if what == "run"
            else f"the sweep stopped, its state and its trials' checkpoints in {run_dir}")
    runs = "the MLflow run stays" if what == "run" else "its MLflow runs stay"
    return TrackingError(
        f"the tracking server {masked(uri)} did not answer for longer than MLflow's client retries "
        f"(MLFLOW_HTTP_REQUEST_MAX_RETRIES={retries}, MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR raise the wait); {kept}: "
        f"once the server answers again, `{resume}` completes it ({runs} RUNNING until then)")


def unauthorized(uri: str) -> str:
    """What a 401 from the server at ``uri`` means: the credentials given (the URI's user info, else
    MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD) refused, or none given; one line with the fix."""
    shown = masked(uri)
    if basic_auth(uri) is None:
        return (f"the MLflow server at {shown} needs credentials (401): give the user in the URI "
                f"(http://USER@host:port) and the password in {PASSWORD_FILE_ENV} (a file) or {ANY_PASSWORD_ENV}, "
                "or set MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD")
    parts = urllib.parse.urlsplit(uri)
    user = urllib.parse.unquote(parts.username) if parts.username is not None else \
        os.environ.get("MLFLOW_TRACKING_USERNAME")
    return (f"the MLflow server at {shown} refused the credentials given for user {user or ''!r} (401): check the "
            f"password ({PASSWORD_FILE_ENV}, {ANY_PASSWORD_ENV}, MLFLOW_TRACKING_PASSWORD or the URI's) and the "
            "user name")


def http_status(e: BaseException) -> int | None:
    """The HTTP status an MLflow client call failed with, where it says (a JSON error's code mapped as MLflow
    maps it, or a non-JSON answer's "failed with error code N"), along the exception's chain; else None."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        found = re.search(r"failed with error code (\d{3})", str(e))
        if found:
            return int(found.group(1))
        code = getattr(e, "error_code", None)
        if code is not None and hasattr(e, "get_http_status_code") and type(e).__name__ == "RestException":
            return int(e.get_http_status_code())
        e = e.__cause__ or e.__context__
    return None


def write_refusal(e: BaseException, uri: str, experiment: str) -> str | None:
    """What a server's answer to a write means, one line with what to do (None: not a server's refusal):
    401 (credentials), 403 (no permission on the experiment), 405 (a redirect turned the POST into a GET),
    5xx (the server failed)."""
    status, shown = http_status(e), masked(uri)
    if status is None:
        return None
    if status == 401:
        return unauthorized(uri)
    if status == 403:
        parts = urllib.parse.urlsplit(uri)
        user = urllib.parse.unquote(parts.username) if parts.username else os.environ.get("MLFLOW_TRACKING_USERNAME")
        who = f"user {user!r}" if user else "this client"
        return (f"the MLflow server at {shown} refused {who} permission on experiment {experiment!r} (403): ask its "
                "admin for EDIT permission on that experiment (MLflow's basic-auth app: experiment permissions), or "
                "pick an experiment of your own with --experiment NAME")
    if status == 405:
        return (f"the MLflow server at {shown} answered a write with 405 (method not allowed): the address redirects, "
                "and a redirected POST arrives as a GET: the server redirects: use its final address as --tracking-uri")
    if status >= 500:
        return (f"the MLflow server at {shown} failed on a write ({status}): see its log; nothing was created; try "
                "again once it answers")
    return f"the MLflow server at {shown} refused a write ({status}): {str(e).splitlines()[0][:200]}"
