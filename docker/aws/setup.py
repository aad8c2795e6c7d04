"""What a cloud cluster needs before `ray up` and after `ray down`, on AWS, as code (docs/cluster.md):

    python docker/aws/setup.py quota  --region us-west-2            # step 0: may this account run the GPUs?
    python docker/aws/setup.py up     --region us-west-2 --bucket my-tmcl --ssh-cidr 203.0.113.7/32
    python docker/aws/setup.py snapshot --region us-west-2          # a backup of the tracking database, now
    python docker/aws/setup.py down   --region us-west-2 --bucket my-tmcl [--delete-data]

``up`` makes, where missing (run it again and it changes nothing):
- the bucket (Tune's storage and MLflow's artifacts), versioned, public access blocked;
- the cluster's security group ``tmcl-cluster``: SSH from ``--ssh-cidr`` alone, the nodes to each other,
  nothing else (Ray's autoscaler would otherwise make one open to the world on port 22); and the database's
  ``tmcl-db``: PostgreSQL from the cluster's group alone;
- the nodes' roles and instance profiles ``tmcl-head`` and ``tmcl-worker`` (docker/aws/*-policy.json);
- the registry's repositories ``tmcl-platform`` (the nodes' image) and ``tmcl-mlflow`` (the server's);
- the tracking server's secrets in SSM Parameter Store (SecureString, random): the database's password,
  MLflow's admin, Flask's key, and the jobs' own user ``tmcl-job``;
- its database: PostgreSQL on RDS (``tmcl-mlflow``), seven days of automated backups, deletion protected:
  it outlives `ray down`;
- the head's start script (docker/aws/start-mlflow.sh, filled in) in the bucket, which the head's first boot
  runs.
Then it prints what goes at the EDIT places of docker/cluster.yaml and the jobs' tracking URI.

``down`` removes what ``up`` made but the data (the database, its secrets, the bucket, and the two security
groups, which the database's needs), which ``--delete-data`` removes too (the database after a final
snapshot), and lists the key pairs Ray's autoscaler made for you to delete. Run it after `ray down`: a group still in use by a node cannot go.

Every call goes through boto3, so ``AWS_ENDPOINT_URL`` points it at another endpoint: tests/test_s3.py runs
it against moto's server on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import secrets
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
CLUSTER = "tmcl"
ROLES = ("tmcl-head", "tmcl-worker")
REPOSITORIES = ("tmcl-platform", "tmcl-mlflow")
PARAMS = "/tmcl/mlflow"
SECRETS = ("db-password", "admin-password", "flask-secret", "job-password")
DATABASE = "tmcl-mlflow"
GROUPS = ("tmcl-cluster", "tmcl-db")
# the cluster file's GPU nodes (docker/cluster.yaml): g5.xlarge, 4 vCPUs each; at most 4 on demand, 2 spot
QUOTAS = {"L-DB2E81BA": ("Running On-Demand G and VT instances", 4 * 4),
          "L-3819A6DF": ("All G and VT Spot Instance Requests", 2 * 4)}


def client(service: str, region: str):
    import boto3

    return boto3.client(service, region_name=region)


def say(line: str) -> None:
    print(f"[setup] {line}", flush=True)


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
def up(region: str, bucket: str, ssh_cidr: str) -> dict[str, str]:
    account = client("sts", region).get_caller_identity()["Account"]
    _bucket(region, bucket)
    group, db_group = _groups(region, ssh_cidr)
    _roles(region, account, bucket)
    registry = _repositories(region, account)
    _secrets(region)
    host = _database(region, db_group)
    _start_script(region, bucket, registry, host)
    edits = {"REPLACE_ME_REGISTRY": registry, "REPLACE_ME_ACCOUNT_ID": account,
             "REPLACE_ME_SECURITY_GROUP": group, "REPLACE_ME_BUCKET": bucket}
    say("docker/cluster.yaml's EDIT places (and ImageId: docs/cluster.md, 'The machine image'):")
    for k, v in edits.items():
        print(f"  {k} -> {v}")
    print("  the jobs' tracking URI: http://tmcl-job@<the head's private IP>:5000, its password the SSM parameter "
          f"{PARAMS}/job-password (TMCL_TRACKING_PASSWORD_SSM={PARAMS}/job-password in the job's runtime env)")
    return edits


def _bucket(region: str, bucket: str) -> None:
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


def _group_id(ec2, name: str) -> str | None:
    found = ec2.describe_security_groups(Filters=[{"Name": "group-name", "Values": [name]}])["SecurityGroups"]
    return found[0]["GroupId"] if found else None


def _groups(region: str, ssh_cidr: str) -> tuple[str, str]:
    ec2 = client("ec2", region)
    vpc = ec2.describe_vpcs(Filters=[{"Name": "isDefault", "Values": ["true"]}])["Vpcs"][0]["VpcId"]
    ids = {}
    for name, what in (("tmcl-cluster", "the Ray cluster's nodes"), ("tmcl-db", "the tracking server's database")):
        ids[name] = _group_id(ec2, name)
        if ids[name] is None:
            ids[name] = ec2.create_security_group(GroupName=name, Description=f"tmcl-platform: {what}",
                                                  VpcId=vpc)["GroupId"]
            say(f"security group {name}: made ({ids[name]})")
            rules = ([{"IpProtocol": "-1", "UserIdGroupPairs": [{"GroupId": ids[name]}]},
                      {"IpProtocol": "tcp", "FromPort": 22, "ToPort": 22, "IpRanges": [{"CidrIp": ssh_cidr}]}]
                     if name == "tmcl-cluster" else
                     [{"IpProtocol": "tcp", "FromPort": 5432, "ToPort": 5432,
                       "UserIdGroupPairs": [{"GroupId": ids["tmcl-cluster"]}]}])
            ec2.authorize_security_group_ingress(GroupId=ids[name], IpPermissions=rules)
        else:
            say(f"security group {name}: there ({ids[name]})")
    return ids["tmcl-cluster"], ids["tmcl-db"]


def _roles(region: str, account: str, bucket: str) -> None:
    iam = client("iam", region)
    trust = (HERE / "trust.json").read_text()
    for role in ROLES:
        policy = (HERE / f"{role.split('-')[1]}-policy.json").read_text()
        policy = policy.replace("REPLACE_ME_ACCOUNT_ID", account).replace("REPLACE_ME_BUCKET", bucket)
        try:
            iam.get_role(RoleName=role)
        except iam.exceptions.NoSuchEntityException:
            iam.create_role(RoleName=role, AssumeRolePolicyDocument=trust)
            say(f"role {role}: made")
        iam.put_role_policy(RoleName=role, PolicyName=role, PolicyDocument=policy)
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


def _database(region: str, db_group: str) -> str:
    rds, ssm = client("rds", region), client("ssm", region)
    try:
        db = rds.describe_db_instances(DBInstanceIdentifier=DATABASE)["DBInstances"][0]
        say(f"database {DATABASE}: there")
    except rds.exceptions.DBInstanceNotFoundFault:
        password = ssm.get_parameter(Name=f"{PARAMS}/db-password", WithDecryption=True)["Parameter"]["Value"]
        rds.create_db_instance(
            DBInstanceIdentifier=DATABASE, Engine="postgres", EngineVersion="16.6", DBInstanceClass="db.t4g.micro",
            AllocatedStorage=20, StorageType="gp3", DBName="mlflow", MasterUsername="mlflow",
            MasterUserPassword=password, VpcSecurityGroupIds=[db_group], PubliclyAccessible=False,
            BackupRetentionPeriod=7, DeletionProtection=True, StorageEncrypted=True, CopyTagsToSnapshot=True)
        say(f"database {DATABASE}: made; waiting for it (minutes)")
        rds.get_waiter("db_instance_available").wait(DBInstanceIdentifier=DATABASE)
        db = rds.describe_db_instances(DBInstanceIdentifier=DATABASE)["DBInstances"][0]
    return db["Endpoint"]["Address"]


def _start_script(region: str, bucket: str, registry: str, db_host: str) -> None:
    from importlib import metadata

    try:
        version = metadata.version("mlflow")
    except metadata.PackageNotFoundError:
        version = "latest"
    text = (HERE / "start-mlflow.sh").read_text()
    for key, value in {"@REGISTRY@": registry, "@IMAGE@": f"{registry}/tmcl-mlflow:{version}", "@BUCKET@": bucket,
                       "@DB_HOST@": db_host, "@PARAMS@": PARAMS}.items():
        text = text.replace(key, value)
    client("s3", region).put_object(Bucket=bucket, Key="setup/start-mlflow.sh", Body=text.encode())
    say(f"the head's start script: s3://{bucket}/setup/start-mlflow.sh (image {registry}/tmcl-mlflow:{version})")


# ----- snapshot -------------------------------------------------------------------------------------------
def snapshot(region: str, name: str | None = None) -> str:
    import time

    name = name or f"{DATABASE}-{time.strftime('%Y%m%d-%H%M%S')}"
    client("rds", region).create_db_snapshot(DBInstanceIdentifier=DATABASE, DBSnapshotIdentifier=name)
    say(f"snapshot {name} of {DATABASE}: taken (`aws rds describe-db-snapshots --db-snapshot-identifier {name}`)")
    return name


# ----- down -----------------------------------------------------------------------------------------------
def down(region: str, bucket: str, delete_data: bool = False) -> list[str]:
    """Remove what ``up`` made (the data too with ``delete_data``); returns what it removed."""
    removed = []
    iam, ecr, ec2 = client("iam", region), client("ecr", region), client("ec2", region)
    for role in ROLES:
        try:
            iam.remove_role_from_instance_profile(InstanceProfileName=role, RoleName=role)
            iam.delete_instance_profile(InstanceProfileName=role)
            removed.append(f"instance profile {role}")
        except iam.exceptions.NoSuchEntityException:
            pass
        try:
            iam.delete_role_policy(RoleName=role, PolicyName=role)
            iam.delete_role(RoleName=role)
            removed.append(f"role {role}")
        except iam.exceptions.NoSuchEntityException:
            pass
    for repo in REPOSITORIES:
        try:
            ecr.delete_repository(repositoryName=repo, force=True)
            removed.append(f"repository {repo}")
        except ecr.exceptions.RepositoryNotFoundException:
            pass
    if delete_data:
        rds, ssm, s3 = client("rds", region), client("ssm", region), client("s3", region)
        try:
            rds.modify_db_instance(DBInstanceIdentifier=DATABASE, DeletionProtection=False, ApplyImmediately=True)
            final = snapshot(region, f"{DATABASE}-final")
            rds.delete_db_instance(DBInstanceIdentifier=DATABASE, SkipFinalSnapshot=True)
            rds.get_waiter("db_instance_deleted").wait(DBInstanceIdentifier=DATABASE)
            removed.append(f"database {DATABASE} (its final snapshot: {final})")
        except rds.exceptions.DBInstanceNotFoundFault:
            pass
        for name in SECRETS:
            try:
                ssm.delete_parameter(Name=f"{PARAMS}/{name}")
                removed.append(f"secret {PARAMS}/{name}")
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
    # the database's group names the cluster's: both go with the data, both stay with it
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
        say(f"kept: the database {DATABASE}, its secrets under {PARAMS}, the bucket {bucket} and the security groups "
            f"{', '.join(GROUPS)} (--delete-data removes them)")
    return removed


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
        if name == "down":
            s.add_argument("--delete-data", action="store_true")
    args = p.parse_args(argv)
    if args.command == "quota":
        return quota(args.region)
    if args.command == "up":
        if args.ssh_cidr.endswith("/0"):
            print("python docker/aws/setup.py up: --ssh-cidr must not be the whole internet; give your address/32",
                  file=sys.stderr)
            return 2
        print(json.dumps(up(args.region, args.bucket, args.ssh_cidr)))
        return 0
    if args.command == "snapshot":
        snapshot(args.region)
        return 0
    down(args.region, args.bucket, args.delete_data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
