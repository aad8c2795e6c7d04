"""Where the store's URI and its password come from: the flag, the environment, a file, AWS's Parameter Store.
"""

from __future__ import annotations

import os
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

from workers.errors import TrackingError
from workers.infra.tracking.uris import DEFAULT_URI, check_uri, masked, without_password


def resolve_uri(uri: str | None) -> str:
    """``--tracking-uri``, else ``MLFLOW_TRACKING_URI``, else ``sqlite:///mlflow.db`` in the working
    directory (made absolute so that a later ``tmcl resume`` from elsewhere writes the same store). A URI
    that cannot be parsed is refused (TrackingError), shown redacted."""
    where = "--tracking-uri" if uri else "MLFLOW_TRACKING_URI"
    uri = uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_URI
    check_uri(uri, where)
    uri = with_password_file(uri)
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        uri = "sqlite:///" + str(Path(uri[len("sqlite:///") :]).resolve())
    return uri


# where a resume finds the password of a store whose URI, as written to files, has none
PASSWORD_ENV = {"http": "MLFLOW_TRACKING_PASSWORD", "https": "MLFLOW_TRACKING_PASSWORD", "postgresql": "PGPASSWORD",
                "mysql": "MYSQL_PWD"}


ANY_PASSWORD_ENV = "TMCL_TRACKING_PASSWORD"


PASSWORD_FILE_ENV = "TMCL_TRACKING_PASSWORD_FILE"


PASSWORD_SSM_ENV = "TMCL_TRACKING_PASSWORD_SSM"  # an SSM Parameter Store name (a cloud cluster's jobs)


def password_from_file() -> str | None:
    """The tracking password in the file ``TMCL_TRACKING_PASSWORD_FILE`` names (its first line), or None
    where it is unset. The recommended way to give one: it is in no argv, no shell history and no URI. A file
    that cannot be read, or that its group or other users can read, is refused."""
    import stat

    name = os.environ.get(PASSWORD_FILE_ENV)
    if not name:
        return password_from_ssm()
    try:
        st = os.stat(name)
        with open(name) as f:
            password = f.readline().rstrip("\r\n")
    except OSError as e:
        raise TrackingError(f"{PASSWORD_FILE_ENV}={name}: cannot read it ({e.strerror or e})") from None
    if st.st_mode & (stat.S_IRGRP | stat.S_IROTH):
        raise TrackingError(f"{PASSWORD_FILE_ENV}={name}: others can read it (mode {stat.filemode(st.st_mode)}); "
                            f"chmod 600 {name}")
    if not password:
        raise TrackingError(f"{PASSWORD_FILE_ENV}={name}: its first line is empty")
    return password


# AWS's own variables for the instance metadata service (boto3 reads the same): where it is, and off
IMDS_ENDPOINT_ENV, IMDS_DISABLED_ENV = "AWS_EC2_METADATA_SERVICE_ENDPOINT", "AWS_EC2_METADATA_DISABLED"


IMDS_ENDPOINT = "http://169.254.169.254"


def aws_region() -> str | None:
    """The AWS region this process works in: ``AWS_REGION`` or ``AWS_DEFAULT_REGION``, else the EC2 node's own
    from its instance metadata (IMDSv2, which the cluster's nodes require: boto3 does not read the region
    from there), else None (not on EC2, or ``AWS_EC2_METADATA_DISABLED=true``)."""
    for name in ("AWS_REGION", "AWS_DEFAULT_REGION"):
        if os.environ.get(name):
            return os.environ[name]
    if os.environ.get(IMDS_DISABLED_ENV, "").lower() == "true":
        return None
    import urllib.request

    base = os.environ.get(IMDS_ENDPOINT_ENV, IMDS_ENDPOINT).rstrip("/")
    try:
        token_request = urllib.request.Request(f"{base}/latest/api/token", method="PUT",
                                               headers={"X-aws-ec2-metadata-token-ttl-seconds": "60"})
        with urllib.request.urlopen(token_request, timeout=1) as r:
            token = r.read().decode()
        region_request = urllib.request.Request(f"{base}/latest/meta-data/placement/region",
                                                headers={"X-aws-ec2-metadata-token": token})
        with urllib.request.urlopen(region_request, timeout=1) as r:
            region = r.read().decode().strip()
    except (OSError, ValueError):
        return None
    return region or None


def password_from_ssm() -> str | None:
    """The tracking password in the SSM Parameter Store parameter ``TMCL_TRACKING_PASSWORD_SSM`` names (a
    SecureString, read with this machine's role: a cluster node's instance profile, in ``aws_region()``), or
    None where it is unset. The job's runtime environment then carries the parameter's name, never the password."""
    name = os.environ.get(PASSWORD_SSM_ENV)
    if not name:
        return None
    region = aws_region()
    if region is None:
        raise TrackingError(f"{PASSWORD_SSM_ENV}={name}: no AWS region to read it in: set AWS_DEFAULT_REGION (a "
                            "job's: `python -m workers.infra.runtime_env --region REGION`), or run on an EC2 node, whose "
                            "instance metadata names its region")
    try:
        import boto3

        ssm = boto3.client("ssm", region_name=region)
        return ssm.get_parameter(Name=name, WithDecryption=True)["Parameter"]["Value"]
    except Exception as e:  # noqa: BLE001 - no boto3, no role, no region, no such parameter: one line
        raise TrackingError(f"{PASSWORD_SSM_ENV}={name}: cannot read it ({type(e).__name__}: "
                            f"{str(e).splitlines()[0][:200] if str(e) else ''}); the node's role needs "
                            "ssm:GetParameter on it (docker/aws/*-policy.json)") from None


def with_password_file(uri: str) -> str:
    """``uri`` with the password of ``TMCL_TRACKING_PASSWORD_FILE`` put into its user info, in memory only,
    where it names a user and no password (``http://alice@host``, ``postgresql://alice@db/mlflow``); an
    HTTP(S) URI's goes on to MLflow's credential variables (``mlflow_uri``), never to a file or a message."""
    if PASSWORD_FILE_ENV not in os.environ and PASSWORD_SSM_ENV not in os.environ:
        return uri
    parts = urllib.parse.urlsplit(uri)
    if parts.username is None or parts.password is not None:
        return uri
    password = password_from_file()
    host = parts.netloc.rpartition("@")[2]
    return uri.replace(parts.netloc, f"{parts.username}:{urllib.parse.quote(password, safe='')}@{host}", 1)


def with_password(stored: str, needed: bool, given: str | None = None) -> str:
    """The URI to use for a store written to a file as ``stored`` (``without_password``); ``needed``: it had
    a password. ``given`` (``--tracking-uri`` on resume) must name the same store and is used as is; else
    the password comes from TMCL_TRACKING_PASSWORD or the variable the store's own tools read
    (MLFLOW_TRACKING_PASSWORD for an HTTP(S) server, PGPASSWORD, MYSQL_PWD), or the resume is refused with
    how to give it."""
    if given is not None:
        given = resolve_uri(given)
        if without_password(given) != stored:
            raise TrackingError(f"--tracking-uri {masked(given)} is not this run's store ({stored}): give that one")
        return given
    if not needed:
        return stored
    scheme = stored.split("://", 1)[0].split("+", 1)[0].lower()
    names = [ANY_PASSWORD_ENV, *([PASSWORD_ENV[scheme]] if scheme in PASSWORD_ENV else [])]
    password = password_from_file() or next((os.environ[n] for n in names if os.environ.get(n)), None)
    if password is None:
        raise TrackingError(f"the tracking store {stored} needs its password, which the platform does not write "
                            f"to files: set {PASSWORD_FILE_ENV} to a file holding it (or {' or '.join(names)}), or "
                            "pass --tracking-uri with the whole URI")
    parts = urllib.parse.urlsplit(stored)
    user, _, host = parts.netloc.rpartition("@")
    return urllib.parse.urlunsplit(parts._replace(netloc=f"{user}:{urllib.parse.quote(password, safe='')}@{host}"))


def basic_auth(uri: str) -> str | None:
    """The HTTP basic-auth header value for ``uri``: its user info, else MLflow's MLFLOW_TRACKING_USERNAME /
    MLFLOW_TRACKING_PASSWORD (a user in the URI with the password from there), else None."""
    import base64

    parts = urllib.parse.urlsplit(uri)
    user = urllib.parse.unquote(parts.username) if parts.username is not None else \
        os.environ.get("MLFLOW_TRACKING_USERNAME")
    password = urllib.parse.unquote(parts.password) if parts.password is not None else \
        os.environ.get("MLFLOW_TRACKING_PASSWORD")
    if user is None and password is None:
        return None
    return "Basic " + base64.b64encode(f"{user or ''}:{password or ''}".encode()).decode()
