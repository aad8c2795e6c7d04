#!/usr/bin/env bash
# The tracking server on the cluster's head, started by the head's first boot (cluster.yaml, UserData) and
# by `ray up` again whenever it runs (docs/cluster.md, "The tracking server"). What it runs:
# - the slim MLflow image (docker/mlflow.Dockerfile) from the cluster's registry, beside Ray's container,
#   published on the head's port 5000 (the cluster's security group lets only the nodes and an SSH tunnel
#   reach it); it accepts the Host headers of the nodes (the head's private address) and of a tunnel from
#   any local port (localhost:*, 127.0.0.1:*: docs/cluster.md, step 8);
# - the backend store and the users in the PostgreSQL database that setup.py made (RDS: it outlives
#   `ray down`, and RDS backs it up every day; `setup.py snapshot` takes one at will);
# - artifacts on S3 through the server (--artifacts-destination), with the head's instance role: no keys.
# Its secrets come from SSM Parameter Store with the head's role, into files only root reads, which the
# container gets read-only: none is in an argv, an environment variable or `docker inspect`.
# The values below are what `setup.py up` wrote into the copy of this file it uploaded to the bucket.
set -euo pipefail

REGISTRY="@REGISTRY@"          # <account>.dkr.ecr.<region>.amazonaws.com
IMAGE="@IMAGE@"                # $REGISTRY/tmcl-mlflow:<MLflow's version>
BUCKET="@BUCKET@"              # artifacts under s3://$BUCKET/mlflow
DB_HOST="@DB_HOST@"            # the RDS instance's endpoint
PARAMS="@PARAMS@"              # the SSM parameters' prefix, e.g. /tmcl/mlflow

TOKEN=$(curl -sfX PUT http://169.254.169.254/latest/api/token -H "X-aws-ec2-metadata-token-ttl-seconds: 300")
meta() { curl -sf -H "X-aws-ec2-metadata-token: $TOKEN" "http://169.254.169.254/latest/meta-data/$1"; }
REGION=$(meta placement/region)
HOST_IP=$(meta local-ipv4)

install -d -m 700 /opt/tmcl/secrets
for name in db-password admin-password flask-secret job-password; do
    aws ssm get-parameter --region "$REGION" --name "$PARAMS/$name" --with-decryption \
        --query Parameter.Value --output text > "/opt/tmcl/secrets/$name"
done
chmod 600 /opt/tmcl/secrets/*
# the container's user (uid 1000) reads them through the read-only mount
chown 1000:1000 /opt/tmcl/secrets/*

# the users' store in the same database server, a database of its own
cat > /opt/tmcl/secrets/auth.ini <<INI
[mlflow]
default_permission = NO_PERMISSIONS
database_uri = postgresql://mlflow@${DB_HOST}:5432/mlflow_auth
admin_username = admin
authorization_function = mlflow.server.auth:authenticate_request_basic_auth
grant_default_workspace_access = false
INI
chown 1000:1000 /opt/tmcl/secrets/auth.ini

# the head's first boot may run this before Docker's daemon is up: wait for it (5 minutes at most)
for i in $(seq 1 60); do
    docker info > /dev/null 2>&1 && break
    if [ "$i" -eq 60 ]; then echo "tmcl-mlflow: Docker did not come up in 5 minutes" >&2; exit 1; fi
    sleep 5
done
aws ecr get-login-password --region "$REGION" | docker login --username AWS --password-stdin "$REGISTRY"
docker pull "$IMAGE"
docker rm -f tmcl-mlflow 2>/dev/null || true
# the image's entrypoint reads the secrets from the read-only mount and makes the users' database; the
# database's own password reaches libpq as PGPASSWORD inside the server's process only
docker run -d --name tmcl-mlflow --restart unless-stopped -p 5000:5000 \
    -v /opt/tmcl/secrets:/run/secrets:ro \
    -e MLFLOW_AUTH_CONFIG_PATH=/run/secrets/auth.ini \
    -e MLFLOW_SERVER_ALLOWED_HOSTS="${HOST_IP}:5000,localhost:*,127.0.0.1:*" \
    "$IMAGE" --app-name basic-auth --host 0.0.0.0 --port 5000 --workers 2 \
    --backend-store-uri "postgresql://mlflow@${DB_HOST}:5432/mlflow" \
    --artifacts-destination "s3://${BUCKET}/mlflow"

# the jobs' own user, with no permission but on what it creates (it is never the admin): made once
for _ in $(seq 1 60); do curl -sf http://127.0.0.1:5000/health > /dev/null && break; sleep 5; done
python3 - <<PY
import base64, json, urllib.request, urllib.error
def call(path, body, user, password):
    req = urllib.request.Request("http://127.0.0.1:5000" + path, data=json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json", "Authorization": "Basic " +
                                          base64.b64encode(f"{user}:{password}".encode()).decode()})
    try:
        urllib.request.urlopen(req, timeout=30).read()
    except urllib.error.HTTPError as e:
        if e.code != 400:  # 400: the user exists already
            raise
admin = open("/opt/tmcl/secrets/admin-password").read().strip()
job = open("/opt/tmcl/secrets/job-password").read().strip()
call("/api/2.0/mlflow/users/create", {"username": "tmcl-job", "password": job}, "admin", admin)
PY
echo "tmcl-mlflow: serving on ${HOST_IP}:5000 (users admin, tmcl-job)"
