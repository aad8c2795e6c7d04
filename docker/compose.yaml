# A small Ray cluster on one host: a Ray head, scalable Ray workers (CPU, and GPU ones under the `gpu`
# profile), and an MLflow server with MLflow's authentication on PostgreSQL, with an artifact volume shared
# by every node. See docker/README.md. The secrets are files in docker/secrets/ (git-ignored, never uploaded
# with a job), each given only to the containers that use it, as a file (/run/secrets/<name>), never on a
# command line or in `docker inspect`; the published ports listen on 127.0.0.1 only.
#   docker compose -f docker/compose.yaml up -d --scale ray-worker=2
#   docker compose -f docker/compose.yaml --profile gpu up -d   # + a GPU worker
x-node: &node
  image: tmcl-platform:cpu
  build:
    context: ..
    dockerfile: docker/Dockerfile
  shm_size: 2gb
  environment:
    RAY_AUTH_TOKEN_PATH: /run/secrets/ray_auth_token
    MLFLOW_TRACKING_URI: http://mlflow:5000
    MLFLOW_TRACKING_USERNAME: admin
  secrets: [ray_auth_token, mlflow_admin_password]
  # MLflow's client reads the password from MLFLOW_TRACKING_PASSWORD only: the node's shell sets it from the
  # secret file for the Ray processes it starts (the trials inherit it); the file's path is all `ps` shows
  entrypoint: ["sh", "-c", "export MLFLOW_TRACKING_PASSWORD=\"$$(cat /run/secrets/mlflow_admin_password)\"; exec \"$$@\"", "node"]
  volumes:
    - mlflow-artifacts:/mlflow/artifacts
    - results:/shared/results

services:
  postgres:
    image: postgres:16.6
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
    image: tmcl-platform:cpu
    build:
      context: ..
      dockerfile: docker/Dockerfile
    depends_on:
      postgres:
        condition: service_healthy
    # MLflow's basic-auth app: every request needs a user; the admin is created on first start with the
    # password from its secret; users, permissions: docker/mlflow-auth.ini and docker/README.md. The
    # backend's password reaches libpq as PGPASSWORD, set by the shell from the secret file.
    # --allowed-hosts: MLflow 3 answers 403 to any Host header but localhost and private IPs unless told;
    # the nodes call it http://mlflow:5000, the host's browser http://localhost:5000
    environment:
      MLFLOW_AUTH_CONFIG_PATH: /home/ray/tmcl-platform/docker/mlflow-auth.ini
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
        --allowed-hosts mlflow,mlflow:5000,localhost,localhost:5000,127.0.0.1,127.0.0.1:5000
    volumes:
      - mlflow-artifacts:/mlflow/artifacts
      - mlflow-auth:/mlflow/auth
    ports:
      - "127.0.0.1:5000:5000"

  ray-head:
    <<: *node
    depends_on: [mlflow]
    command: ray start --head --port 6379 --dashboard-host 0.0.0.0 --num-cpus 1 --block
    ports:
      - "127.0.0.1:8265:8265"

  ray-worker:
    <<: *node
    depends_on: [ray-head]
    command: ray start --address ray-head:6379 --block

  # a GPU worker (the paper preset): the GPU image, and the host's NVIDIA GPUs reserved for it
  # (needs the NVIDIA Container Toolkit on the host)
  ray-gpu-worker:
    <<: *node
    profiles: [gpu]
    image: tmcl-platform:gpu
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        VARIANT: -gpu
    depends_on: [ray-head]
    command: ray start --address ray-head:6379 --block
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]

volumes:
  postgres-data:
  mlflow-artifacts:
  mlflow-auth:
  results:

# make them once: docker/README.md ("Secrets")
secrets:
  ray_auth_token:
    file: ./secrets/ray_auth_token
  postgres_password:
    file: ./secrets/postgres_password
  mlflow_admin_password:
    file: ./secrets/mlflow_admin_password
  mlflow_flask_secret:
    file: ./secrets/mlflow_flask_secret
