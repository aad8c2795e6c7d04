# The MLflow tracking server: PostgreSQL and MLflow with its authentication (the basic-auth app), alone on a
# host of its own that a cloud cluster's nodes reach, or inside the one-host cluster (compose.yaml includes
# this file). See docker/README.md ("The tracking server on its own host").
#   cp docker/tracking.env.example docker/.env   # then set the bind address and the allowed hosts
#   docker compose -f docker/tracking.yaml up -d --build
# Two values come from the environment file (docker/.env here; compose.yaml gives local.env): where the port
# is published, and the Host headers MLflow accepts. Neither is a secret. The secrets are files in
# docker/secrets/, each given only to the containers that use it, as /run/secrets/<name>, never in the
# environment, on a command line or in `docker inspect`.
name: tmcl-tracking

services:
  postgres:
    image: postgres:16.6
    restart: unless-stopped
    environment:
      POSTGRES_USER: mlflow
      POSTGRES_PASSWORD_FILE: /run/secrets/postgres_password
      POSTGRES_DB: mlflow
    secrets: [postgres_password]
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mlflow"]
      interval: 5s
      retries: 10

  mlflow:
    # the slim MLflow image (no Ray, no torch): docker/mlflow.Dockerfile
    image: tmcl-mlflow:3.18.2
    build:
      context: ..
      dockerfile: docker/mlflow.Dockerfile
    restart: unless-stopped
    depends_on:
      postgres:
        condition: service_healthy
    # MLflow's basic-auth app: every request needs a user; the admin is created on first start with the
    # password from its secret; users, permissions: docker/mlflow-auth.ini and docker/README.md. The
    # backend's password reaches libpq as PGPASSWORD, set by the shell from the secret file.
    # MLFLOW_SERVER_ALLOWED_HOSTS (what --allowed-hosts sets): the Host headers MLflow 3 accepts, port
    # included (a client of http://10.0.1.5:5000 sends "10.0.1.5:5000"); any other gets 403. It replaces
    # MLflow's default list (localhost and the private IP ranges), so name every way clients reach it.
    environment:
      MLFLOW_AUTH_CONFIG_PATH: /opt/mlflow/mlflow-auth.ini
      MLFLOW_SERVER_ALLOWED_HOSTS: ${TMCL_MLFLOW_ALLOWED_HOSTS:?set TMCL_MLFLOW_ALLOWED_HOSTS in the env file (docker/README.md)}
    secrets: [postgres_password, mlflow_admin_password, mlflow_flask_secret]
    entrypoint:
      - sh
      - -c
      - >-
        export PGPASSWORD="$$(cat /run/secrets/postgres_password)"
        MLFLOW_AUTH_ADMIN_PASSWORD="$$(cat /run/secrets/mlflow_admin_password)"
        MLFLOW_FLASK_SERVER_SECRET_KEY="$$(cat /run/secrets/mlflow_flask_secret)";
        exec mlflow server --app-name basic-auth --host 0.0.0.0 --port 5000 --workers 2
        --backend-store-uri postgresql://mlflow@postgres:5432/mlflow
        --artifacts-destination /mlflow/artifacts
    # /health answers without a user (the basic-auth app leaves it open) and whatever the Host header
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:5000/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 6
      start_period: 60s
    volumes:
      - mlflow-artifacts:/mlflow/artifacts
      - mlflow-auth:/mlflow/auth
    # published on one address of the host only: 127.0.0.1 for the one-host cluster, the host's private
    # address (the one the cluster's nodes route to) for a cloud cluster
    ports:
      - "${TMCL_MLFLOW_BIND:?set TMCL_MLFLOW_BIND in the env file (docker/README.md)}:5000:5000"

volumes:
  postgres-data:
  mlflow-artifacts:
  mlflow-auth:

# make them once: docker/README.md ("Secrets")
secrets:
  postgres_password:
    file: ./secrets/postgres_password
  mlflow_admin_password:
    file: ./secrets/mlflow_admin_password
  mlflow_flask_secret:
    file: ./secrets/mlflow_flask_secret
