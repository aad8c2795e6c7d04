"""A tracking URI as text: which schemes the platform takes, and the URI shown or passed on without its secrets.
"""

from __future__ import annotations

import os
import re
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

from workers.errors import TrackingError

DEFAULT_URI = "sqlite:///mlflow.db"


# the database schemes MLflow's SQLAlchemy store takes (a +driver suffix allowed) and their default ports
DATABASE_PORTS = {"postgresql": 5432, "mysql": 3306, "mssql": 1433}


SUPPORTED = "http://, https://, sqlite:///, file: (with MLFLOW_ALLOW_FILE_STORE=true), postgresql://, mysql://, mssql://"


def check_uri(uri: str, where: str = "--tracking-uri") -> None:
    """Refuse a URI that does not parse (``http://[::1``, a port that is not a number) with one line."""
    try:
        parts = urllib.parse.urlsplit(uri)
        parts.port  # noqa: B018 - parses the port: ValueError for one out of range or not a number
    except ValueError as e:
        raise TrackingError(f"{where} {masked(uri)}: not a valid URI ({e}); e.g. {DEFAULT_URI} or "
                            "http://127.0.0.1:5000") from None


# query parameters whose values are secrets (a database URI's ?password=, a presigned URL's signature)
SECRET_PARAMS = re.compile(r"pass|pwd|secret|token|key|auth|credential|signature|sig$", re.I)


def masked(uri: str) -> str:
    """``uri`` as every message, tag, summary and report shows it: the password of its user info and the
    values of secret-looking query parameters (``SECRET_PARAMS``) replaced by ``***``. A string that does
    not parse as a URI shows its scheme alone."""
    try:
        parts = urllib.parse.urlsplit(uri)
    except ValueError:
        return uri.split("://", 1)[0] + "://***" if "://" in uri else "***"
    netloc = parts.netloc
    if "@" in netloc:
        userinfo, _, host = netloc.rpartition("@")
        user, sep, _ = userinfo.partition(":")
        netloc = f"{user}{':***' if sep else ''}@{host}"
    query = parts.query
    if query:
        pairs = urllib.parse.parse_qsl(query, keep_blank_values=True)
        if any(SECRET_PARAMS.search(k) for k, _ in pairs):
            query = "&".join(f"{k}=***" if SECRET_PARAMS.search(k) else f"{k}={v}" for k, v in pairs)
    out = uri  # edited in place: urlunsplit would drop the empty host of sqlite:///...
    if netloc != parts.netloc:
        out = out.replace(parts.netloc, netloc, 1)
    if query != parts.query:
        out = out.replace("?" + parts.query, "?" + query, 1)
    return out


def without_userinfo(uri: str) -> str:
    """``uri`` without its user info (``http://alice:pw@host`` -> ``http://host``): what links point at."""
    parts = urllib.parse.urlsplit(uri)
    if "@" not in parts.netloc:
        return uri
    return uri.replace(parts.netloc, parts.netloc.rpartition("@")[2], 1)


def mlflow_uri(uri: str) -> str:
    """The URI MLflow is given for ``uri``: an HTTP(S) server's user info moves into MLflow's own credential
    variables (MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD, in this process), so that nothing MLflow
    prints or records ("View run at ...") holds the password; other URIs as they are (a database's driver
    reads its password from the URI). Called once Ray has started: Ray's processes never inherit them."""
    if not uri.startswith(("http://", "https://")):
        return uri
    parts = urllib.parse.urlsplit(uri)
    if parts.username is None and parts.password is None:
        return uri
    if parts.username is not None:
        os.environ["MLFLOW_TRACKING_USERNAME"] = urllib.parse.unquote(parts.username)
    if parts.password is not None:
        os.environ["MLFLOW_TRACKING_PASSWORD"] = urllib.parse.unquote(parts.password)
    return without_userinfo(uri)


def without_password(uri: str) -> str:
    """``uri`` as the platform writes it into files (run.json, the sweep's state): its user kept, its
    password left out. ``with_password`` puts one back on resume."""
    parts = urllib.parse.urlsplit(uri)
    if "@" not in parts.netloc:
        return uri
    userinfo, _, host = parts.netloc.rpartition("@")
    return urllib.parse.urlunsplit(parts._replace(netloc=f"{userinfo.partition(':')[0]}@{host}"))


def has_password(uri: str) -> bool:
    return without_password(uri) != uri


def sqlite_path(uri: str) -> Path:
    """The database file of a ``sqlite:///`` URI (its query, if any, left out)."""
    return Path(uri[len("sqlite:///"):].split("?", 1)[0])
