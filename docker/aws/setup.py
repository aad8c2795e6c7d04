"""What a cloud cluster needs before `ray up` and after `ray down`, on AWS, as code (docs/cluster.md):

    python docker/aws/setup.py quota  --region us-west-2            # step 0: may this account run the GPUs?
    python docker/aws/setup.py up     --region us-west-2 --bucket my-tmcl --ssh-cidr 203.0.113.7/32
    python docker/aws/setup.py snapshot --region us-west-2          # a backup of the tracking database, now
    python docker/aws/setup.py down   --region us-west-2 --bucket my-tmcl [--delete-data]

``up`` makes, where missing (run it again and it changes nothing but the SSH rule, to a new ``--ssh-cidr``):
- the bucket (Tune's storage and MLflow's artifacts), versioned, public access blocked, overwritten or
  deleted versions expiring after ``NONCURRENT_DAYS`` days (a lifecycle rule);
- three security groups in the region's default VPC (none there: refused with the command that makes one):
  the cluster's ``tmcl-cluster``: SSH from ``--ssh-cidr`` alone (an earlier address's rule revoked), the
  nodes to each other, nothing else (Ray's autoscaler would otherwise make one open to the world on port 22);
  the tracking server's ``tmcl-mlflow``: its port (``SERVER_PORT``) from the cluster's group alone (the nodes,
  and a tunnel through the head); the database's ``tmcl-db``: PostgreSQL from the tracking server's group
  alone;
- the roles and instance profiles ``tmcl-head``, ``tmcl-worker`` (the nodes) and ``tmcl-mlflow`` (the
  tracking server's instance: the one role that reads the admin's, the database's and Flask's secrets and
  the server's TLS key), docker/aws/*-policy.json;
- the registry's repositories ``tmcl-platform`` (the nodes' image) and ``tmcl-mlflow`` (the server's);
- the tracking server's secrets in SSM Parameter Store (SecureString, random): the database's password,
  MLflow's admin, Flask's key, and the jobs' own user ``tmcl-job``;
- its database: PostgreSQL on RDS (``tmcl-mlflow``, the newest version of major ``PG_MAJOR``, or
  ``--postgres-major``, that RDS offers in the region), seven days of automated backups, deletion protected: it outlives `ray down`
  (where ``down`` stopped it, ``up`` starts it again);
- the start scripts in the bucket: the head's idle stop (docker/aws/idle-stop.sh), and the tracking server's
  (docker/aws/start-mlflow.sh, filled in), which its instance runs at every boot;
- the tracking server's instance ``tmcl-mlflow`` (``SERVER_TYPE``, Amazon Linux 2023, no SSH key, IMDSv2),
  launched with its role in its group (where ``down`` stopped it, ``up`` starts it again);
- TLS between the clients and that server: a CA of the project's own (its key in SSM, ``CA_KEY``, which no
  role may read: only whoever runs this script) and the server's certificate, for its private address and
  a tunnel's localhost, its key in SSM for the server's role alone; the CA's certificate (public) in the
  bucket for the nodes and in ``--ca-out`` for you. A certificate that no longer names the server's address,
  or that expires within ``RENEW_DAYS`` days, is issued again (and the server restarted to take it).
Then it prints what goes at the EDIT places of docker/cluster.yaml, the jobs' tracking URI and the CA file.

``down`` removes what ``up`` made but the data and the tracking server (the database, the server's stopped
instance and its role, the secrets, the bucket, and the three security groups, which the database's and the
server's need), and stops the database and the server's instance (both bill by the hour while they run; RDS
starts a stopped database again by itself after seven days). ``--delete-data`` removes the data too: the
server's instance terminated, the database deleted with a final snapshot of a name of its own
(``tmcl-mlflow-final-<UTC time>``), once RDS has it available, then waited for until it is gone, the secrets
and the TLS keys. It lists the key pairs Ray's autoscaler made for you to delete. Run it after `ray down`: a
group still in use by a node cannot go.

Every call goes through boto3, so ``AWS_ENDPOINT_URL`` points it at another endpoint: tests/test_s3.py runs
it against moto's server on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import secrets
import sys
import time
from pathlib import Path

import images  # step 2, the images: docker/aws/images.py
from basics import HERE, REPOSITORIES, SetupError, client, delete_role, say

CLUSTER = "tmcl"
NODE_ROLES = ("tmcl-head", "tmcl-worker")
SERVER = "tmcl-mlflow"  # the tracking server's instance (its Name tag), role, instance profile and group
ROLES = (*NODE_ROLES, SERVER)
PARAMS = "/tmcl/mlflow"
SECRETS = ("db-password", "admin-password", "flask-secret", "job-password")
TLS_KEY = f"{PARAMS}/tls-key"  # the server certificate's private key: the server's role alone reads it
CA_KEY = "/tmcl/tls/ca-key"  # the CA's private key: no role reads it (docker/aws/*-policy.json name none)
CA_CERT, SERVER_CERT = "setup/tls/ca.pem", "setup/mlflow/server.pem"  # in the bucket: public certificates
DATABASE = "tmcl-mlflow"
GROUPS = ("tmcl-cluster", "tmcl-mlflow", "tmcl-db")  # each names the one before it in a rule
SERVER_PORT = 5000
SERVER_TYPE = "t3.small"  # 2 vCPUs (burstable), 2 GiB: MLflow's 2 workers with the basic-auth app
SERVER_DISK_GB = 16  # Amazon Linux (~2 GB) and the server's image (a few hundred MB)
# Amazon Linux 2023's newest AMI in the region, from AWS's public SSM parameter (Docker from its packages)
SERVER_AMI = "/aws/service/ami-amazon-linux-latest/al2023-ami-kernel-default-x86_64"
CA_DAYS, CERT_DAYS, RENEW_DAYS = 3650, 365, 30
PG_MAJOR = "16"  # the tracking database's PostgreSQL major version (--postgres-major); the minor: the newest RDS offers
NONCURRENT_DAYS = 30  # how long the bucket keeps an overwritten or deleted object's old version
# the cluster file's GPU nodes (docker/cluster.yaml): g5.xlarge, 4 vCPUs each; the documented sweep
# (--max-concurrent 4) runs on up to 4 spot nodes (gpu-spot), on demand (gpu-ondemand, at most 2) only where
# spot cannot be had (tests/test_s3.py checks these against the cluster file)
QUOTAS = {"L-3819A6DF": ("All G and VT Spot Instance Requests", 4 * 4),
          "L-DB2E81BA": ("Running On-Demand G and VT instances", 2 * 4)}


# ----- step 0: the GPU quota ------------------------------------------------------------------------------
def quota(region: str) -> int:
    """Exit 2 with the request to make where the account may not run the cluster's GPU nodes."""
    from botocore.exceptions import BotoCoreError, ClientError

    sq, short = client("service-quotas", region), []
    for code, (name, needed) in QUOTAS.items():
        request = (f"aws service-quotas request-service-quota-increase --region {region} --service-code ec2 "
                   f"--quota-code {code} --desired-value {needed}")
        try:
            try:
                value = sq.get_service_quota(ServiceCode="ec2", QuotaCode=code)["Quota"]["Value"]
            except sq.exceptions.NoSuchResourceException:  # never changed: the default applies
                value = sq.get_aws_default_service_quota(ServiceCode="ec2", QuotaCode=code)["Quota"]["Value"]
        except (BotoCoreError, ClientError) as e:
            say(f"{name} ({code}) in {region}: cannot be read ({str(e).splitlines()[0][:160]}); see it in the "
                "console (Service Quotas, Amazon EC2), and ask for more where it is under "
                f"{needed} vCPUs")
            short.append(request)
            continue
        enough = value >= needed
        say(f"{name} ({code}) in {region}: {value:g} vCPUs, the cluster needs {needed}: {'enough' if enough else 'too few'}")
        if not enough:
            short.append(request)
    if short:
        say("ask for more before `ray up` (new accounts start at 0; AWS answers within hours to days):")
        for line in short:
            print(f"  {line}")
        return 2
    return 0


# ----- up -------------------------------------------------------------------------------------------------
def up(region: str, bucket: str, ssh_cidr: str, postgres_major: str = PG_MAJOR,
       ca_out: str | Path = "~/.tmcl/mlflow-ca.pem") -> dict[str, str]:
    account = client("sts", region).get_caller_identity()["Account"]
    _bucket(region, bucket)
    group, server_group, db_group = _groups(region, ssh_cidr)
    _roles(region, account, bucket, group)
    registry = _repositories(region, account)
    _secrets(region)
    host = _database(region, db_group, postgres_major)
    _start_scripts(region, bucket, registry, host)
    server, launched = _server(region, bucket, server_group)
    ca = _tls(region, bucket, server, restart=not launched)
    ca_file = Path(ca_out).expanduser()
    try:
        ca_file.parent.mkdir(parents=True, exist_ok=True)
        ca_file.write_bytes(ca)
    except OSError as e:
        raise SetupError(f"--ca-out {ca_out}: cannot write it ({e.strerror or e}); give a path you can write (the "
                         f"CA certificate is also at s3://{bucket}/{CA_CERT})") from None
    edits = {"REPLACE_ME_REGISTRY": registry, "REPLACE_ME_ACCOUNT_ID": account,
             "REPLACE_ME_SECURITY_GROUP": group, "REPLACE_ME_BUCKET": bucket}
    say("docker/cluster.yaml's EDIT places (and ImageId: docs/cluster.md, 'The machine image'):")
    for k, v in edits.items():
        print(f"  {k} -> {v}")
    print(f"  the jobs' tracking URI: https://tmcl-job@{server['PrivateIpAddress']}:{SERVER_PORT}, its password the "
          f"SSM parameter {PARAMS}/job-password (TMCL_TRACKING_PASSWORD_SSM={PARAMS}/job-password in the job's "
          "runtime env); the nodes verify the server with the CA certificate the cluster file mounts")
    print(f"  your client's CA certificate: {ca_file} (MLFLOW_TRACKING_SERVER_CERT_PATH={ca_file})")
    return edits


def _bucket(region: str, bucket: str) -> None:
    """The bucket, versioned (a checkpoint overwritten by mistake can be had back), its old versions expiring
    (every overwritten checkpoint would otherwise be kept and billed)."""
    s3 = client("s3", region)
    try:
        s3.head_bucket(Bucket=bucket)
        say(f"bucket {bucket}: there")
    except s3.exceptions.ClientError:
        where = {} if region == "us-east-1" else {"CreateBucketConfiguration": {"LocationConstraint": region}}
        s3.create_bucket(Bucket=bucket, **where)
        say(f"bucket {bucket}: made")
    s3.put_bucket_versioning(Bucket=bucket, VersioningConfiguration={"Status": "Enabled"})
    s3.put_public_access_block(Bucket=bucket, PublicAccessBlockConfiguration={
        "BlockPublicAcls": True, "IgnorePublicAcls": True, "BlockPublicPolicy": True, "RestrictPublicBuckets": True})
    s3.put_bucket_lifecycle_configuration(Bucket=bucket, LifecycleConfiguration={"Rules": [
        {"ID": "tmcl-old-versions", "Status": "Enabled", "Filter": {"Prefix": ""},
         "NoncurrentVersionExpiration": {"NoncurrentDays": NONCURRENT_DAYS},
         "AbortIncompleteMultipartUpload": {"DaysAfterInitiation": 7}}]})


def _group_id(ec2, name: str) -> str | None:
    found = ec2.describe_security_groups(Filters=[{"Name": "group-name", "Values": [name]}])["SecurityGroups"]
    return found[0]["GroupId"] if found else None


def _default_vpc(ec2, region: str) -> str:
    vpcs = ec2.describe_vpcs(Filters=[{"Name": "isDefault", "Values": ["true"]}])["Vpcs"]
    if not vpcs:
        raise SetupError(f"no default VPC in {region} (Ray's AWS provider and this script use it): make one with "
                         f"`aws ec2 create-default-vpc --region {region}`, then run this again")
    return vpcs[0]["VpcId"]


def _ssh_rule(ec2, group: str, ssh_cidr: str) -> None:
    """SSH from ``ssh_cidr`` alone: a rule for another address (an earlier ``up``'s) is revoked."""
    perms = ec2.describe_security_groups(GroupIds=[group])["SecurityGroups"][0]["IpPermissions"]
    old = [r["CidrIp"] for p in perms if p.get("IpProtocol") == "tcp" and p.get("FromPort") == 22
           for r in p.get("IpRanges", [])]
    for cidr in old:
        if cidr != ssh_cidr:
            ec2.revoke_security_group_ingress(GroupId=group, IpPermissions=[
                {"IpProtocol": "tcp", "FromPort": 22, "ToPort": 22, "IpRanges": [{"CidrIp": cidr}]}])
            say(f"security group tmcl-cluster: SSH from {cidr} revoked")
    if ssh_cidr not in old:
        ec2.authorize_security_group_ingress(GroupId=group, IpPermissions=[
            {"IpProtocol": "tcp", "FromPort": 22, "ToPort": 22, "IpRanges": [{"CidrIp": ssh_cidr}]}])
        if old:
            say(f"security group tmcl-cluster: SSH from {ssh_cidr} allowed")


def _groups(region: str, ssh_cidr: str) -> tuple[str, str, str]:
    """The cluster's, the tracking server's and the database's groups, each reached only from the one before
    it: the nodes (and a tunnel through the head) reach the server's port, the server alone the database."""
    ec2 = client("ec2", region)
    vpc = None
    ids = {}
    what = {"tmcl-cluster": "the Ray cluster's nodes", "tmcl-mlflow": "the MLflow tracking server",
            "tmcl-db": "the tracking server's database"}
    # the port each group opens, and to which group (the cluster's: everything, to its own nodes)
    rules = {"tmcl-cluster": ("-1", None, "tmcl-cluster"), "tmcl-mlflow": ("tcp", SERVER_PORT, "tmcl-cluster"),
             "tmcl-db": ("tcp", 5432, "tmcl-mlflow")}
    for name in GROUPS:
        ids[name] = _group_id(ec2, name)
        if ids[name] is None:
            vpc = vpc or _default_vpc(ec2, region)
            ids[name] = ec2.create_security_group(GroupName=name, Description=f"tmcl-platform: {what[name]}",
                                                  VpcId=vpc)["GroupId"]
            say(f"security group {name}: made ({ids[name]})")
        else:
            say(f"security group {name}: there ({ids[name]})")
        protocol, port, source = rules[name]
        _group_rule(ec2, name, ids[name], protocol, port, ids[source])
        if name == "tmcl-cluster":
            _ssh_rule(ec2, ids[name], ssh_cidr)
    return ids["tmcl-cluster"], ids["tmcl-mlflow"], ids["tmcl-db"]


def _group_rule(ec2, name: str, gid: str, protocol: str, port: int | None, source: str) -> None:
    """``gid`` open on ``port`` to the group ``source`` alone: the rule added where missing, one for another
    group on that port revoked (an earlier layout's: the database reached from the cluster's nodes)."""
    perms = ec2.describe_security_groups(GroupIds=[gid])["SecurityGroups"][0]["IpPermissions"]
    ours = [p for p in perms if p.get("IpProtocol") == protocol and p.get("FromPort") == port]
    sources = [g["GroupId"] for p in ours for g in p.get("UserIdGroupPairs", [])]
    rule = {"IpProtocol": protocol, **({"FromPort": port, "ToPort": port} if port is not None else {})}
    for other in sources:
        if other != source:
            ec2.revoke_security_group_ingress(GroupId=gid, IpPermissions=[{**rule, "UserIdGroupPairs": [
                {"GroupId": other}]}])
            say(f"security group {name}: port {port} from {other} revoked")
    if source not in sources:
        ec2.authorize_security_group_ingress(GroupId=gid, IpPermissions=[{**rule, "UserIdGroupPairs": [
            {"GroupId": source}]}])


def policy(role: str, region: str, account: str, bucket: str, group: str, vpc: str) -> str:
    """The role's policy (docker/aws/<head|worker>-policy.json) as ``up`` puts it: the region, the account,
    the bucket, the cluster's security group and its VPC written in (docs/cluster.md, "Roles for the nodes")."""
    text = (HERE / f"{role.split('-')[1]}-policy.json").read_text()
    for key, value in (("REPLACE_ME_REGION", region), ("REPLACE_ME_ACCOUNT_ID", account),
                       ("REPLACE_ME_BUCKET", bucket), ("REPLACE_ME_SECURITY_GROUP", group), ("REPLACE_ME_VPC", vpc)):
        text = text.replace(key, value)
    return text


def _roles(region: str, account: str, bucket: str, group: str) -> None:
    """The nodes' roles and the tracking server's, each with its instance profile of the same name."""
    iam = client("iam", region)
    trust = (HERE / "trust.json").read_text()
    vpc = client("ec2", region).describe_security_groups(GroupIds=[group])["SecurityGroups"][0]["VpcId"]
    for role in ROLES:
        policy_text = policy(role, region, account, bucket, group, vpc)
        try:
            iam.get_role(RoleName=role)
        except iam.exceptions.NoSuchEntityException:
            iam.create_role(RoleName=role, AssumeRolePolicyDocument=trust)
            say(f"role {role}: made")
        iam.put_role_policy(RoleName=role, PolicyName=role, PolicyDocument=policy_text)
        try:
            iam.get_instance_profile(InstanceProfileName=role)
        except iam.exceptions.NoSuchEntityException:
            iam.create_instance_profile(InstanceProfileName=role)
            iam.add_role_to_instance_profile(InstanceProfileName=role, RoleName=role)
            say(f"instance profile {role}: made")


def _repositories(region: str, account: str) -> str:
    ecr = client("ecr", region)
    for repo in REPOSITORIES:
        try:
            ecr.describe_repositories(repositoryNames=[repo])
        except ecr.exceptions.RepositoryNotFoundException:
            ecr.create_repository(repositoryName=repo, imageScanningConfiguration={"scanOnPush": True})
            say(f"repository {repo}: made")
    return f"{account}.dkr.ecr.{region}.amazonaws.com"


def _secrets(region: str) -> None:
    ssm = client("ssm", region)
    for name in SECRETS:
        try:
            ssm.put_parameter(Name=f"{PARAMS}/{name}", Type="SecureString", Value=secrets.token_urlsafe(32),
                              Overwrite=False)
            say(f"secret {PARAMS}/{name}: made")
        except ssm.exceptions.ParameterAlreadyExists:
            pass


def engine_version(rds, region: str, major: str = PG_MAJOR) -> str:
    """The newest PostgreSQL ``major``.x that RDS offers in the region (versions are retired there over time,
    so none is written here)."""
    found = []
    for page in rds.get_paginator("describe_db_engine_versions").paginate(Engine="postgres"):
        found += [v["EngineVersion"] for v in page["DBEngineVersions"]]
    ours = [v for v in found if v.split(".")[0] == major]
    if not ours:
        raise SetupError(f"RDS offers no PostgreSQL {major}.x in {region} (it offers "
                         f"{', '.join(sorted(set(v.split('.')[0] for v in found), key=int)) or 'none'}): give "
                         "`--postgres-major` one of those")

    def key(v: str) -> tuple:
        return tuple(int(x) if x.isdigit() else 0 for x in v.split("."))

    return max(ours, key=key)


def _database(region: str, db_group: str, postgres_major: str = PG_MAJOR) -> str:
    rds, ssm = client("rds", region), client("ssm", region)
    try:
        db = rds.describe_db_instances(DBInstanceIdentifier=DATABASE)["DBInstances"][0]
        say(f"database {DATABASE}: there ({db['DBInstanceStatus']})")
        if db["DBInstanceStatus"] in ("stopped", "stopping"):
            if db["DBInstanceStatus"] == "stopping":
                rds.get_waiter("db_instance_stopped").wait(DBInstanceIdentifier=DATABASE)
            rds.start_db_instance(DBInstanceIdentifier=DATABASE)
            say(f"database {DATABASE}: started again; waiting for it (minutes)")
            rds.get_waiter("db_instance_available").wait(DBInstanceIdentifier=DATABASE)
            db = rds.describe_db_instances(DBInstanceIdentifier=DATABASE)["DBInstances"][0]
    except rds.exceptions.DBInstanceNotFoundFault:
        password = ssm.get_parameter(Name=f"{PARAMS}/db-password", WithDecryption=True)["Parameter"]["Value"]
        version = engine_version(rds, region, postgres_major)
        say(f"database {DATABASE}: PostgreSQL {version}")
        rds.create_db_instance(
            DBInstanceIdentifier=DATABASE, Engine="postgres", EngineVersion=version, DBInstanceClass="db.t4g.micro",
            AllocatedStorage=20, StorageType="gp3", DBName="mlflow", MasterUsername="mlflow",
            MasterUserPassword=password, VpcSecurityGroupIds=[db_group], PubliclyAccessible=False,
            BackupRetentionPeriod=7, DeletionProtection=True, StorageEncrypted=True, CopyTagsToSnapshot=True)
        say(f"database {DATABASE}: made; waiting for it (minutes)")
        rds.get_waiter("db_instance_available").wait(DBInstanceIdentifier=DATABASE)
        db = rds.describe_db_instances(DBInstanceIdentifier=DATABASE)["DBInstances"][0]
    return db["Endpoint"]["Address"]


def database_uri(host: str, name: str, ca_file: str, user: str = "mlflow", port: int = 5432) -> str:
    """The tracking server's URI of the database ``name`` on ``host``: TLS with the server's name and
    certificate verified against ``ca_file`` (libpq's ``sslmode=verify-full``: RDS's certificate bundle for
    the region; a database that presents no certificate of that CA for ``host`` is refused). No password:
    libpq reads it from PGPASSWORD, in the server's process only."""
    return f"postgresql://{user}@{host}:{port}/{name}?sslmode=verify-full&sslrootcert={ca_file}"


# the certificates RDS's databases present, by region (AWS: "Certificate bundles for specific AWS Regions")
RDS_CA_URL = "https://truststore.pki.rds.amazonaws.com/{region}/{region}-bundle.pem"


def _start_scripts(region: str, bucket: str, registry: str, db_host: str) -> None:
    from importlib import metadata

    try:
        version = metadata.version("mlflow")
    except metadata.PackageNotFoundError:
        version = "latest"
    text = (HERE / "start-mlflow.sh").read_text()
    secrets_dir = "/run/secrets"  # where the server's container sees the host's /opt/tmcl/secrets
    for key, value in {"@REGISTRY@": registry, "@IMAGE@": f"{registry}/tmcl-mlflow:{version}", "@BUCKET@": bucket,
                       "@PARAMS@": PARAMS, "@PORT@": str(SERVER_PORT), "@RDS_CA_URL@": RDS_CA_URL.format(region=region),
                       "@DB_URI@": database_uri(db_host, "mlflow", f"{secrets_dir}/rds-ca.pem"),
                       "@AUTH_DB_URI@": database_uri(db_host, "mlflow_auth", f"{secrets_dir}/rds-ca.pem"),
                       "@CA_CERT@": CA_CERT, "@SERVER_CERT@": SERVER_CERT, "@TLS_KEY@": TLS_KEY}.items():
        text = text.replace(key, value)
    s3 = client("s3", region)
    s3.put_object(Bucket=bucket, Key="setup/mlflow/start-mlflow.sh", Body=text.encode())
    s3.put_object(Bucket=bucket, Key="setup/idle-stop.sh", Body=(HERE / "idle-stop.sh").read_bytes())
    say(f"the start scripts: s3://{bucket}/setup/mlflow/start-mlflow.sh (the tracking server's, image "
        f"{registry}/tmcl-mlflow:{version}) and s3://{bucket}/setup/idle-stop.sh (the head's)")


def _server_instance(ec2) -> dict | None:
    """The tracking server's instance (by its Name tag), where one is there and not terminated."""
    found = ec2.describe_instances(Filters=[
        {"Name": "tag:Name", "Values": [SERVER]},
        {"Name": "instance-state-name", "Values": ["pending", "running", "stopping", "stopped"]}])
    instances = [i for r in found["Reservations"] for i in r["Instances"]]
    return instances[0] if instances else None


def _server(region: str, bucket: str, group: str) -> tuple[dict, bool]:
    """The tracking server's instance running, launched where missing (with its role, in its group, IMDSv2
    only, no SSH key: nothing but its port is open), started where ``down`` stopped it. Returns it, and
    whether it was launched now (its first boot waits for its certificate; one that was there may have read
    the old one already, and is rebooted to take a new one)."""
    ec2 = client("ec2", region)
    instance = _server_instance(ec2)
    if instance is not None:
        state = instance["State"]["Name"]
        say(f"tracking server {instance['InstanceId']}: there ({state})")
        if state == "stopping":
            ec2.get_waiter("instance_stopped").wait(InstanceIds=[instance["InstanceId"]])
        if state in ("stopping", "stopped"):
            ec2.start_instances(InstanceIds=[instance["InstanceId"]])
            say(f"tracking server {instance['InstanceId']}: started again")
        ec2.get_waiter("instance_running").wait(InstanceIds=[instance["InstanceId"]])
        return ec2.describe_instances(InstanceIds=[instance["InstanceId"]])["Reservations"][0]["Instances"][0], False
    from botocore.exceptions import ClientError

    ami = client("ssm", region).get_parameter(Name=SERVER_AMI)["Parameter"]["Value"]
    # an earlier instance's certificate (one terminated by hand) names another address: the new one's first
    # boot must wait for its own, issued once its address is known (_tls)
    client("s3", region).delete_object(Bucket=bucket, Key=SERVER_CERT)
    user_data = (HERE / "mlflow-user-data.sh").read_text().replace("@BUCKET@", bucket).replace("@REGION@", region)
    deadline = time.monotonic() + 120
    while True:
        try:
            launched = ec2.run_instances(
                ImageId=ami, InstanceType=SERVER_TYPE, MinCount=1, MaxCount=1, SecurityGroupIds=[group],
                IamInstanceProfile={"Name": SERVER}, UserData=user_data,
                MetadataOptions={"HttpTokens": "required", "HttpEndpoint": "enabled", "HttpPutResponseHopLimit": 2},
                BlockDeviceMappings=[{"DeviceName": "/dev/xvda", "Ebs": {
                    "VolumeSize": SERVER_DISK_GB, "VolumeType": "gp3", "Encrypted": True, "DeleteOnTermination": True}}],
                TagSpecifications=[{"ResourceType": "instance", "Tags": [
                    {"Key": "Name", "Value": SERVER}, {"Key": "tmcl-platform", "Value": "tracking-server"}]}])
            break
        except ClientError as e:  # a new instance profile takes seconds to be seen by EC2
            if "instance profile" not in str(e).lower() or time.monotonic() > deadline:
                raise
            time.sleep(5)
    iid = launched["Instances"][0]["InstanceId"]
    say(f"tracking server {iid}: launched ({SERVER_TYPE}, {ami}); waiting for it to run")
    ec2.get_waiter("instance_running").wait(InstanceIds=[iid])
    return ec2.describe_instances(InstanceIds=[iid])["Reservations"][0]["Instances"][0], True


# ----- TLS: the project's CA and the tracking server's certificate ---------------------------------------
def make_ca(name: str = "tmcl-platform tracking CA", days: int = CA_DAYS) -> tuple[bytes, bytes]:
    """A CA of its own: (its private key, its certificate), PEM. An EC P-256 key (small enough for an SSM
    parameter of the standard tier)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return _key_pem(key), cert.public_bytes(serialization.Encoding.PEM)


def server_cert(ca_key: bytes, ca_cert: bytes, names: list[str], days: int = CERT_DAYS) -> tuple[bytes, bytes]:
    """A server certificate signed by the CA, for ``names`` (host names and IP addresses, each a subject
    alternative name, which is what TLS clients check): (its private key, its certificate), PEM."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    issuer_key = serialization.load_pem_private_key(ca_key, password=None)
    issuer = x509.load_pem_x509_certificate(ca_cert)
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, names[0])]))
            .issuer_name(issuer.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName([_san(n) for n in names]), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer.public_key()), critical=False)
            .sign(issuer_key, hashes.SHA256()))
    return _key_pem(key), cert.public_bytes(serialization.Encoding.PEM)


def cert_covers(cert: bytes, ca_cert: bytes, names: list[str], renew_days: int = RENEW_DAYS) -> bool:
    """Whether ``cert`` is the CA's, names every one of ``names`` and is valid for ``renew_days`` days more."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature

    c, ca = x509.load_pem_x509_certificate(cert), x509.load_pem_x509_certificate(ca_cert)
    try:
        c.verify_directly_issued_by(ca)
        sans = c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except (ValueError, TypeError, x509.ExtensionNotFound, InvalidSignature):
        return False
    held = {str(v) for v in sans.get_values_for_type(x509.DNSName)} | \
        {str(v) for v in sans.get_values_for_type(x509.IPAddress)}
    left = c.not_valid_after_utc - datetime.datetime.now(datetime.UTC)
    return set(names) <= held and left > datetime.timedelta(days=renew_days)


def _san(name: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def server_names(instance: dict) -> list[str]:
    """What the server's certificate names: its private address and name (the nodes'), and a tunnel's
    localhost (docs/cluster.md, step 8)."""
    names = [instance["PrivateIpAddress"]]
    if instance.get("PrivateDnsName"):
        names.append(instance["PrivateDnsName"])
    return [*names, "localhost", "127.0.0.1"]


def _tls(region: str, bucket: str, instance: dict, restart: bool) -> bytes:
    """The CA (made once: its key in SSM under ``CA_KEY``, its certificate in the bucket) and the server's
    certificate (``SERVER_CERT``, its key under ``TLS_KEY``), issued again where it does not cover the
    server's names or expires soon; with ``restart``, the server is rebooted to take a new one (its start
    script reads both at every boot). Returns the CA's certificate."""
    ssm, s3 = client("ssm", region), client("s3", region)
    ca_key, ca_cert = _param(ssm, CA_KEY), _object(s3, bucket, CA_CERT)
    if ca_key is None or ca_cert is None:
        ca_key, ca_cert = make_ca()
        ssm.put_parameter(Name=CA_KEY, Type="SecureString", Value=ca_key.decode(), Overwrite=True)
        s3.put_object(Bucket=bucket, Key=CA_CERT, Body=ca_cert)
        say(f"TLS: the CA made (its key: SSM {CA_KEY}, which no role reads; its certificate: s3://{bucket}/{CA_CERT})")
    names = server_names(instance)
    cert = _object(s3, bucket, SERVER_CERT)
    if cert is not None and _param(ssm, TLS_KEY) is not None and cert_covers(cert, ca_cert, names):
        return ca_cert
    key, cert = server_cert(ca_key, ca_cert, names)
    ssm.put_parameter(Name=TLS_KEY, Type="SecureString", Value=key.decode(), Overwrite=True)
    s3.put_object(Bucket=bucket, Key=SERVER_CERT, Body=cert)
    say(f"TLS: the tracking server's certificate issued for {', '.join(names)} ({CERT_DAYS} days)")
    if restart:
        client("ec2", region).reboot_instances(InstanceIds=[instance["InstanceId"]])
        say(f"tracking server {instance['InstanceId']}: rebooted to serve the new certificate")
    return ca_cert


def _param(ssm, name: str) -> bytes | None:
    try:
        return ssm.get_parameter(Name=name, WithDecryption=True)["Parameter"]["Value"].encode()
    except ssm.exceptions.ParameterNotFound:
        return None


def _object(s3, bucket: str, key: str) -> bytes | None:
    try:
        return s3.get_object(Bucket=bucket, Key=key)["Body"].read()
    except s3.exceptions.NoSuchKey:
        return None


# ----- snapshot -------------------------------------------------------------------------------------------
def snapshot(region: str, name: str | None = None) -> str:
    import time

    name = name or f"{DATABASE}-{time.strftime('%Y%m%d-%H%M%S')}"
    client("rds", region).create_db_snapshot(DBInstanceIdentifier=DATABASE, DBSnapshotIdentifier=name)
    say(f"snapshot {name} of {DATABASE}: taken (`aws rds describe-db-snapshots --db-snapshot-identifier {name}`)")
    return name


# ----- down -----------------------------------------------------------------------------------------------
def down(region: str, bucket: str, delete_data: bool = False) -> list[str]:
    """Remove what ``up`` made (the data and the tracking server too with ``delete_data``); returns what it
    removed. The images' build project goes first (``images --remove``: its project, role, log group and
    context), the images themselves with their repositories below."""
    built = images.remove(region, bucket)  # says its own lines
    removed = []
    iam, ecr, ec2 = client("iam", region), client("ecr", region), client("ec2", region)
    # the server's role stays with its stopped instance (which names its instance profile) unless it goes too
    for role in ROLES if delete_data else NODE_ROLES:
        if role == SERVER:
            _end_server(ec2, terminate=True)
        try:
            iam.remove_role_from_instance_profile(InstanceProfileName=role, RoleName=role)
            iam.delete_instance_profile(InstanceProfileName=role)
            removed.append(f"instance profile {role}")
        except iam.exceptions.NoSuchEntityException:
            pass
        if delete_role(iam, role):
            removed.append(f"role {role}")
    for repo in REPOSITORIES:
        try:
            ecr.delete_repository(repositoryName=repo, force=True)
            removed.append(f"repository {repo}")
        except ecr.exceptions.RepositoryNotFoundException:
            pass
    rds = client("rds", region)
    if delete_data:
        ssm, s3 = client("ssm", region), client("s3", region)
        final = _delete_database(rds)
        if final:
            removed.append(f"database {DATABASE} (its final snapshot: {final})")
        for name in [f"{PARAMS}/{n}" for n in SECRETS] + [TLS_KEY, CA_KEY]:
            try:
                ssm.delete_parameter(Name=name)
                removed.append(f"secret {name}")
            except ssm.exceptions.ParameterNotFound:
                pass
        try:
            for page in s3.get_paginator("list_object_versions").paginate(Bucket=bucket):
                objects = [{"Key": o["Key"], "VersionId": o["VersionId"]}
                           for o in page.get("Versions", []) + page.get("DeleteMarkers", [])]
                if objects:
                    s3.delete_objects(Bucket=bucket, Delete={"Objects": objects})
            s3.delete_bucket(Bucket=bucket)
            removed.append(f"bucket {bucket}")
        except s3.exceptions.NoSuchBucket:
            pass
    # each group names the one before it: all go with the data (the last first), all stay with it
    for name in reversed(GROUPS) if delete_data else ():
        gid = _group_id(ec2, name)
        if gid is not None:
            ec2.delete_security_group(GroupId=gid)
            removed.append(f"security group {name}")
    for line in removed:
        say(f"removed {line}")
    keys = [k["KeyName"] for k in ec2.describe_key_pairs()["KeyPairs"] if k["KeyName"].startswith("ray-autoscaler")]
    for key in keys:
        say(f"Ray's autoscaler made the key pair {key}: `aws ec2 delete-key-pair --region {region} --key-name {key}` "
            "once no cluster uses it (and its ~/.ssh/*.pem)")
    if not delete_data:
        _end_server(ec2, terminate=False)
        _stop_database(rds)
        say(f"kept: the database {DATABASE}, the tracking server's instance (stopped) and its role {SERVER}, the "
            f"secrets under {PARAMS} and the TLS keys, the bucket {bucket} and the security groups "
            f"{', '.join(GROUPS)} (--delete-data removes them)")
    return built + removed


def _end_server(ec2, terminate: bool) -> None:
    """The tracking server's instance stopped (it bills by the hour while it runs; its disk stays, by the
    month) or terminated, and waited for."""
    instance = _server_instance(ec2)
    if instance is None:
        return
    iid, state = instance["InstanceId"], instance["State"]["Name"]
    if terminate:
        ec2.terminate_instances(InstanceIds=[iid])
        say(f"tracking server {iid}: terminating; waiting for it")
        ec2.get_waiter("instance_terminated").wait(InstanceIds=[iid])
        say(f"tracking server {iid}: terminated")
        return
    if state not in ("stopping", "stopped"):
        ec2.stop_instances(InstanceIds=[iid])
    ec2.get_waiter("instance_stopped").wait(InstanceIds=[iid])
    say(f"tracking server {iid}: stopped (`up` starts it again)")


def _status(rds) -> str | None:
    try:
        return rds.describe_db_instances(DBInstanceIdentifier=DATABASE)["DBInstances"][0]["DBInstanceStatus"]
    except rds.exceptions.DBInstanceNotFoundFault:
        return None


def _available(rds, status: str) -> None:
    """Wait until RDS has the database available (it refuses changes to one that is not), starting it
    where stopped."""
    if status == "stopping":
        rds.get_waiter("db_instance_stopped").wait(DBInstanceIdentifier=DATABASE)
        status = "stopped"
    if status == "stopped":
        rds.start_db_instance(DBInstanceIdentifier=DATABASE)
        say(f"database {DATABASE}: stopped, started for its final snapshot")
    if status != "available":
        rds.get_waiter("db_instance_available").wait(DBInstanceIdentifier=DATABASE)


def _stop_database(rds) -> None:
    status = _status(rds)
    if status is None or status in ("stopped", "stopping"):
        return
    _available(rds, status)
    rds.stop_db_instance(DBInstanceIdentifier=DATABASE)
    say(f"database {DATABASE}: stopped (RDS starts a stopped instance again after 7 days: run `down` again then, "
        "or `up` to use it)")


def _delete_database(rds) -> str | None:
    """Delete the database with a final snapshot of a name of its own; its name, or None where there was none."""
    import time

    status = _status(rds)
    if status is None:
        return None
    if status == "deleting":
        rds.get_waiter("db_instance_deleted").wait(DBInstanceIdentifier=DATABASE)
        return None
    _available(rds, status)
    rds.modify_db_instance(DBInstanceIdentifier=DATABASE, DeletionProtection=False, ApplyImmediately=True)
    rds.get_waiter("db_instance_available").wait(DBInstanceIdentifier=DATABASE)
    final = f"{DATABASE}-final-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"
    say(f"database {DATABASE}: deleting after its final snapshot {final}; waiting for it (minutes)")
    rds.delete_db_instance(DBInstanceIdentifier=DATABASE, SkipFinalSnapshot=False, FinalDBSnapshotIdentifier=final)
    rds.get_waiter("db_instance_deleted").wait(DBInstanceIdentifier=DATABASE)
    return final


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python docker/aws/setup.py", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name in ("quota", "up", "snapshot", "down"):
        s = sub.add_parser(name)
        s.add_argument("--region", required=True)
        if name in ("up", "down"):
            s.add_argument("--bucket", required=True)
        if name == "up":
            s.add_argument("--ssh-cidr", required=True, help="the address SSH may come from, e.g. 203.0.113.7/32")
            s.add_argument("--postgres-major", default=PG_MAJOR,
                           help=f"the database's PostgreSQL major version where it is made (default {PG_MAJOR})")
            s.add_argument("--ca-out", default="~/.tmcl/mlflow-ca.pem",
                           help="where to write the tracking server's CA certificate, which clients verify it with "
                                "(MLFLOW_TRACKING_SERVER_CERT_PATH; default ~/.tmcl/mlflow-ca.pem)")
        if name == "down":
            s.add_argument("--delete-data", action="store_true")
    images.add_parser(sub)
    args = p.parse_args(argv)
    if args.command == "images":
        return images.run(args)
    try:
        return _run(args)
    except SetupError as e:
        print(f"python docker/aws/setup.py {args.command}: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    if args.command == "quota":
        return quota(args.region)
    if args.command == "up":
        if args.ssh_cidr.endswith("/0"):
            print("python docker/aws/setup.py up: --ssh-cidr must not be the whole internet; give your address/32",
                  file=sys.stderr)
            return 2
        print(json.dumps(up(args.region, args.bucket, args.ssh_cidr, args.postgres_major, args.ca_out)))
        return 0
    if args.command == "snapshot":
        status = _status(client("rds", args.region))
        if status is None:
            raise SetupError(f"no database {DATABASE} in {args.region}: nothing to snapshot")
        _available(client("rds", args.region), status)
        snapshot(args.region)
        return 0
    down(args.region, args.bucket, args.delete_data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
