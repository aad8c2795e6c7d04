"""Tracking credentials never reach a file the platform writes: run.json keeps the store's URI without its
password, and a resume takes it from the environment or --tracking-uri. Against a real ``mlflow server``
on 127.0.0.1 (MLflow's own server has no authentication: it accepts the URI's user info as given)."""

from __future__ import annotations

import json
import signal

import pytest

from workers.infra import faults
from workers.infra.tracking import TrackingError, has_password, with_password, without_password

from procs import mlflow_server
from runs import end_session, start, tmcl


def test_the_password_is_left_out_and_put_back(monkeypatch):
    uri = "postgresql://alice:p%40ss@db.example:5432/mlflow"
    assert without_password(uri) == "postgresql://alice@db.example:5432/mlflow" and has_password(uri)
    assert without_password("sqlite:////tmp/m.db") == "sqlite:////tmp/m.db"
    assert not has_password("http://alice@h:5000") and not has_password("http://h:5000")
    for name in ("TMCL_TRACKING_PASSWORD", "PGPASSWORD", "MLFLOW_TRACKING_PASSWORD"):
        monkeypatch.delenv(name, raising=False)
    stored = without_password(uri)
    with pytest.raises(TrackingError, match="needs its password.*set TMCL_TRACKING_PASSWORD_FILE to a file holding it "
                                            r"\(or TMCL_TRACKING_PASSWORD or PGPASSWORD\)"):
        with_password(stored, True)
    monkeypatch.setenv("PGPASSWORD", "p@ss")
    assert with_password(stored, True) == uri
    assert with_password(stored, True, given=uri) == uri
    with pytest.raises(TrackingError, match="is not this run's store"):
        with_password(stored, True, given="postgresql://bob:x@db.example:5432/mlflow")
    assert with_password("sqlite:////tmp/m.db", False) == "sqlite:////tmp/m.db"


@pytest.fixture
def server(tmp_path):
    """A plain mlflow server (no authentication); yields its port."""
    with mlflow_server(tmp_path / "srv.db", "--artifacts-destination", str(tmp_path / "artifacts")) as url:
        yield int(url.rsplit(":", 1)[1])


@pytest.mark.runtime
def test_run_json_holds_no_password_and_resume_asks_for_it(tmp_path, server, monkeypatch):
    for name in ("TMCL_TRACKING_PASSWORD", "MLFLOW_TRACKING_PASSWORD"):
        monkeypatch.delenv(name, raising=False)
    uri = f"http://alice:s3cretPW@127.0.0.1:{server}"
    # stopped right after run.json is written (before its MLflow run exists): what a kill there leaves
    proc = start("train", "--env", "pendulum", "--preset", "smoke", "--no-progress", "--tracking-uri", uri,
                 "--run-dir", "run", cwd=tmp_path, env={faults.ENV: "before_mlflow_run:0"})
    out, _ = proc.communicate(timeout=180)
    end_session(proc.pid)
    assert proc.returncode == -signal.SIGKILL, out[-3000:]
    assert "s3cretPW" not in out
    written = "".join(p.read_text(errors="replace") for p in (tmp_path / "run").rglob("*") if p.is_file())
    assert "s3cretPW" not in written
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    assert meta["tracking_uri"] == f"http://alice@127.0.0.1:{server}" and meta["tracking_password"] is True
    # the resume asks for it, and takes it from the environment or --tracking-uri (the same store only)
    out = tmcl("resume", "run", cwd=tmp_path, timeout=60)
    assert out.returncode == 2 and "needs its password, which the platform does not write to files" in out.stderr
    assert "TMCL_TRACKING_PASSWORD or MLFLOW_TRACKING_PASSWORD" in out.stderr and "Traceback" not in out.stderr
    out = tmcl("resume", "run", "--tracking-uri", f"http://bob:x@127.0.0.1:{server + 1}", cwd=tmp_path, timeout=60)
    assert out.returncode == 2 and "is not this run's store" in out.stderr and "bob:x" not in out.stderr
    # given: the resume creates the MLflow run (killed again as it is created: the store was reached)
    proc = start("resume", "run", "--no-progress", cwd=tmp_path,
                 env={"TMCL_TRACKING_PASSWORD": "s3cretPW", faults.ENV: "after_mlflow_run:0"})
    out, _ = proc.communicate(timeout=180)
    end_session(proc.pid)
    assert proc.returncode == -signal.SIGKILL and "before its MLflow run existed" in out, out[-3000:]
    import mlflow

    runs = mlflow.MlflowClient(f"http://127.0.0.1:{server}").search_runs(
        [mlflow.MlflowClient(f"http://127.0.0.1:{server}").get_experiment_by_name("tmcl").experiment_id])
    assert [r.data.tags["tmcl.identity"] for r in runs] == [meta["identity"]]
    assert "s3cretPW" not in json.dumps([r.to_dictionary() for r in runs])


@pytest.mark.runtime
@pytest.mark.slow  # a basic-auth MLflow server and a run against it: ~1 minute, out of the default suite's 20
def test_the_compose_tracking_servers_authentication_works_with_the_platform(tmp_path, monkeypatch):
    """MLflow's basic-auth app as docker/tracking.yaml runs it, with the repository's docker/mlflow-auth.ini
    (its user store moved from the container's volume into the test's directory): the admin comes from
    MLFLOW_AUTH_ADMIN_PASSWORD, a client without credentials is refused before anything starts with the
    fix named, the admin's reach the store, and a new user holds no permission (the ini's default)."""
    import configparser
    from pathlib import Path

    import mlflow
    import requests

    from workers.infra.tracking import Tracker, check_reachable

    ini = configparser.ConfigParser()
    ini.read(Path(__file__).resolve().parents[1] / "docker" / "mlflow-auth.ini")
    assert ini["mlflow"]["default_permission"] == "NO_PERMISSIONS"
    ini["mlflow"]["database_uri"] = f"sqlite:///{tmp_path / 'basic_auth.db'}"
    with open(tmp_path / "auth.ini", "w") as f:
        ini.write(f)
    for name in ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MLFLOW_AUTH_CONFIG_PATH", str(tmp_path / "auth.ini"))
    monkeypatch.setenv("MLFLOW_AUTH_ADMIN_PASSWORD", "an-admin-s3cret")
    monkeypatch.setenv("MLFLOW_FLASK_SERVER_SECRET_KEY", "a-test-key")
    with mlflow_server(tmp_path / "srv.db", "--app-name", "basic-auth",
                       "--artifacts-destination", str(tmp_path / "artifacts")) as url:
        with pytest.raises(TrackingError, match=r"needs credentials \(401\): give the user in the URI") as e:
            check_reachable(url)
        assert "refused the credentials" not in str(e.value)
        # a wrong password, from MLflow's variables and in the URI: another line, naming the user, never the password
        monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", "admin")
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "a-wrong-pw")
        for given in (url, url.replace("http://", "http://admin:a-wrong-pw@")):
            with pytest.raises(TrackingError, match=r"refused the credentials given for user 'admin' \(401\): "
                                                    "check the password") as e:
                check_reachable(given)
            assert "needs credentials" not in str(e.value) and "a-wrong-pw" not in str(e.value)
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "an-admin-s3cret")
        check_reachable(url)
        tracker = Tracker(url, "authenticated")
        parent = tracker.create_parent("x", {"sweep": "x"}, {"seeds": 1})  # an experiment and a run, as a sweep's
        tracker.log_to(parent, {}, "FINISHED")
        client = mlflow.MlflowClient(url)
        exp = client.get_experiment_by_name("authenticated")
        assert client.get_run(parent).info.status == "FINISHED" and client.get_run(parent).info.experiment_id == \
            exp.experiment_id
        created = requests.post(f"{url}/api/2.0/mlflow/users/create", auth=("admin", "an-admin-s3cret"),
                                json={"username": "bob", "password": "bob-s3cret-pw"}, timeout=10)
        assert created.status_code == 200, created.text
        denied = requests.get(f"{url}/api/2.0/mlflow/experiments/get", params={"experiment_id": exp.experiment_id},
                              auth=("bob", "bob-s3cret-pw"), timeout=10)
        assert denied.status_code == 403, denied.text
        # bob trains into the admin's experiment: refused at the first write, one line, before Ray, no run dir
        from runs import refused

        monkeypatch.delenv("MLFLOW_TRACKING_USERNAME")
        monkeypatch.delenv("MLFLOW_TRACKING_PASSWORD")
        bob = url.replace("http://", "http://bob:bob-s3cret-pw@")
        code, _, err = refused("train", "--env", "pendulum", "--method", "tmcl", "--preset", "smoke", "--run-dir",
                               "run", "--experiment", "authenticated", "--tracking-uri", bob, cwd=tmp_path)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert "refused user 'bob' permission on experiment 'authenticated' (403): ask its admin for EDIT" in err
        assert "bob-s3cret-pw" not in err and not (tmp_path / "run").exists()


def test_every_shown_uri_is_redacted_and_a_bad_one_refused():
    from workers.infra.tracking import masked, resolve_uri, without_userinfo

    assert masked("http://alice:PW@h:5000/x") == "http://alice:***@h:5000/x"
    assert masked("postgresql://u@db/mlflow?password=PW&sslmode=require") == \
        "postgresql://u@db/mlflow?password=***&sslmode=require"
    assert masked("https://h/x?X-Amz-Signature=abc&token=t&a=1") == "https://h/x?X-Amz-Signature=***&token=***&a=1"
    assert masked("sqlite:////tmp/m.db") == "sqlite:////tmp/m.db"
    assert "PW" not in masked("http://alice:PW@[::1") and without_userinfo("http://a:b@h:1/p") == "http://h:1/p"
    for bad in ("http://[::1", "http://h:notaport", "http://h:99999"):
        with pytest.raises(TrackingError, match="not a valid URI"):
            resolve_uri(bad)


def test_a_servers_password_goes_to_mlflows_variables_not_its_uri(monkeypatch):
    from workers.infra.tracking import mlflow_uri

    for name in ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD"):
        monkeypatch.delenv(name, raising=False)
    assert mlflow_uri("http://alice:p%40ss@127.0.0.1:5000") == "http://127.0.0.1:5000"
    import os

    assert (os.environ["MLFLOW_TRACKING_USERNAME"], os.environ["MLFLOW_TRACKING_PASSWORD"]) == ("alice", "p@ss")
    # a database's driver reads its password from the URI itself
    assert mlflow_uri("postgresql://u:pw@db/mlflow") == "postgresql://u:pw@db/mlflow"


def test_credentials_are_not_sent_to_the_host_a_server_redirects_to():
    """The reachability check follows a redirect, but its Authorization header only to the same host: urllib's
    own handler forwards it to wherever the server points."""
    import http.server
    import threading

    from workers.infra.tracking import check_reachable

    seen: list[str | None] = []

    class Target(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - http.server's name
            seen.append(self.headers.get("Authorization"))
            self.send_response(200)
            self.end_headers()
            self.wfile.write(b"{}")

        def log_message(self, *a):
            pass

    target = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Target)

    class Redirect(Target):
        def do_GET(self):  # noqa: N802
            seen.append(self.headers.get("Authorization"))
            self.send_response(302)
            self.send_header("Location", f"http://127.0.0.1:{target.server_port}{self.path}")
            self.end_headers()

    source = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Redirect)
    for srv in (target, source):
        threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        check_reachable(f"http://alice:s3cret@127.0.0.1:{source.server_port}")
    finally:
        for srv in (target, source):
            srv.shutdown()
    assert seen[0] is not None and seen[0].startswith("Basic ")  # the server asked for gets them
    assert seen[1:] == [None]  # the one it redirected to does not


@pytest.mark.runtime
def test_no_password_in_a_runs_output_or_its_report(tmp_path, server, monkeypatch):
    """`tmcl train` against a server given as http://user:password@host: nothing it prints (MLflow's own
    "View run at" line included) holds the password, nor does `tmcl report`'s report.html or its links."""
    for name in ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD"):
        monkeypatch.delenv(name, raising=False)
    uri = f"http://alice:s3cretPW@127.0.0.1:{server}"
    out = tmcl("train", "--env", "pendulum", "--preset", "smoke", "--no-progress", "--tracking-uri", uri,
               "--run-dir", "run", cwd=tmp_path, timeout=300)
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    assert "s3cretPW" not in out.stdout + out.stderr
    run_id = next(line.split("MLflow run: ")[1].split()[0] for line in out.stdout.splitlines() if "MLflow run: " in line)
    rep = tmcl("report", "--runs", run_id, "--tracking-uri", uri, "--out", "rep", cwd=tmp_path, timeout=300)
    assert rep.returncode == 0, (rep.stdout + rep.stderr)[-3000:]
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "s3cretPW" not in html + rep.stdout + rep.stderr
    assert f"http://127.0.0.1:{server}/#/experiments/" in html  # the run's link, to the bare server


def test_a_password_from_a_file_reaches_no_uri_argv_or_file(tmp_path, monkeypatch):
    """TMCL_TRACKING_PASSWORD_FILE: a URI that names a user and no password takes it from the file (in memory);
    a resume takes it too; a file others can read, or an empty one, is refused."""
    from workers.infra.tracking import resolve_uri

    secret = tmp_path / "pw"
    secret.write_text("fr0m-a-f1le\n")
    secret.chmod(0o600)
    for name in ("TMCL_TRACKING_PASSWORD", "PGPASSWORD"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("TMCL_TRACKING_PASSWORD_FILE", str(secret))
    assert resolve_uri("postgresql://alice@db.example/mlflow") == "postgresql://alice:fr0m-a-f1le@db.example/mlflow"
    assert resolve_uri("postgresql://alice:given@db.example/mlflow").endswith(":given@db.example/mlflow")
    assert resolve_uri("sqlite:////tmp/m.db") == "sqlite:////tmp/m.db"
    assert with_password("postgresql://alice@db.example/mlflow", True) == \
        "postgresql://alice:fr0m-a-f1le@db.example/mlflow"
    secret.chmod(0o644)
    with pytest.raises(TrackingError, match="others can read it .*chmod 600"):
        resolve_uri("postgresql://alice@db.example/mlflow")
    secret.chmod(0o600)
    secret.write_text("\n")
    with pytest.raises(TrackingError, match="its first line is empty"):
        resolve_uri("postgresql://alice@db.example/mlflow")


@pytest.mark.runtime
def test_a_server_that_redirects_is_refused_at_the_first_write_naming_the_fix(tmp_path, server):
    """A tracking URI whose server answers every request with a 302 to the real one: its reads follow, but a
    redirected POST arrives as a GET (405); refused with one line before Ray, no run directory left."""
    import http.server
    import threading

    from runs import refused

    class Redirect(http.server.BaseHTTPRequestHandler):
        def _redirect(self):
            self.send_response(302)
            self.send_header("Location", f"http://127.0.0.1:{server}{self.path}")
            self.send_header("Content-Length", "0")
            self.end_headers()

        do_GET = do_POST = _redirect  # noqa: N815 - http.server's names

        def log_message(self, *a):
            pass

    proxy = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Redirect)
    threading.Thread(target=proxy.serve_forever, daemon=True).start()
    try:
        code, _, err = refused("train", "--env", "pendulum", "--method", "tmcl", "--preset", "smoke", "--run-dir",
                               "run", "--tracking-uri", f"http://127.0.0.1:{proxy.server_port}", cwd=tmp_path)
    finally:
        proxy.shutdown()
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "answered a write with 405" in err and "use its final address as --tracking-uri" in err
    assert not (tmp_path / "run").exists()



def test_each_server_answer_to_a_first_write_has_its_own_line():
    """write_refusal on the exceptions MLflow's client raises (a JSON error, a non-JSON body with its status)."""
    from mlflow.exceptions import MlflowException, RestException

    from workers.infra.tracking import write_refusal

    def plain(status: int) -> MlflowException:
        return MlflowException(f"API request to endpoint /api/2.0/mlflow/runs/create failed with error code {status} "
                               "!= 200. Response body: 'x'")

    uri = "http://bob:pw@127.0.0.1:5000"
    assert "refused the credentials given for user 'bob' (401)" in write_refusal(plain(401), uri, "e")
    assert "refused user 'bob' permission on experiment 'e' (403)" in write_refusal(plain(403), uri, "e")
    denied = RestException({"error_code": "PERMISSION_DENIED", "message": "no"})
    assert "(403)" in write_refusal(denied, uri, "e")
    assert "use its final address as --tracking-uri" in write_refusal(plain(405), uri, "e")
    assert "failed on a write (503): see its log; nothing was created" in write_refusal(plain(503), uri, "e")
    wrapped = RuntimeError("outer")
    wrapped.__cause__ = plain(500)
    assert "(500)" in write_refusal(wrapped, uri, "e")
    assert write_refusal(ConnectionError("refused"), uri, "e") is None  # not an answer: the outage path's
    assert "pw" not in write_refusal(plain(403), uri, "e").replace("permission", "")
