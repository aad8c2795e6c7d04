# A small Ray cluster on one host: a Ray head, scalable Ray workers (CPU, and GPU ones under the `gpu`
# profile), and an MLflow server on PostgreSQL with an artifact volume shared by every node. See
# docker/README.md. docker/.env (git-ignored, never uploaded with a job) must set RAY_AUTH_TOKEN and
# POSTGRES_PASSWORD; the published ports listen on 127.0.0.1 only.
#   docker compose -f docker/compose.yaml --env-file docker/.env up -d --scale ray-worker=2
#   docker compose -f docker/compose.yaml --env-file docker/.env --profile gpu up -d   # + a GPU worker
x-node: &node
  image: tmcl-platform:cpu
  build:
    context: ..
    dockerfile: docker/Dockerfile
  shm_size: 2gb
  environment:
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN in docker/.env (any long random string)}
    MLFLOW_TRACKING_URI: http://mlflow:5000
  volumes:
    - mlflow-artifacts:/mlflow/artifacts
    - results:/shared/results

services:
  postgres:
    image: postgres:16.6
    environment:
      POSTGRES_USER: mlflow
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env (any long random string)}
      POSTGRES_DB: mlflow
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mlflow"]
      interval: 5s
      retries: 10

  mlflow:
    <<: *node
    depends_on:
      postgres:
        condition: service_healthy
    # --allowed-hosts: MLflow 3 answers 403 to any Host header but localhost and private IPs unless told;
    # the nodes call it http://mlflow:5000, the host's browser http://localhost:5000
    command: >
      mlflow server --host 0.0.0.0 --port 5000 --workers 2
      --backend-store-uri postgresql://mlflow:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}@postgres:5432/mlflow
      --artifacts-destination /mlflow/artifacts
      --allowed-hosts mlflow,mlflow:5000,localhost,localhost:5000,127.0.0.1,127.0.0.1:5000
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
  results:
