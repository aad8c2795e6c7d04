"""The store checked before a run writes to it: its name rules, its SQLite file, its server reachable, verified
and writable.
"""

from __future__ import annotations

import os
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

from workers.errors import TrackingError
from workers.infra.tracking.failures import unauthorized, write_refusal
from workers.infra.tracking.sources import basic_auth
from workers.infra.tracking.ui import EXPERIMENT_KIND_TAG, MODEL_TRAINING
from workers.infra.tracking.uris import (
    DATABASE_PORTS,
    DEFAULT_URI,
    SUPPORTED,
    masked,
    sqlite_path,
    without_userinfo,
)


def check_names(experiment: str | None, registered_model: str | None = None) -> None:
    """An experiment or registered-model name MLflow would refuse, refused now (with MLflow's own rules)
    rather than when the run starts or, for the model, after its last iteration; and one holding a control
    character (a newline, a tab, \\x00-\\x1f, \\x7f), which MLflow takes."""
    from mlflow.exceptions import MlflowException
    from mlflow.utils.validation import _validate_experiment_name, _validate_model_name

    for flag, name in (("--experiment", experiment), ("--register-model", registered_model)):
        bad = [c for c in name or "" if ord(c) < 0x20 or ord(c) == 0x7F]
        if bad:
            raise TrackingError(f"{flag} {name!r}: holds a control character ({bad[0]!r}): give a name of printable "
                                "characters")
    try:
        if experiment is not None:
            _validate_experiment_name(experiment)
    except MlflowException as e:
        raise TrackingError(f"--experiment {experiment!r}: {e.message}") from None
    try:
        if registered_model is not None:
            _validate_model_name(registered_model)
    except MlflowException as e:
        raise TrackingError(f"--register-model {registered_model!r}: {e.message}") from None


SQLITE_HEADER = b"SQLite format 3\x00"


def check_sqlite_file(path: Path, shown: str) -> None:
    """A SQLite store is a regular file holding a database (or an empty file, which SQLite makes one), or
    does not exist yet: anything else (a text file, a FIFO, a directory) is refused without opening it."""
    import stat

    try:
        st = path.stat()
    except FileNotFoundError:
        return
    except OSError as e:
        raise TrackingError(f"cannot read the MLflow store {shown}: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        kind = "a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode) else "not a regular file"
        raise TrackingError(f"the MLflow store {shown} is {kind}: a SQLite store is a database file; pass another "
                            "--tracking-uri")
    if st.st_size:
        with open(path, "rb") as f:
            head = f.read(len(SQLITE_HEADER))
        if head != SQLITE_HEADER:
            raise TrackingError(f"the MLflow store {shown} is not a SQLite database ({path} starts with {head[:8]!r}): "
                                "pass the store's database file, or a path where a new one can be made")


def check_not_deleted(uri: str, experiment: str | None = None, run_id: str | None = None) -> None:
    """Refuse an experiment or run that is in MLflow's trash (deleted, not yet purged), before anything
    starts: MLflow would only refuse it when the run starts. A store that does not exist yet holds none."""
    import mlflow

    if uri.startswith("sqlite:///") and not sqlite_path(uri).is_file():
        return
    client = mlflow.MlflowClient(uri)  # only reads (no lock file, no journal mode set: nothing written)
    if experiment is not None:
        try:
            exp = client.get_experiment_by_name(experiment)
        except Exception as e:  # noqa: BLE001 - a server's refusal (no permission to read it): one line
            refusal = write_refusal(e, uri, experiment)
            if refusal is None:
                raise
            raise TrackingError(refusal) from None
        if exp is not None and exp.lifecycle_stage == "deleted":
            raise TrackingError(f"the MLflow experiment {experiment!r} is deleted (in MLflow's trash): restore it "
                                f"(`mlflow experiments restore --experiment-id {exp.experiment_id}`) or pick another "
                                "--experiment")
    if run_id is not None:
        try:
            run = client.get_run(run_id)
        except Exception:  # noqa: BLE001 - a missing run: the caller says what it needs
            return
        if run.info.lifecycle_stage == "deleted":
            raise TrackingError(f"MLflow run {run_id} is deleted (in MLflow's trash): restore it (`mlflow runs "
                                f"restore --run-id {run_id}`) to resume it")


class _SameHostRedirects(urllib.request.HTTPRedirectHandler):
    """Redirects followed as urllib does, but the credentials (``Authorization``) only to the same host and
    port: urllib's own handler sends them on to wherever the server points."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):
        new = super().redirect_request(req, fp, code, msg, headers, newurl)
        if new is not None and urllib.parse.urlsplit(newurl).netloc != urllib.parse.urlsplit(req.full_url).netloc:
            for key in [k for k in new.headers if k.lower() == "authorization"]:
                del new.headers[key]
            new.unredirected_hdrs.pop("Authorization", None)
        return new


# MLflow's client settings of how it verifies an HTTPS server: the CA certificate(s) to trust (a file), or
# no verification at all; the platform's own requests to the server verify it the same way
CERT_PATH_ENV, INSECURE_TLS_ENV = "MLFLOW_TRACKING_SERVER_CERT_PATH", "MLFLOW_TRACKING_INSECURE_TLS"


def tls_context():
    """The TLS context of the platform's own requests to an HTTPS tracking server, as MLflow's client verifies
    it: against the CA file ``MLFLOW_TRACKING_SERVER_CERT_PATH`` names, else the system's CAs; none with
    ``MLFLOW_TRACKING_INSECURE_TLS=true``. A CA file that cannot be read is refused (TrackingError)."""
    import ssl

    if os.environ.get(INSECURE_TLS_ENV, "").lower() == "true":
        return ssl._create_unverified_context()  # noqa: S323 - what the user asked MLflow for, asked here too
    cafile = os.environ.get(CERT_PATH_ENV) or None
    try:
        return ssl.create_default_context(cafile=cafile)
    except (OSError, ssl.SSLError) as e:
        raise TrackingError(f"{CERT_PATH_ENV}={cafile}: not a CA certificate file that can be read "
                            f"({getattr(e, 'strerror', None) or e}): give the PEM file of the server's CA (a cloud "
                            "cluster's: the one `docker/aws/setup.py up` wrote)") from None


def tls_refusal(uri: str, e: BaseException) -> str | None:
    """The one line for a request that failed because the server's certificate did not verify (None: some
    other failure): what did not verify, against what, and the fix."""
    import ssl

    reason = getattr(e, "reason", e)
    if not isinstance(reason, ssl.SSLCertVerificationError):
        return None
    cafile = os.environ.get(CERT_PATH_ENV)
    against = f"the CA in {CERT_PATH_ENV}={cafile}" if cafile else f"the system's CAs ({CERT_PATH_ENV} is unset)"
    return (f"the MLflow server at {masked(uri)} presented a TLS certificate that does not verify against {against} "
            f"({reason.verify_message or reason.reason}): set {CERT_PATH_ENV} to its CA's certificate (a cloud "
            "cluster's: the file `docker/aws/setup.py up` wrote, docs/cluster.md) and use a host name the "
            "certificate holds")


def _api_call(uri: str, endpoint: str, timeout: float, data: bytes | None = None) -> None:
    """One call to the REST API of the server at ``uri`` (a GET, or a JSON POST of ``data``), its user info
    sent as basic auth, never as part of the host, and never to another host that the server redirects to
    (``_SameHostRedirects``); an HTTPS server verified as MLflow's client verifies it (``tls_context``);
    urllib's HTTPError and URLError as they come."""
    request = urllib.request.Request(f"{without_userinfo(uri).rstrip('/')}/api/2.0/mlflow/{endpoint}", data=data,
                                     method="POST" if data is not None else "GET",
                                     headers={"Content-Type": "application/json"} if data is not None else {})
    auth = basic_auth(uri)
    if auth is not None:
        request.add_header("Authorization", auth)
    handlers = [_SameHostRedirects]
    if uri.startswith("https://"):
        handlers.append(urllib.request.HTTPSHandler(context=tls_context()))
    with urllib.request.build_opener(*handlers).open(request, timeout=timeout) as resp:
        resp.read()


def _post_probe(uri: str, timeout: float = 10.0) -> None:
    """A POST-only endpoint that writes nothing (runs/search over no experiment), sent as the client sends its
    writes; an HTTP error is raised as MLflow's client raises it ("failed with error code N"), for
    ``write_refusal``. Redirects followed as urllib does: a 302 turns the POST into a GET, which the server
    answers 405."""
    import json

    from mlflow.exceptions import MlflowException

    body = json.dumps({"experiment_ids": [], "max_results": 1}).encode()
    try:
        _api_call(uri, "runs/search", timeout, data=body)
    except urllib.error.HTTPError as e:
        if e.code in (401, 403, 405) or e.code >= 500:
            raise MlflowException(f"API request to endpoint /api/2.0/mlflow/runs/search failed with error code "
                                  f"{e.code} != 200") from None
    except (urllib.error.URLError, OSError, ValueError):
        pass  # not an answer: check_reachable has spoken of the server's reachability


def check_writable(uri: str, experiment: str) -> None:
    """An HTTP(S) server's first write tried before anything exists (no run directory, no Ray), where the
    experiment exists: its kind tag set again (the permission a run's creation needs: a user without it on
    someone else's experiment); a refusal is one line (``write_refusal``). A missing experiment is not made
    here (a refused command leaves nothing behind): its creation's refusal is turned into the same line, and
    the run directory removed, by ``workers.runtime.commands.train``. Other stores: ``check_reachable`` wrote already."""
    if not uri.startswith(("http://", "https://")):
        return
    import mlflow

    client = mlflow.MlflowClient(uri)
    try:
        exp = client.get_experiment_by_name(experiment)
        if exp is not None:
            client.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, MODEL_TRAINING)
        else:
            _post_probe(uri)  # a POST that writes nothing: a redirect (turned into a GET) answers 405
    except Exception as e:  # noqa: BLE001 - MLflow raises its own kinds; only a server's answer is refused here
        refusal = write_refusal(e, uri, experiment)
        if refusal is None:
            raise
        raise TrackingError(refusal) from None


def check_reachable(uri: str, timeout: float = 5.0) -> None:
    """Fail fast, before any compute, when the store cannot be reached or written: an HTTP(S) server that does
    not answer an API call, a database server that accepts no connection within ``timeout``, an SQLite or
    file store in a directory that cannot be written, a scheme the platform does not support. Messages show
    the URI with its password masked."""
    shown = masked(uri)
    scheme = uri.split("://", 1)[0].split("+", 1)[0].lower() if "://" in uri else ""
    if uri.startswith(("http://", "https://")):
        # an API call, not /health: MLflow exempts /health from its host check, so only a real endpoint
        # shows a server that would answer every logging call with 403 Invalid Host header
        # user info in the URI: sent as basic auth, never as part of the host, and never to another host
        # that the server redirects to
        try:
            _api_call(uri, "experiments/search?max_results=1", timeout)
        except urllib.error.HTTPError as e:
            body = e.read().decode(errors="replace")[:300].strip()
            if e.code == 403:
                raise TrackingError(
                    f"the MLflow server at {shown} refused this client (403: {body or e.reason}). A server that "
                    "checks Host headers (MLflow 3's default: localhost and private IPs) must be started with "
                    f"--allowed-hosts naming the host in this URI as clients send it, port included "
                    f"({urllib.parse.urlsplit(uri).netloc.rpartition('@')[2]}; for docker/tracking.yaml: add it to "
                    "TMCL_MLFLOW_ALLOWED_HOSTS in docker/.env and restart the server)"
                ) from None
            if e.code == 401:
                raise TrackingError(unauthorized(uri)) from None
            raise TrackingError(f"the MLflow server at {shown} answered {e.code}: {body}") from None
        except (urllib.error.URLError, OSError, ValueError) as e:
            refusal = tls_refusal(uri, e)
            if refusal is not None:
                raise TrackingError(refusal) from None
            reason = getattr(e, "reason", e)
            raise TrackingError(
                f"cannot reach the MLflow tracking server at {shown} ({reason}). Start it (e.g. "
                f"`mlflow server --host 127.0.0.1 --port 5000`), or pass another --tracking-uri "
                f"(e.g. {DEFAULT_URI} for a local store)"
            ) from None
    elif uri.startswith("sqlite:///"):
        path = sqlite_path(uri)
        parent = path.parent
        if not parent.is_dir() or not os.access(parent, os.W_OK):
            raise TrackingError(f"cannot write the MLflow store {shown}: {parent} is not a writable directory")
        check_sqlite_file(path, shown)
        check_sqlite_writable(path, shown)
    elif scheme in DATABASE_PORTS:
        import socket

        parts = urllib.parse.urlsplit(uri)
        try:
            host, port = parts.hostname, parts.port or DATABASE_PORTS[scheme]
        except ValueError as e:
            raise TrackingError(f"--tracking-uri {shown}: {e}") from None
        if not host:
            raise TrackingError(f"--tracking-uri {shown} names no database host (e.g. {scheme}://user@127.0.0.1/mlflow)")
        try:
            with socket.create_connection((host, port), timeout=timeout):
                pass
        except OSError as e:
            raise TrackingError(
                f"no {scheme} server answers at {host}:{port} for the tracking store {shown} "
                f"({e.strerror or e}, within {timeout:g} s): start it, or pass another --tracking-uri"
            ) from None
    elif uri.startswith("file:") or "://" not in uri:
        if os.environ.get("MLFLOW_ALLOW_FILE_STORE", "").lower() != "true":
            raise TrackingError(
                f"{uri} is a file store, which MLflow 3 refuses by default: use {DEFAULT_URI} or an "
                "http:// server, or set MLFLOW_ALLOW_FILE_STORE=true"
            )
    else:
        raise TrackingError(f"--tracking-uri {shown}: the scheme {scheme or uri.split(':', 1)[0]}:// is not "
                            f"supported; use one of {SUPPORTED}")


def check_sqlite_writable(path: Path, shown: str) -> None:
    """The SQLite store ``path``, its journal and ``open_client``'s lock beside it can be written: a file
    made and removed in its directory (os.access says yes to root where nothing can be made, as in /proc),
    the database and an existing lock opened for writing (neither changed). TrackingError, one line."""
    import tempfile

    fix = "pick a --tracking-uri in a directory you can write"
    try:
        fd, probe = tempfile.mkstemp(dir=path.parent, prefix=".tmcl-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise TrackingError(f"cannot write the MLflow store {shown}: {path.parent} takes no new file "
                            f"({e.strerror or e}; SQLite writes its journal there): {fix}") from None
    for f in (path, Path(f"{path}.tmcl-init.lock")):
        try:
            fd = os.open(f, os.O_RDWR)
        except FileNotFoundError:
            continue
        except OSError as e:
            raise TrackingError(f"cannot write the MLflow store {shown}: {f} cannot be opened for writing "
                                f"({e.strerror or e}): {fix}, or make it writable") from None
        os.close(fd)
