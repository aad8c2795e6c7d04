"""The cloud path against a local AWS endpoint: moto's server (``moto[server]``) on 127.0.0.1, which speaks
S3, EC2, IAM, SSM, RDS and ECR as AWS does, reached through ``AWS_ENDPOINT_URL`` (boto3, pyarrow and MLflow
all honour it). Here: the set-up script (docker/aws/setup.py) makes and removes what a cluster needs; a job
reads its tracking password from SSM Parameter Store; the tracking server keeps artifacts on ``s3://``
through its own credentials; and a sweep whose Tune storage is ``s3://`` is killed and resumed from there."""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

from procs import free_port, mlflow_server

ROOT = Path(__file__).resolve().parents[1]
SETUP = ROOT / "docker" / "aws" / "setup.py"
REGION = "us-west-2"


@pytest.fixture
def aws(monkeypatch, tmp_path):
    """moto's server on a free port, and this process's (and its children's) AWS settings pointed at it."""
    port = free_port()
    proc = subprocess.Popen([str(Path(sys.executable).parent / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            urllib.request.urlopen(f"{url}/moto-api/", timeout=2)
            break
        except OSError:
            assert time.monotonic() < deadline and proc.poll() is None, "moto's server did not start"
            time.sleep(0.2)
    env = {"AWS_ENDPOINT_URL": url, "AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
           "AWS_DEFAULT_REGION": REGION, "AWS_REGION": REGION, "MLFLOW_S3_ENDPOINT_URL": url}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # `up` writes the tracking CA's certificate to ~/.tmcl by default
    try:
        yield env
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def setup(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SETUP), *args, "--region", REGION], capture_output=True, text=True,
                          timeout=300)


def ssh_from(ec2) -> list[str]:
    group = next(g for g in ec2.describe_security_groups()["SecurityGroups"] if g["GroupName"] == "tmcl-cluster")
    return sorted(r["CidrIp"] for p in group["IpPermissions"] if p.get("FromPort") == 22 for r in p["IpRanges"])


# moto's RDS offers PostgreSQL 13 alone (AWS: 16 and others); the default major's refusal is tested below
UP = ("up", "--bucket", "my-tmcl", "--postgres-major", "13")


def ours(ssm) -> set[str]:
    """The project's SSM parameters (moto lists AWS's public ones too, once read)."""
    pages = ssm.get_paginator("describe_parameters").paginate()
    return {p["Name"] for page in pages for p in page["Parameters"] if p["Name"].startswith("/tmcl/")}


def server_instances(ec2) -> list[dict]:
    found = ec2.describe_instances(Filters=[{"Name": "tag:Name", "Values": ["tmcl-mlflow"]}])["Reservations"]
    return [i for r in found for i in r["Instances"]]


def test_the_setup_script_makes_what_the_cluster_file_names_and_removes_it(aws, tmp_path):
    import boto3
    from cryptography import x509

    ca_out = tmp_path / "client" / "ca.pem"
    out = setup(*UP, "--ssh-cidr", "203.0.113.7/32", "--ca-out", str(ca_out))
    assert out.returncode == 0, out.stdout + out.stderr
    edits = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(edits) == {"REPLACE_ME_REGISTRY", "REPLACE_ME_ACCOUNT_ID", "REPLACE_ME_SECURITY_GROUP",
                          "REPLACE_ME_BUCKET"}
    assert edits["REPLACE_ME_REGISTRY"].endswith(f".dkr.ecr.{REGION}.amazonaws.com")
    ec2, iam, s3, ssm, rds = (boto3.client(s, region_name=REGION) for s in ("ec2", "iam", "s3", "ssm", "rds"))
    groups = {g["GroupName"]: g for g in ec2.describe_security_groups()["SecurityGroups"]}
    cluster, server_group = groups["tmcl-cluster"], groups["tmcl-mlflow"]
    assert cluster["GroupId"] == edits["REPLACE_ME_SECURITY_GROUP"]
    ssh = [p for p in cluster["IpPermissions"] if p.get("FromPort") == 22]
    assert [r["CidrIp"] for p in ssh for r in p["IpRanges"]] == ["203.0.113.7/32"]  # SSH from one address only
    assert not [r for g in groups.values() for p in g["IpPermissions"] for r in p.get("IpRanges", [])
                if r["CidrIp"] == "0.0.0.0/0"]

    def rules(group):
        return [(p["FromPort"], [g["GroupId"] for g in p["UserIdGroupPairs"]]) for p in group["IpPermissions"]]

    # the nodes (and a tunnel through the head) reach the tracking server's port, the server alone the database
    assert rules(server_group) == [(5000, [cluster["GroupId"]])] and not server_group["IpPermissions"][0]["IpRanges"]
    assert rules(groups["tmcl-db"]) == [(5432, [server_group["GroupId"]])]
    for role in ("tmcl-head", "tmcl-worker", "tmcl-mlflow"):
        policy = json.loads(json.dumps(iam.get_role_policy(RoleName=role, PolicyName=role)["PolicyDocument"]))
        assert "REPLACE_ME" not in json.dumps(policy) and "my-tmcl" in json.dumps(policy)
        assert iam.get_instance_profile(InstanceProfileName=role)["InstanceProfile"]["Roles"][0]["RoleName"] == role
    head = json.dumps(iam.get_role_policy(RoleName="tmcl-head", PolicyName="tmcl-head")["PolicyDocument"])
    assert '"ec2:*"' not in head  # scoped to what the autoscaler does
    assert "admin-password" not in head and "db-password" not in head  # jobs on the head cannot read them
    # launches only in the group and VPC made here, in this region (tests/test_policies.py: the rest)
    assert f":security-group/{cluster['GroupId']}" in head and f":vpc/{cluster['VpcId']}" in head
    assert f"arn:aws:ec2:{REGION}:" in head and "arn:aws:ec2:*:" not in head
    # the tracking server's instance: its own role, its own group, IMDSv2, no SSH key, not the cluster's tag
    # (the head's autoscaler, which ends this cluster's nodes, cannot end it)
    (server,) = server_instances(ec2)
    assert server["State"]["Name"] == "running" and server["InstanceType"] == "t3.small"
    assert server["IamInstanceProfile"]["Arn"].endswith(":instance-profile/tmcl-mlflow")
    assert [g["GroupId"] for g in server["SecurityGroups"]] == [server_group["GroupId"]]
    assert server["MetadataOptions"]["HttpTokens"] == "required" and "KeyName" not in server
    assert "ray-cluster-name" not in {t["Key"] for t in server["Tags"]}
    ami = ssm.get_parameter(Name="/aws/service/ami-amazon-linux-latest/al2023-ami-kernel-default-x86_64")
    assert server["ImageId"] == ami["Parameter"]["Value"]
    user_data = ec2.describe_instance_attribute(InstanceId=server["InstanceId"], Attribute="userData")
    user_data = base64.b64decode(user_data["UserData"]["Value"]).decode()
    assert f"aws s3 cp --region {REGION} s3://my-tmcl/setup/mlflow/start-mlflow.sh" in user_data
    assert not re.findall(r"@[A-Z_]+@", user_data)  # every place filled in
    ip = server["PrivateIpAddress"]
    assert f"the jobs' tracking URI: https://tmcl-job@{ip}:5000" in out.stdout
    # TLS: the CA's certificate in the bucket and at --ca-out, its key in SSM (which no role reads:
    # tests/test_policies.py); the server's certificate for its address and a tunnel's localhost, its key in SSM
    ca = s3.get_object(Bucket="my-tmcl", Key="setup/tls/ca.pem")["Body"].read()
    assert ca_out.read_bytes() == ca and f"MLFLOW_TRACKING_SERVER_CERT_PATH={ca_out}" in out.stdout
    cert = s3.get_object(Bucket="my-tmcl", Key="setup/mlflow/server.pem")["Body"].read()
    issued = x509.load_pem_x509_certificate(cert)
    issued.verify_directly_issued_by(x509.load_pem_x509_certificate(ca))
    sans = issued.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(a) for a in sans.get_values_for_type(x509.IPAddress)} == {ip, "127.0.0.1"}
    assert "localhost" in sans.get_values_for_type(x509.DNSName)
    key = ssm.get_parameter(Name="/tmcl/mlflow/tls-key", WithDecryption=True)["Parameter"]
    assert key["Type"] == "SecureString" and "PRIVATE KEY" in key["Value"]
    assert "PRIVATE KEY" not in ca_out.read_text() and "PRIVATE KEY" not in cert.decode()
    assert ssm.get_parameter(Name="/tmcl/tls/ca-key", WithDecryption=True)["Parameter"]["Type"] == "SecureString"
    db = rds.describe_db_instances(DBInstanceIdentifier="tmcl-mlflow")["DBInstances"][0]
    assert db["BackupRetentionPeriod"] == 7 and db["DeletionProtection"] and not db["PubliclyAccessible"]
    assert db["EngineVersion"] == "13.4" and "database tmcl-mlflow: PostgreSQL 13.4" in out.stdout  # offered, not pinned
    # every overwritten checkpoint's old version expires
    (rule,) = s3.get_bucket_lifecycle_configuration(Bucket="my-tmcl")["Rules"]
    assert rule["Status"] == "Enabled" and rule["NoncurrentVersionExpiration"]["NoncurrentDays"] == 30
    assert s3.get_bucket_versioning(Bucket="my-tmcl")["Status"] == "Enabled"
    assert s3.get_object(Bucket="my-tmcl", Key="setup/idle-stop.sh")["Body"].read() == \
        (ROOT / "docker" / "aws" / "idle-stop.sh").read_bytes()
    assert ours(ssm) == {f"/tmcl/mlflow/{n}" for n in ("db-password", "admin-password", "flask-secret", "job-password",
                                                   "tls-key")} | {"/tmcl/tls/ca-key"}
    script = s3.get_object(Bucket="my-tmcl", Key="setup/mlflow/start-mlflow.sh")["Body"].read().decode()
    assert not re.findall(r"@[A-Z_]+@", script), re.findall(r"@[A-Z_]+@", script)  # every place filled in
    host = db["Endpoint"]["Address"]
    assert f'DB_URI="postgresql://mlflow@{host}:5432/mlflow?sslmode=verify-full&sslrootcert=/run/secrets/rds-ca.pem"' \
        in script
    assert f"https://truststore.pki.rds.amazonaws.com/{REGION}/{REGION}-bundle.pem" in script
    # again: nothing new, the same values, the same server and certificate
    again = setup(*UP, "--ssh-cidr", "203.0.113.7/32", "--ca-out", str(ca_out))
    assert again.returncode == 0 and json.loads(again.stdout.strip().splitlines()[-1]) == edits
    assert "made" not in again.stdout.replace("made;", "") and "revoked" not in again.stdout
    assert "issued" not in again.stdout and "launched" not in again.stdout and "rebooted" not in again.stdout
    assert [i["InstanceId"] for i in server_instances(ec2)] == [server["InstanceId"]]
    assert s3.get_object(Bucket="my-tmcl", Key="setup/mlflow/server.pem")["Body"].read() == cert
    # again from another address: SSH from the new one alone
    moved = setup(*UP, "--ssh-cidr", "198.51.100.9/32", "--ca-out", str(ca_out))
    assert moved.returncode == 0, moved.stdout + moved.stderr
    assert ssh_from(ec2) == ["198.51.100.9/32"]
    assert "SSH from 203.0.113.7/32 revoked" in moved.stdout
    assert json.loads(moved.stdout.strip().splitlines()[-1]) == edits
    # a snapshot, then down: the cluster's parts go; the data (database, secrets, bucket, groups) and the
    # tracking server (its instance and role) stay, the database and the server stopped (both bill by the hour)
    assert setup("snapshot").returncode == 0
    assert rds.describe_db_snapshots(DBInstanceIdentifier="tmcl-mlflow")["DBSnapshots"]
    out = setup("down", "--bucket", "my-tmcl")
    assert out.returncode == 0, out.stdout + out.stderr
    assert [r["RoleName"] for r in iam.list_roles()["Roles"] if r["RoleName"].startswith("tmcl-")] == ["tmcl-mlflow"]
    db = rds.describe_db_instances(DBInstanceIdentifier="tmcl-mlflow")["DBInstances"][0]
    assert db["DBInstanceStatus"] == "stopped" and "database tmcl-mlflow: stopped" in out.stdout
    assert [i["State"]["Name"] for i in server_instances(ec2)] == ["stopped"]
    assert f"tracking server {server['InstanceId']}: stopped" in out.stdout
    assert "kept: the database tmcl-mlflow, the tracking server's instance (stopped)" in out.stdout
    # up again: the same server started, the same address and certificate (nothing issued)
    back = setup(*UP, "--ssh-cidr", "198.51.100.9/32", "--ca-out", str(ca_out))
    assert back.returncode == 0, back.stdout + back.stderr
    assert f"tracking server {server['InstanceId']}: started again" in back.stdout and "issued" not in back.stdout
    assert [(i["InstanceId"], i["State"]["Name"]) for i in server_instances(ec2)] == [(server["InstanceId"], "running")]
    assert rds.describe_db_instances(DBInstanceIdentifier="tmcl-mlflow")["DBInstances"][0]["DBInstanceStatus"] == \
        "available"
    assert setup("down", "--bucket", "my-tmcl").returncode == 0
    # down --delete-data on the stopped database and server: the server terminated; the database started,
    # waited for, unprotected, deleted after a final snapshot of a name of its own, waited for until gone
    out = setup("down", "--bucket", "my-tmcl", "--delete-data")
    assert out.returncode == 0, out.stdout + out.stderr
    found = re.search(r"removed database tmcl-mlflow \(its final snapshot: (tmcl-mlflow-final-\d{8}-\d{6})\)",
                      out.stdout)
    assert found, out.stdout
    assert "stopped, started for its final snapshot" in out.stdout
    assert f"tracking server {server['InstanceId']}: terminated" in out.stdout
    assert [i["State"]["Name"] for i in server_instances(ec2)] == ["terminated"]
    snap = rds.describe_db_snapshots(DBSnapshotIdentifier=found.group(1))["DBSnapshots"][0]
    assert snap["DBInstanceIdentifier"] == "tmcl-mlflow"
    with pytest.raises(rds.exceptions.DBInstanceNotFoundFault):
        rds.describe_db_instances(DBInstanceIdentifier="tmcl-mlflow")
    assert not {"tmcl-cluster", "tmcl-mlflow", "tmcl-db"} & \
        {g["GroupName"] for g in ec2.describe_security_groups()["SecurityGroups"]}
    assert not [r for r in iam.list_roles()["Roles"] if r["RoleName"].startswith("tmcl-")]
    assert not ours(ssm)
    assert "my-tmcl" not in {b["Name"] for b in s3.list_buckets()["Buckets"]}


def test_a_certificate_that_no_longer_fits_is_issued_again_and_served(aws):
    """A certificate about to expire: `up` issues a new one and reboots the running server to serve it (its
    start script reads it at every boot). A server terminated by hand: `up` launches another, whose first
    boot waits for its own certificate (the old one, for the old address, is removed before the launch)."""
    import boto3
    from cryptography import x509

    sys.path.insert(0, str(SETUP.parent))
    import setup as aws_setup

    assert setup(*UP, "--ssh-cidr", "203.0.113.7/32").returncode == 0
    ec2, s3, ssm = (boto3.client(s, region_name=REGION) for s in ("ec2", "s3", "ssm"))
    (first,) = server_instances(ec2)
    ca_key = ssm.get_parameter(Name="/tmcl/tls/ca-key", WithDecryption=True)["Parameter"]["Value"].encode()
    ca = s3.get_object(Bucket="my-tmcl", Key="setup/tls/ca.pem")["Body"].read()
    _, short = aws_setup.server_cert(ca_key, ca, aws_setup.server_names(first), days=10)
    s3.put_object(Bucket="my-tmcl", Key="setup/mlflow/server.pem", Body=short)
    out = setup(*UP, "--ssh-cidr", "203.0.113.7/32")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "the tracking server's certificate issued" in out.stdout
    assert f"tracking server {first['InstanceId']}: rebooted to serve the new certificate" in out.stdout
    renewed = s3.get_object(Bucket="my-tmcl", Key="setup/mlflow/server.pem")["Body"].read()
    assert aws_setup.cert_covers(renewed, ca, aws_setup.server_names(first))
    ec2.terminate_instances(InstanceIds=[first["InstanceId"]])
    out = setup(*UP, "--ssh-cidr", "203.0.113.7/32")
    assert out.returncode == 0, out.stdout + out.stderr
    (second,) = [i for i in server_instances(ec2) if i["State"]["Name"] == "running"]
    assert second["InstanceId"] != first["InstanceId"] and "launched" in out.stdout and "rebooted" not in out.stdout
    cert = x509.load_pem_x509_certificate(s3.get_object(Bucket="my-tmcl", Key="setup/mlflow/server.pem")["Body"].read())
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert second["PrivateIpAddress"] in {str(a) for a in sans.get_values_for_type(x509.IPAddress)}
    assert s3.get_object(Bucket="my-tmcl", Key="setup/tls/ca.pem")["Body"].read() == ca  # the clients' CA file holds


def test_a_database_reached_from_the_cluster_before_is_reached_from_the_server_alone(aws):
    """A set-up made when the server ran on the head (the database open to the cluster's group): `up` moves
    the database's rule to the tracking server's group."""
    import boto3

    ec2 = boto3.client("ec2", region_name=REGION)
    vpc = ec2.describe_vpcs(Filters=[{"Name": "isDefault", "Values": ["true"]}])["Vpcs"][0]["VpcId"]
    cluster = ec2.create_security_group(GroupName="tmcl-cluster", Description="x", VpcId=vpc)["GroupId"]
    db = ec2.create_security_group(GroupName="tmcl-db", Description="x", VpcId=vpc)["GroupId"]
    ec2.authorize_security_group_ingress(GroupId=db, IpPermissions=[
        {"IpProtocol": "tcp", "FromPort": 5432, "ToPort": 5432, "UserIdGroupPairs": [{"GroupId": cluster}]}])
    out = setup(*UP, "--ssh-cidr", "203.0.113.7/32")
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"security group tmcl-db: port 5432 from {cluster} revoked" in out.stdout
    server = next(g for g in ec2.describe_security_groups()["SecurityGroups"] if g["GroupName"] == "tmcl-mlflow")
    perms = ec2.describe_security_groups(GroupIds=[db])["SecurityGroups"][0]["IpPermissions"]
    assert [[g["GroupId"] for g in p["UserIdGroupPairs"]] for p in perms] == [[server["GroupId"]]]
    assert (Path(os.environ["HOME"]) / ".tmcl" / "mlflow-ca.pem").is_file()  # --ca-out's default


def test_an_account_without_a_default_vpc_is_refused_in_one_line_with_the_fix(aws):
    """An account (or region) whose default VPC was deleted: `up` says how to make one, and once made it
    goes on."""
    import boto3

    ec2 = boto3.client("ec2", region_name=REGION)
    vpc = ec2.describe_vpcs(Filters=[{"Name": "isDefault", "Values": ["true"]}])["Vpcs"][0]["VpcId"]
    for s in ec2.describe_subnets(Filters=[{"Name": "vpc-id", "Values": [vpc]}])["Subnets"]:
        ec2.delete_subnet(SubnetId=s["SubnetId"])
    for g in ec2.describe_internet_gateways(Filters=[{"Name": "attachment.vpc-id", "Values": [vpc]}])["InternetGateways"]:
        ec2.detach_internet_gateway(InternetGatewayId=g["InternetGatewayId"], VpcId=vpc)
        ec2.delete_internet_gateway(InternetGatewayId=g["InternetGatewayId"])
    ec2.delete_vpc(VpcId=vpc)
    out = setup(*UP, "--ssh-cidr", "203.0.113.7/32")
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.strip().splitlines() == [
        f"python docker/aws/setup.py up: no default VPC in {REGION} (Ray's AWS provider and this script use it): "
        f"make one with `aws ec2 create-default-vpc --region {REGION}`, then run this again"]
    ec2.create_default_vpc()
    out = setup(*UP, "--ssh-cidr", "203.0.113.7/32")
    assert out.returncode == 0, out.stdout + out.stderr
    assert ssh_from(ec2) == ["203.0.113.7/32"]


def test_the_database_version_is_one_rds_offers(aws):
    """The default major (16) where RDS offers none of it (moto offers 13 alone): one line naming what it
    offers and the option, before the database is made."""
    import boto3

    out = setup("up", "--bucket", "my-tmcl", "--ssh-cidr", "203.0.113.7/32")
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert ("RDS offers no PostgreSQL 16.x in us-west-2 (it offers 13): give `--postgres-major` one of those"
            in out.stderr)
    assert not boto3.client("rds", region_name=REGION).describe_db_instances()["DBInstances"]


def test_the_quota_step_asks_for_what_the_documented_sweep_uses():
    """Spot vCPUs for the spot type's nodes, on-demand vCPUs for the fallback's, from the cluster file (all
    capped by its max_workers); the guide quotes the same."""
    import importlib.util

    import yaml

    spec = importlib.util.spec_from_file_location("aws_setup", SETUP)
    aws_setup = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(aws_setup)
    cfg = yaml.safe_load((ROOT / "docker" / "cluster.yaml").read_text())
    need = {"spot": 0, "on-demand": 0}
    for t in cfg["available_node_types"].values():
        if t.get("resources", {}).get("GPU"):
            spot = (t["node_config"].get("InstanceMarketOptions") or {}).get("MarketType") == "spot"
            assert t["node_config"]["InstanceType"] == "g5.xlarge"  # 4 vCPUs
            need["spot" if spot else "on-demand"] += 4 * min(t["max_workers"], cfg["max_workers"])
    assert {"spot" if "Spot" in n else "on-demand": v for n, v in aws_setup.QUOTAS.values()} == need
    guide = (ROOT / "docs" / "cluster.md").read_text()
    assert f"{need['spot']} spot vCPUs" in guide and f"{need['on-demand']} on-demand vCPUs" in guide


def test_ssh_from_anywhere_is_refused():
    out = subprocess.run([sys.executable, str(SETUP), "up", "--region", REGION, "--bucket", "b", "--ssh-cidr",
                          "0.0.0.0/0"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "must not be the whole internet" in out.stderr


def test_a_jobs_tracking_password_comes_from_ssm_by_name(aws, monkeypatch):
    """The job's runtime environment carries the parameter's name; each process reads the password with its
    role (here: moto's), and a URI that names the user alone gets it, in memory."""
    import boto3

    from workers.infra.tracking import TrackingError, resolve_uri

    boto3.client("ssm", region_name=REGION).put_parameter(Name="/tmcl/mlflow/job-password", Type="SecureString",
                                                          Value="fr0m-ssm")
    monkeypatch.delenv("TMCL_TRACKING_PASSWORD_FILE", raising=False)
    monkeypatch.setenv("TMCL_TRACKING_PASSWORD_SSM", "/tmcl/mlflow/job-password")
    assert resolve_uri("http://tmcl-job@10.0.1.5:5000") == "http://tmcl-job:fr0m-ssm@10.0.1.5:5000"
    monkeypatch.setenv("TMCL_TRACKING_PASSWORD_SSM", "/tmcl/mlflow/nothing-here")
    with pytest.raises(TrackingError, match="TMCL_TRACKING_PASSWORD_SSM=/tmcl/mlflow/nothing-here: cannot read it"):
        resolve_uri("http://tmcl-job@10.0.1.5:5000")


class _Metadata:
    """An IMDSv2 instance metadata service of one node in ``region`` on 127.0.0.1: a token for a PUT, the
    region for a GET that carries it (what an EC2 node's processes read; a request without the token: 401)."""

    def __init__(self, region: str):
        import http.server
        import threading

        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_PUT(self):
                ok = self.path == "/latest/api/token" and self.headers.get("X-aws-ec2-metadata-token-ttl-seconds")
                self._send(200 if ok else 400, "t0ken" if ok else "")

            def do_GET(self):
                if self.headers.get("X-aws-ec2-metadata-token") != "t0ken":
                    return self._send(401, "")
                found = self.path == "/latest/meta-data/placement/region"
                self._send(200 if found else 404, region if found else "")

            def _send(self, code, body):
                outer.requests.append((self.command, self.path))
                self.send_response(code)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body.encode())

            def log_message(self, *args):
                pass

        self.requests: list[tuple[str, str]] = []
        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self):
        self.server.shutdown()


def test_a_jobs_ssm_password_is_read_in_the_nodes_region_when_the_job_names_none(aws, monkeypatch):
    """A job's processes on a cluster node get no AWS_DEFAULT_REGION from the cluster: the region comes from
    the node's instance metadata (IMDSv2), and without either the refusal is one line naming the fix."""
    import boto3

    from workers.infra.tracking import TrackingError, resolve_uri

    boto3.client("ssm", region_name=REGION).put_parameter(Name="/tmcl/mlflow/job-password", Type="SecureString",
                                                          Value="fr0m-ssm")
    for name in ("AWS_DEFAULT_REGION", "AWS_REGION", "TMCL_TRACKING_PASSWORD_FILE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("TMCL_TRACKING_PASSWORD_SSM", "/tmcl/mlflow/job-password")
    with pytest.raises(TrackingError, match=re.escape("no AWS region to read it in: set AWS_DEFAULT_REGION")):
        resolve_uri("http://tmcl-job@10.0.1.5:5000")  # metadata off (the suite's setting): no region anywhere
    metadata = _Metadata(REGION)
    try:
        monkeypatch.delenv("AWS_EC2_METADATA_DISABLED", raising=False)
        monkeypatch.setenv("AWS_EC2_METADATA_SERVICE_ENDPOINT", metadata.url)
        assert resolve_uri("http://tmcl-job@10.0.1.5:5000") == "http://tmcl-job:fr0m-ssm@10.0.1.5:5000"
        assert ("GET", "/latest/meta-data/placement/region") in metadata.requests
    finally:
        metadata.close()


def test_the_jobs_runtime_env_carries_the_clusters_region():
    from workers.infra import runtime_env

    out = subprocess.run([sys.executable, "-m", "workers.infra.runtime_env", "--tracking-password-ssm", "/tmcl/x"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    env = json.loads(out.stdout)["env_vars"]
    assert env["AWS_DEFAULT_REGION"] == env["AWS_REGION"] == runtime_env.cluster_region() == "us-west-2"
    out = subprocess.run([sys.executable, "-m", "workers.infra.runtime_env", "--region", "eu-central-1"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert json.loads(out.stdout)["env_vars"]["AWS_DEFAULT_REGION"] == "eu-central-1"


@pytest.mark.runtime
@pytest.mark.slow  # a smoke run against a tracking server whose artifacts are on S3: ~1 minute
def test_the_tracking_server_keeps_artifacts_on_s3(aws, tmp_path):
    """`mlflow server --artifacts-destination s3://...` (as the head runs it): a run's model, checkpoints and
    tables go to the bucket through the server; the client never holds the bucket's credentials."""
    import boto3

    from runs import tmcl

    boto3.client("s3", region_name=REGION).create_bucket(Bucket="my-tmcl",
                                                         CreateBucketConfiguration={"LocationConstraint": REGION})
    with mlflow_server(tmp_path / "srv.db", "--artifacts-destination", "s3://my-tmcl/mlflow") as url:
        client_env = {k: "" for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "MLFLOW_S3_ENDPOINT_URL")}
        out = tmcl("train", "--env", "pendulum", "--preset", "smoke", "--no-progress", "--tracking-uri", url,
                   "--run-dir", "run", cwd=tmp_path, timeout=300, env=client_env)
        assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    keys = [o["Key"] for o in boto3.client("s3", region_name=REGION).list_objects_v2(Bucket="my-tmcl")["Contents"]]
    assert any(k.endswith("model/model.pt") for k in keys) and any(k.endswith("returns.csv") for k in keys), keys
    assert any("/assignment/iter_000.csv" in k for k in keys)


@pytest.mark.runtime
@pytest.mark.extended  # two smoke trials, Ctrl-C during the second, the resume: 3-10 minutes on 2 cores
def test_a_sweep_whose_tune_storage_is_s3_is_interrupted_and_resumed_from_there(aws, tmp_path):
    """`tmcl sweep --storage-path s3://...` (as a cluster's sweep runs): Ctrl-C while its second trial hangs
    after its first checkpoint; the message names the s3:// sweep directory, `tmcl sweep --resume` of that
    URI finishes the second trial in its own run from its checkpoint there, and the first is not rerun."""
    import boto3

    from workers.infra import faults

    from runs import runs_of, signal_at, start, tmcl

    s3 = boto3.client("s3", region_name=REGION)
    s3.create_bucket(Bucket="my-tmcl", CreateBucketConfiguration={"LocationConstraint": REGION})
    tmp, ray_tmp = Path(tempfile.mkdtemp(prefix="tmcls-", dir="/tmp")), Path(f"/tmp/tmclq-{os.getpid()}")
    env = {"TMPDIR": str(tmp), "RAY_TMPDIR": str(ray_tmp)}
    args = ["--env", "pendulum", "--preset", "smoke", "--seeds", "1", "--set", "run.iterations=3",
            "--only", "tmcl-H2,tmcl-H3", "--storage-path", "s3://my-tmcl/tune", "--max-concurrent", "1"]
    try:
        proc = start("sweep", "ablate-heads", *args, cwd=tmp_path,
                     env={faults.ENV: "after_collect:1:hang", faults.WHERE_ENV: "model.num_heads=3", **env})
        out = signal_at(proc, "fault point after_collect:1: hang", signal.SIGINT, timeout=240)
        assert proc.returncode == 130, out[-4000:]
        found = re.search(r"continue it with `tmcl sweep --resume (s3://my-tmcl/tune/ablate-heads-\S+)`", out)
        assert found, out[-4000:]
        keys = [o["Key"] for o in s3.list_objects_v2(Bucket="my-tmcl", Prefix="tune/")["Contents"]]
        assert any(k.endswith("tmcl_sweep.json") for k in keys), keys  # the sweep's own state, beside Tune's
        c, runs = runs_of(tmp_path, "sweep-ablate-heads")
        stopped = next(r for r in runs if r.data.params.get("swept.model.num_heads") == "3")
        finished = next(r for r in runs if r.data.params.get("swept.model.num_heads") == "2")
        assert (stopped.info.status, finished.info.status) == ("KILLED", "FINISHED")
        out = tmcl("sweep", "--resume", found.group(1), cwd=tmp_path, env=env, timeout=900)
        assert out.returncode == 0, (out.stdout + out.stderr)[-4000:]
        c, runs = runs_of(tmp_path, "sweep-ablate-heads")
        children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
        assert sorted(r.data.params["swept.model.num_heads"] for r in children) == ["2", "3"]
        assert all(r.info.status == "FINISHED" for r in runs)
        again = next(r for r in children if r.data.params["swept.model.num_heads"] == "3")
        assert again.info.run_id == stopped.info.run_id  # continued from its checkpoint on S3, in its own run
        assert sorted(m.step for m in c.get_metric_history(again.info.run_id, "test/return")) == [40, 80, 120]
        assert c.get_run(finished.info.run_id).info.end_time == finished.info.end_time  # not rerun
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(ray_tmp, ignore_errors=True)



def test_the_servers_start_waits_for_docker_and_allows_a_tunnel_from_any_local_port():
    """The tracking server's allowed Host headers: its instance's private address for the nodes, and a
    tunnel's localhost on whatever local port the user forwards (macOS keeps 5000 for AirPlay). Its start
    script runs at every boot once Docker is up (the systemd unit its first boot installs)."""
    from mlflow.server.security_utils import is_allowed_host_header

    script = (ROOT / "docker" / "aws" / "start-mlflow.sh").read_text()
    hosts = re.search(r'MLFLOW_SERVER_ALLOWED_HOSTS="([^"]+)"', script).group(1)
    hosts = hosts.replace("${HOST_IP}", "10.0.1.5").replace("${PORT}", "5000").split(",")
    for ok in ("10.0.1.5:5000", "localhost:5000", "localhost:5001", "127.0.0.1:15000"):
        assert is_allowed_host_header(hosts, ok), ok
    for refused in ("evil.example:5000", "localhost.evil.example:5001", "10.0.1.6:5000"):
        assert not is_allowed_host_header(hosts, refused), refused
    unit = (ROOT / "docker" / "aws" / "mlflow-user-data.sh").read_text()
    assert "Requires=docker.service" in unit and "After=network-online.target docker.service" in unit
    assert "WantedBy=multi-user.target" in unit and "systemctl enable --now tmcl-mlflow.service" in unit
    # TLS to the clients, with the certificate setup.py issued (its key from SSM, waited for at the first boot)
    assert '--uvicorn-opts "--ssl-keyfile /run/secrets/tls-key --ssl-certfile /run/secrets/server.pem"' in script
    wait = script.index('--name "@TLS_KEY@"')
    assert "seq 1 60" in script[wait - 200:wait] and wait < script.index("docker run")
    guide = (ROOT / "docs" / "cluster.md").read_text()
    assert "-L 5001:$SERVER_IP:5000" in guide
