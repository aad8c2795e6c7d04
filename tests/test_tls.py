"""TLS on the cloud path, with real servers on 127.0.0.1: certificates made by the code `docker/aws/setup.py
up` runs (``make_ca``, ``server_cert``); a real ``mlflow server`` with MLflow's basic-auth app serving HTTPS
through uvicorn as docker/aws/start-mlflow.sh starts it (``--uvicorn-opts "--ssl-keyfile ... --ssl-certfile
..."``), which MLflow's client (``MLFLOW_TRACKING_SERVER_CERT_PATH``) and the platform's own checks verify,
and which a client trusting another CA is refused by in one line; and a real PostgreSQL serving TLS, which
the tracking server's database URI (``setup.database_uri``: ``sslmode=verify-full``) reaches, and refuses
where the certificate is another CA's or names another host."""

from __future__ import annotations

import base64
import json
import os
import signal
import ssl
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from procs import free_port

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docker" / "aws"))
import setup  # noqa: E402  (docker/aws/setup.py)


def write_tls(directory: Path, names: list[str]) -> dict[str, Path]:
    """A CA and a server certificate for ``names``, made as `setup.py up` makes them, as files."""
    ca_key, ca_cert = setup.make_ca()
    key, cert = setup.server_cert(ca_key, ca_cert, names)
    files = {"ca": directory / "ca.pem", "key": directory / "server.key", "cert": directory / "server.pem"}
    for name, data in (("ca", ca_cert), ("key", key), ("cert", cert)):
        files[name].write_bytes(data)
    files["key"].chmod(0o600)
    return files


def test_the_server_certificate_names_what_clients_connect_to_and_is_renewed_when_it_does_not():
    ca_key, ca_cert = setup.make_ca()
    names = setup.server_names({"PrivateIpAddress": "10.0.1.5", "PrivateDnsName": "ip-10-0-1-5.internal"})
    assert names == ["10.0.1.5", "ip-10-0-1-5.internal", "localhost", "127.0.0.1"]  # the nodes', a tunnel's
    _, cert = setup.server_cert(ca_key, ca_cert, names)
    assert setup.cert_covers(cert, ca_cert, names)
    assert not setup.cert_covers(cert, ca_cert, ["10.0.1.6", "localhost"])  # a new address: issued again
    assert not setup.cert_covers(cert, setup.make_ca()[1], names)  # another CA's
    _, short = setup.server_cert(ca_key, ca_cert, names, days=10)
    assert not setup.cert_covers(short, ca_cert, names)  # expiring within RENEW_DAYS
    # the keys fit an SSM parameter of the standard tier (4 KB)
    assert len(ca_key) < 4096 and len(setup.server_cert(ca_key, ca_cert, names)[0]) < 4096


def start_https(tmp: Path, tls: dict[str, Path], *args: str, env: dict[str, str] | None = None):
    """``mlflow server`` on 127.0.0.1 over HTTPS (uvicorn's TLS, as start-mlflow.sh runs it) with ``args``
    added; returns its process and URL once /health answers over verified TLS."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
         "--backend-store-uri", f"sqlite:///{tmp / 'srv.db'}", "--artifacts-destination", str(tmp / "artifacts"),
         "--uvicorn-opts", f"--ssl-keyfile {tls['key']} --ssl-certfile {tls['cert']}", *args],
        env={**os.environ, **(env or {})}, stdout=open(tmp / "server.log", "wb"), stderr=subprocess.STDOUT,  # noqa: SIM115
        start_new_session=True)
    url = f"https://127.0.0.1:{port}"
    trust = ssl.create_default_context(cafile=str(tls["ca"]))
    deadline = time.monotonic() + 180
    while True:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2, context=trust):
                return proc, url
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                os.killpg(proc.pid, signal.SIGKILL)
                pytest.fail((tmp / "server.log").read_text()[-3000:])
            time.sleep(0.3)


def stop(proc) -> None:
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


@pytest.fixture(scope="module")
def https_server(tmp_path_factory):
    """A tracking server serving HTTPS with a certificate for localhost and 127.0.0.1; its URL and TLS files."""
    tmp = tmp_path_factory.mktemp("tls")
    tls = write_tls(tmp, ["localhost", "127.0.0.1"])
    proc, url = start_https(tmp, tls)
    try:
        yield url, tls
    finally:
        stop(proc)


@pytest.fixture
def job_client(monkeypatch):
    for name in ("MLFLOW_TRACKING_URI", "MLFLOW_TRACKING_INSECURE_TLS", "MLFLOW_TRACKING_SERVER_CERT_PATH",
                 "MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD"):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


@pytest.mark.runtime
def test_a_client_with_the_ca_verifies_the_server_and_logs_a_run(https_server, job_client, tmp_path):
    import mlflow

    from workers.infra.tracking import check_reachable, check_writable

    url, tls = https_server
    job_client.setenv("MLFLOW_TRACKING_SERVER_CERT_PATH", str(tls["ca"]))
    for uri in (url, url.replace("127.0.0.1", "localhost")):  # the nodes' address, and a tunnel's name
        check_reachable(uri)
        check_writable(uri, "tls-runs")
    client = mlflow.MlflowClient(url)
    exp = client.create_experiment("tls-runs")
    run = client.create_run(exp, run_name="over-tls")
    client.log_metric(run.info.run_id, "test/return", -123.5, step=40)
    (tmp_path / "table.csv").write_text("iter,return\n0,-123.5\n")
    client.log_artifact(run.info.run_id, str(tmp_path / "table.csv"))  # through the server's artifact proxy
    client.set_terminated(run.info.run_id, "FINISHED")
    again = mlflow.MlflowClient(url).get_run(run.info.run_id)
    assert again.data.metrics["test/return"] == -123.5 and again.info.status == "FINISHED"
    assert [a.path for a in client.list_artifacts(run.info.run_id)] == ["table.csv"]
    # the same server over plain HTTP does not answer (uvicorn speaks TLS alone on its port)
    with pytest.raises(Exception):  # noqa: B017 - whatever the transport raises; no HTTP answer
        urllib.request.urlopen(url.replace("https://", "http://") + "/health", timeout=5)


@pytest.mark.runtime
def test_a_client_trusting_another_ca_is_refused_in_one_line_naming_the_fix(https_server, job_client, tmp_path):
    from workers.errors import TrackingError
    from workers.infra.tracking import check_reachable

    url, _ = https_server
    other = write_tls(tmp_path, ["localhost", "127.0.0.1"])["ca"]  # another CA, as a stale --ca-out would be
    job_client.setenv("MLFLOW_TRACKING_SERVER_CERT_PATH", str(other))
    with pytest.raises(TrackingError) as e:
        check_reachable(url)
    line = str(e.value)
    assert "\n" not in line and f"MLFLOW_TRACKING_SERVER_CERT_PATH={other}" in line, line
    assert "does not verify" in line and "set MLFLOW_TRACKING_SERVER_CERT_PATH to its CA's certificate" in line
    # no CA named at all: the system's CAs do not know the project's CA
    job_client.delenv("MLFLOW_TRACKING_SERVER_CERT_PATH")
    with pytest.raises(TrackingError, match=r"against the system's CAs \(MLFLOW_TRACKING_SERVER_CERT_PATH is unset\)"):
        check_reachable(url)
    # a CA file that is not there
    job_client.setenv("MLFLOW_TRACKING_SERVER_CERT_PATH", str(tmp_path / "missing.pem"))
    with pytest.raises(TrackingError, match=r"MLFLOW_TRACKING_SERVER_CERT_PATH=.*missing.pem: not a CA certificate "
                                            r"file that can be read"):
        check_reachable(url)


@pytest.mark.runtime
def test_tmcl_train_against_a_server_it_cannot_verify_exits_2_with_one_line(https_server, tmp_path):
    """As a user meets it: the whole command, before Ray or any run directory."""
    url, _ = https_server
    other = write_tls(tmp_path, ["localhost"])["ca"]
    env = {**os.environ, "MLFLOW_TRACKING_SERVER_CERT_PATH": str(other)}
    out = subprocess.run([sys.executable, "-m", "tmcl_cli", "train", "--env", "pendulum", "--preset", "smoke",
                          "--tracking-uri", url, "--run-dir", str(tmp_path / "run")],
                         capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert out.returncode == 2, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "does not verify against the CA in MLFLOW_TRACKING_SERVER_CERT_PATH" in lines[0], lines
    assert "Traceback" not in out.stderr and not (tmp_path / "run").exists()


@pytest.mark.runtime
@pytest.mark.slow  # MLflow's basic-auth app checks the password's hash on every request: seconds each on 2 cores
def test_the_jobs_user_logs_a_run_through_the_basic_auth_app_over_tls(tmp_path, job_client):
    """The cloud server's whole stack on 127.0.0.1: the basic-auth app over uvicorn's TLS, the jobs' user made
    by the admin as start-mlflow.sh makes it (over the same verified TLS), then the platform's checks and a
    run as that user."""
    import mlflow

    from workers.infra.tracking import Tracker, check_reachable, check_writable

    tls = write_tls(tmp_path, ["localhost", "127.0.0.1"])
    (tmp_path / "auth.ini").write_text(
        "[mlflow]\ndefault_permission = NO_PERMISSIONS\n"
        f"database_uri = sqlite:///{tmp_path / 'basic_auth.db'}\nadmin_username = admin\n"
        "authorization_function = mlflow.server.auth:authenticate_request_basic_auth\n"
        "grant_default_workspace_access = false\n")
    proc, url = start_https(tmp_path, tls, "--app-name", "basic-auth", env={
        "MLFLOW_AUTH_CONFIG_PATH": str(tmp_path / "auth.ini"), "MLFLOW_AUTH_ADMIN_PASSWORD": "an-admin-s3cret",
        "MLFLOW_FLASK_SERVER_SECRET_KEY": "a-test-key"})
    try:
        request = urllib.request.Request(
            f"{url}/api/2.0/mlflow/users/create",
            data=json.dumps({"username": "tmcl-job", "password": "a-job-s3cret-pw"}).encode(),
            headers={"Content-Type": "application/json",
                     "Authorization": "Basic " + base64.b64encode(b"admin:an-admin-s3cret").decode()})
        urllib.request.urlopen(request, timeout=120, context=ssl.create_default_context(cafile=str(tls["ca"]))).read()
        job_client.setenv("MLFLOW_TRACKING_SERVER_CERT_PATH", str(tls["ca"]))
        job_uri = url.replace("https://", "https://tmcl-job:a-job-s3cret-pw@")
        check_reachable(job_uri, timeout=120)
        check_writable(job_uri, "tls-jobs")
        tracker = Tracker(job_uri, "tls-jobs")  # the password moves to MLflow's variables
        parent = tracker.create_parent("sweep-over-tls", {"sweep": "x"}, {"seeds": 1})
        tracker.log_to(parent, {}, "FINISHED")
        assert mlflow.MlflowClient(url).get_run(parent).info.status == "FINISHED"
    finally:
        stop(proc)


# ----- the tracking server to its database: PostgreSQL over TLS, sslmode=verify-full -----------------------
def _pg_bin(name: str) -> str:
    import glob
    import shutil

    found = shutil.which(name) or next(iter(sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))[-1:]), None)
    if not found:
        pytest.skip(f"{name} not found: Debian's postgresql package has it")
    return found


@pytest.fixture(scope="module")
def tls_postgres(tmp_path_factory):
    """PostgreSQL on 127.0.0.1 that takes TLS connections alone (``hostssl``, password auth), its certificate
    made by setup.py's code for the name ``localhost`` only (as RDS's names its endpoint only); yields its
    port, the CA file and the password."""
    import pwd
    import secrets
    import shutil
    import tempfile

    root = Path(tempfile.mkdtemp(prefix="tmcl-tlspg-", dir="/tmp"))
    password = secrets.token_hex(16)
    tls = write_tls(root, ["localhost"])
    run_as: list[str] = []
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root: as its own user (Debian's package makes it)
        user = pwd.getpwnam("postgres")
        run_as = ["runuser", "-u", "postgres", "--"]
        for path in (root, tls["key"], tls["cert"]):
            os.chown(path, user.pw_uid, user.pw_gid)
    (root / "pw").write_text(password)
    if run_as:
        os.chown(root / "pw", pwd.getpwnam("postgres").pw_uid, -1)
    port, data = free_port(), root / "data"
    try:
        subprocess.run([*run_as, _pg_bin("initdb"), "-D", str(data), "-U", "mlflow", f"--pwfile={root / 'pw'}",
                        "--auth=scram-sha-256"], check=True, capture_output=True, timeout=120)
        (data / "pg_hba.conf").write_text("hostssl all all 127.0.0.1/32 scram-sha-256\n")  # TLS or nothing
        with open(data / "postgresql.conf", "a") as f:
            f.write(f"ssl = on\nssl_cert_file = '{tls['cert']}'\nssl_key_file = '{tls['key']}'\n")
        subprocess.run([*run_as, _pg_bin("pg_ctl"), "-D", str(data), "-l", str(root / "pg.log"), "-w", "-o",
                        f"-p {port} -h 127.0.0.1 -k {root}", "start"], check=True, capture_output=True, timeout=120)
        yield port, tls["ca"], password
    finally:
        if data.exists():
            subprocess.run([*run_as, _pg_bin("pg_ctl"), "-D", str(data), "-m", "immediate", "stop"],
                           capture_output=True, timeout=60)
        shutil.rmtree(root, ignore_errors=True)


@pytest.mark.runtime
def test_the_servers_database_uri_verifies_the_databases_certificate_and_name(tls_postgres, tmp_path):
    """setup.database_uri's ``sslmode=verify-full``: TLS with the CA's certificate for the host named; the
    same server refused under another CA, and by an address its certificate does not name."""
    import psycopg

    port, ca, password = tls_postgres
    uri = setup.database_uri("localhost", "postgres", str(ca), port=port)
    assert uri == f"postgresql://mlflow@localhost:{port}/postgres?sslmode=verify-full&sslrootcert={ca}"
    with psycopg.connect(uri, password=password) as con:
        assert con.execute("SELECT ssl FROM pg_stat_ssl WHERE pid = pg_backend_pid()").fetchone() == (True,)
    other = write_tls(tmp_path, ["localhost"])["ca"]
    with pytest.raises(psycopg.OperationalError, match="certificate verify failed"):
        psycopg.connect(setup.database_uri("localhost", "postgres", str(other), port=port), password=password)
    with pytest.raises(psycopg.OperationalError, match="does not match host name"):
        psycopg.connect(setup.database_uri("127.0.0.1", "postgres", str(ca), port=port), password=password)


@pytest.mark.runtime
def test_the_servers_entrypoint_makes_the_users_database_over_verified_tls(tls_postgres, tmp_path, monkeypatch):
    """docker/mlflow_entrypoint.py's users' database, from the auth settings' URI as start-mlflow.sh writes
    it (setup.database_uri): made over the verified connection, its TLS settings kept."""
    import importlib.util

    import psycopg

    port, ca, password = tls_postgres
    spec = importlib.util.spec_from_file_location("entrypoint", ROOT / "docker" / "mlflow_entrypoint.py")
    entrypoint = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(entrypoint)
    name = f"mlflow_auth_{os.getpid()}"
    (tmp_path / "auth.ini").write_text(f"[mlflow]\ndatabase_uri = {setup.database_uri('localhost', name, str(ca), port=port)}\n")
    monkeypatch.setenv("MLFLOW_AUTH_CONFIG_PATH", str(tmp_path / "auth.ini"))
    monkeypatch.setenv("PGPASSWORD", password)
    entrypoint.ensure_auth_database()
    entrypoint.ensure_auth_database()  # there: nothing made again
    with psycopg.connect(setup.database_uri("localhost", "postgres", str(ca), port=port)) as con:
        assert con.execute("SELECT count(*) FROM pg_database WHERE datname = %s", (name,)).fetchone() == (1,)


@pytest.mark.runtime
@pytest.mark.slow  # an mlflow server's start on PostgreSQL: about a minute on 2 cores
def test_a_tracking_server_on_the_tls_database_logs_a_run(tls_postgres, tmp_path, monkeypatch):
    """The tracking server as start-mlflow.sh runs it, on the database through setup.database_uri (the
    password in PGPASSWORD only) and serving TLS itself: a run logged through it lands in PostgreSQL."""
    import mlflow
    import psycopg

    port, ca, password = tls_postgres
    with psycopg.connect(setup.database_uri("localhost", "postgres", str(ca), port=port), password=password,
                         autocommit=True) as con:
        con.execute(f'CREATE DATABASE "runs_{os.getpid()}"')
    tls = write_tls(tmp_path, ["127.0.0.1"])
    proc, url = start_https(tmp_path, tls, "--backend-store-uri",
                            setup.database_uri("localhost", f"runs_{os.getpid()}", str(ca), port=port),
                            env={"PGPASSWORD": password})
    try:
        for name in ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD", "MLFLOW_TRACKING_INSECURE_TLS"):
            monkeypatch.delenv(name, raising=False)
        monkeypatch.setenv("MLFLOW_TRACKING_SERVER_CERT_PATH", str(tls["ca"]))
        client = mlflow.MlflowClient(url)
        run = client.create_run(client.create_experiment("on-tls-postgres"))
        client.log_metric(run.info.run_id, "test/return", 7.0)
        with psycopg.connect(setup.database_uri("localhost", f"runs_{os.getpid()}", str(ca), port=port),
                             password=password) as con:
            assert con.execute("SELECT value FROM metrics WHERE run_uuid = %s", (run.info.run_id,)).fetchone() == (7.0,)
    finally:
        stop(proc)
