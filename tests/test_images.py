"""The images' recipe (``docker/aws/setup.py images``, docker/aws/images.py): against moto's server as far as it
goes, and the buildspec, the build context and the project's update offline.

moto 5 records CodeBuild's projects and builds (CreateProject, BatchGetProjects, StartBuild, BatchGetBuilds,
ListBuildsForProject, DeleteProject) but runs no build: the buildspec is not executed, the source not
downloaded, the role not assumed nor its policy evaluated, and the first BatchGetBuilds reports every phase
SUCCEEDED. It has no UpdateProject (a second run's path: checked here against botocore's model of the API
instead). So a failed or a never-ending build is given as AWS returns one, to the refusal and the waiter."""

from __future__ import annotations

import importlib.metadata
import io
import json
import re
import shlex
import sys
import zipfile
from pathlib import Path

import pytest
import test_s3
import yaml
from test_s3 import REGION, UP, setup

aws = test_s3.aws  # the fixture: moto's server, this process's AWS settings pointed at it

ROOT = Path(__file__).resolve().parents[1]
AWS = ROOT / "docker" / "aws"
sys.path.insert(0, str(AWS))
import images  # noqa: E402  (docker/aws/images.py)

REGISTRY = f"123456789012.dkr.ecr.{REGION}.amazonaws.com"
CLUSTER = yaml.safe_load((ROOT / "docker" / "cluster.yaml").read_text())


def build_commands(registry: str = REGISTRY) -> list[list[str]]:
    """The buildspec's commands of every phase in order, the project's variables written in, split as bash would."""
    spec = yaml.safe_load((AWS / "buildspec.yml").read_text())
    env = {"REGISTRY": registry, "AWS_REGION": REGION, **images.versions()}
    out = []
    for phase in ("pre_build", "build"):
        for cmd in spec["phases"][phase]["commands"]:
            used = set(re.findall(r"\$\{?(\w+)", cmd))
            assert used <= set(env), (cmd, used - set(env))  # the project's variables, and CodeBuild's region
            out.append(shlex.split(re.sub(r"\$\{?(\w+)\}?", lambda m: env[m.group(1)], cmd)))
    return out


def test_the_buildspec_builds_and_pushes_the_tags_the_cluster_and_the_tracking_server_pull():
    spec = yaml.safe_load((AWS / "buildspec.yml").read_text())
    assert spec["version"] == 0.2 and list(spec["phases"]) == ["pre_build", "build"]
    commands = build_commands()
    login = next(c for c in commands if "login" in c)
    assert login[-1] == REGISTRY and "--password-stdin" in login  # the registry the pushes go to
    built, pushed = {}, []
    for c in commands:
        if c[:2] == ["docker", "build"]:
            args = dict(zip(c[2:-1:2], c[3:-1:2], strict=True))
            assert c[-1] == "." and args["--platform"] == "linux/amd64", c  # the repository root, the nodes' platform
            built[args["-t"]] = (args["-f"], args.get("--build-arg"))
        elif c[:2] == ["docker", "push"]:
            assert c[2] in built, f"{c[2]} pushed before it is built"
            pushed.append(c[2])
    uris = images.image_uris(REGISTRY)
    assert sorted(pushed) == sorted(built) == sorted(uris.values())
    assert built[uris["head_image"]] == ("docker/Dockerfile", None)
    assert built[uris["worker_image"]] == ("docker/Dockerfile", "VARIANT=-gpu")
    assert built[uris["mlflow_image"]] == ("docker/mlflow.Dockerfile", None)
    # what the cluster file's nodes pull
    docker = CLUSTER["docker"]
    assert docker["head_image"].replace("REPLACE_ME_REGISTRY", REGISTRY) == uris["head_image"]
    assert docker["worker_image"].replace("REPLACE_ME_REGISTRY", REGISTRY) == uris["worker_image"]
    # what the tracking server's start script pulls (setup.py up writes MLflow's installed version there), the compose
    # file's tracking server, and the version the slim image installs: one MLflow
    version = images.versions()["MLFLOW_VERSION"]
    assert version == importlib.metadata.version("mlflow")
    assert f"tmcl-mlflow:{version}" in (ROOT / "docker" / "tracking.yaml").read_text()
    assert '"@IMAGE@": f"{registry}/tmcl-mlflow:{version}"' in (AWS / "setup.py").read_text()
    assert images.versions()["TMCL_VERSION"] == importlib.metadata.version("tmcl-platform")


def test_the_build_context_is_what_docker_build_sends():
    from docker.utils.build import PatternMatcher

    files = images.context_files()
    for name in images.ALWAYS:
        assert name in files
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    ignore = PatternMatcher([line for line in lines if line.strip() and not line.startswith("#")])
    assert all(not ignore.matches(f) for f in files if f not in images.ALWAYS)
    # every COPY source of both Dockerfiles is in it, and nothing the images do not copy
    for dockerfile in ("docker/Dockerfile", "docker/mlflow.Dockerfile"):
        for line in re.findall(r"^COPY (?:--chown=\S+ )?(.+) \S+$", (ROOT / dockerfile).read_text(), re.M):
            for src in line.split():
                assert any(f == src or f.startswith(src.rstrip("/") + "/") for f in files), (dockerfile, src)
    for absent in (".venv/", ".git/", "tests/", "docs/", "bench/", "results/", "docker/secrets/", "mlruns/"):
        assert not [f for f in files if f.startswith(absent)], absent
    body = images.context_zip(files)
    assert body == images.context_zip(files)  # the same bytes for the same files
    with zipfile.ZipFile(io.BytesIO(body)) as z:
        assert z.namelist() == files
        assert z.read("pyproject.toml") == (ROOT / "pyproject.toml").read_bytes()


def test_images_before_up_is_refused_in_one_line_naming_up(aws):
    out = setup("images", "--bucket", "my-tmcl")
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith("python docker/aws/setup.py images: no bucket my-tmcl") and "setup.py up --region" in line


def test_images_run_codebuild_with_a_role_of_its_own_and_print_what_the_cluster_pulls(aws):
    import boto3

    made = setup(*UP, "--ssh-cidr", "203.0.113.7/32")
    assert made.returncode == 0, made.stdout + made.stderr
    registry = json.loads(made.stdout.strip().splitlines()[-1])["REPLACE_ME_REGISTRY"]
    out = setup("images", "--bucket", "my-tmcl", "--wait-minutes", "5")
    assert out.returncode == 0, out.stdout + out.stderr
    uris = json.loads(out.stdout.strip().splitlines()[-1])
    assert uris == images.image_uris(registry)
    s3, cb, iam, logs = (boto3.client(s, region_name=REGION) for s in ("s3", "codebuild", "iam", "logs"))
    script = s3.get_object(Bucket="my-tmcl", Key="setup/mlflow/start-mlflow.sh")["Body"].read().decode()
    assert f'IMAGE="{uris["mlflow_image"]}"' in script  # the tracking server pulls what the build pushed
    # the project: the buildspec inline, the context in the bucket, Docker inside, the versions as its environment
    (project,) = cb.batch_get_projects(names=["tmcl-images"])["projects"]
    assert project["source"] == {"type": "S3", "location": "my-tmcl/images/context.zip",
                                 "buildspec": (AWS / "buildspec.yml").read_text()}
    env = project["environment"]
    assert env["privilegedMode"] and env["computeType"] == images.COMPUTE
    assert {v["name"]: v["value"] for v in env["environmentVariables"]} == {"REGISTRY": registry, **images.versions()}
    assert project["serviceRole"] == iam.get_role(RoleName="tmcl-images")["Role"]["Arn"]
    assert project["logsConfig"]["cloudWatchLogs"]["groupName"] == "/aws/codebuild/tmcl-images"
    # the build read the version of the context this run uploaded
    (build_id,) = cb.list_builds_for_project(projectName="tmcl-images")["ids"]
    (build,) = cb.batch_get_builds(ids=[build_id])["builds"]
    assert build["sourceVersion"] == s3.head_object(Bucket="my-tmcl", Key="images/context.zip")["VersionId"]
    assert f"build {build_id}: started" in out.stdout
    body = s3.get_object(Bucket="my-tmcl", Key="images/context.zip")["Body"].read()
    with zipfile.ZipFile(io.BytesIO(body)) as z:
        assert z.namelist() == images.context_files()
    # the role: CodeBuild alone, for this account's project; the policy written in for this bucket
    role = iam.get_role(RoleName="tmcl-images")["Role"]
    (trust,) = role["AssumeRolePolicyDocument"]["Statement"]
    account = registry.split(".")[0]
    assert trust["Principal"] == {"Service": "codebuild.amazonaws.com"}
    assert trust["Condition"]["StringEquals"]["aws:SourceAccount"] == account
    assert trust["Condition"]["ArnLike"]["aws:SourceArn"] == project["arn"]
    policy = json.dumps(iam.get_role_policy(RoleName="tmcl-images", PolicyName="tmcl-images")["PolicyDocument"])
    assert "REPLACE_ME" not in policy and "arn:aws:s3:::my-tmcl/images/context.zip" in policy
    (group,) = logs.describe_log_groups(logGroupNamePrefix="/aws/codebuild/tmcl-images")["logGroups"]
    assert group["retentionInDays"] == images.LOG_DAYS
    # --remove: the project, the role, the log group and the context go; the registry's images stay
    out = setup("images", "--bucket", "my-tmcl", "--remove")
    assert out.returncode == 0, out.stdout + out.stderr
    assert not cb.batch_get_projects(names=["tmcl-images"])["projects"]
    assert "tmcl-images" not in {r["RoleName"] for r in iam.list_roles()["Roles"]}
    assert not logs.describe_log_groups(logGroupNamePrefix="/aws/codebuild/tmcl-images")["logGroups"]
    assert not s3.list_object_versions(Bucket="my-tmcl", Prefix="images/").get("Versions")
    assert boto3.client("ecr", region_name=REGION).describe_repositories(repositoryNames=["tmcl-platform"])
    # built again, then `down` (which the user runs at the end, not knowing of --remove): the build's parts go
    # with the cluster's, the images with their repositories
    assert setup("images", "--bucket", "my-tmcl", "--wait-minutes", "5").returncode == 0
    out = setup("down", "--bucket", "my-tmcl")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "removed CodeBuild project tmcl-images" in out.stdout and "removed role tmcl-images" in out.stdout
    assert not cb.batch_get_projects(names=["tmcl-images"])["projects"]
    assert "tmcl-images" not in {r["RoleName"] for r in iam.list_roles()["Roles"]}
    assert not logs.describe_log_groups(logGroupNamePrefix="/aws/codebuild/tmcl-images")["logGroups"]
    assert not boto3.client("ecr", region_name=REGION).describe_repositories()["repositories"]


def test_a_second_run_updates_the_project_with_what_create_took(monkeypatch):
    """moto has no UpdateProject: botocore's Stubber checks the call against the service's model instead."""
    import boto3
    from botocore.stub import Stubber

    cb = boto3.client("codebuild", region_name=REGION, aws_access_key_id="x", aws_secret_access_key="x")
    spec = images.project_spec(REGION, "my-tmcl", REGISTRY, "arn:aws:iam::123456789012:role/tmcl-images")
    monkeypatch.setattr(images, "client", lambda service, region: cb)
    with Stubber(cb) as stub:
        stub.add_response("batch_get_projects", {"projects": [{"name": "tmcl-images"}]}, {"names": ["tmcl-images"]})
        stub.add_response("update_project", {"project": {"name": "tmcl-images"}}, spec)
        images._project(REGION, spec)
        stub.assert_no_pending_responses()


# a failed build as CodeBuild's BatchGetBuilds returns one (its phases, a phase's contexts, its log stream)
FAILED = {
    "id": "tmcl-images:0b5c", "buildStatus": "FAILED", "currentPhase": "COMPLETED",
    "phases": [{"phaseType": "SUBMITTED", "phaseStatus": "SUCCEEDED"}, {"phaseType": "PRE_BUILD", "phaseStatus": "SUCCEEDED"},
               {"phaseType": "BUILD", "phaseStatus": "FAILED", "contexts": [
                   {"statusCode": "COMMAND_EXECUTION_ERROR",
                    "message": "Error while executing command: docker build --platform linux/amd64 -f docker/Dockerfile "
                               "... Reason: exit status 1"}]},
               {"phaseType": "COMPLETED"}],
    "logs": {"groupName": "/aws/codebuild/tmcl-images", "streamName": "0b5c"},
}


def test_a_failed_build_is_refused_in_one_line_naming_the_phase_the_log_and_the_fix():
    line = images.refusal(FAILED, REGION)
    assert "\n" not in line
    assert line.startswith("build tmcl-images:0b5c FAILED in BUILD (Error while executing command: docker build")
    assert f"aws logs tail /aws/codebuild/tmcl-images --region {REGION} --log-stream-names 0b5c" in line
    assert images.FIXES["BUILD"] in line
    assert images.refusal({**FAILED, "buildStatus": "SUCCEEDED"}, REGION) is None
    stopped = images.refusal({"id": "tmcl-images:1", "buildStatus": "TIMED_OUT", "currentPhase": "BUILD"}, REGION)
    assert "TIMED_OUT in BUILD" in stopped and "CodeBuild console" in stopped


def test_the_wait_for_a_build_is_bounded(monkeypatch):
    class Running:
        def batch_get_builds(self, ids):
            return {"builds": [{"id": ids[0], "buildStatus": "IN_PROGRESS", "currentPhase": "BUILD"}]}

    monkeypatch.setattr(images, "client", lambda service, region: Running())
    with pytest.raises(images.SetupError) as e:
        images.wait(REGION, "tmcl-images:2", minutes=0.001, poll_s=0.01)
    assert "still in BUILD after 0.001 minutes" in str(e.value)
    assert f"aws codebuild stop-build --region {REGION} --id tmcl-images:2" in str(e.value)


def test_the_guide_names_the_tags_and_the_client_versions_the_recipe_uses():
    guide = (ROOT / "docs" / "cluster.md").read_text()
    step = guide[guide.index("### 2. The images"):guide.index("### 3. The machine image")]
    assert "python docker/aws/setup.py images --region $REGION --bucket $BUCKET" in step
    uris = images.image_uris("<registry>")
    for what, uri in uris.items():
        assert f"  {what}: {uri}" in step
    tags = {uri.split("/")[-1] for uri in uris.values()}
    assert set(re.findall(r"tmcl-(?:platform|mlflow):[\w.-]+", step)) == tags  # the hand-built ones too
    pins = dict(line.split("==") for line in (ROOT / "docker" / "constraints.txt").read_text().splitlines()
                if "==" in line)
    assert f"boto3 {pins['boto3']} and docker-py {pins['docker']}" in step
    assert f"most `--wait-minutes`, default {images.WAIT_MINUTES}" in step.replace("\n", " ")
    assert f"CodeBuild stops a build after {images.TIMEOUT_MINUTES}" in step.replace("\n", " ")
