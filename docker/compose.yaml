# A small Ray cluster on one host: a Ray head, scalable Ray workers, and an MLflow server on PostgreSQL
# with an artifact volume shared by every node. See docker/README.md.
#   docker compose -f docker/compose.yaml up -d --scale ray-worker=2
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
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-mlflow}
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
    command: >
      mlflow server --host 0.0.0.0 --port 5000 --workers 2
      --backend-store-uri postgresql://mlflow:${POSTGRES_PASSWORD:-mlflow}@postgres:5432/mlflow
      --artifacts-destination /mlflow/artifacts
    ports:
      - "5000:5000"

  ray-head:
    <<: *node
    depends_on: [mlflow]
    command: ray start --head --port 6379 --dashboard-host 0.0.0.0 --num-cpus 1 --block
    ports:
      - "8265:8265"

  ray-worker:
    <<: *node
    depends_on: [ray-head]
    command: ray start --address ray-head:6379 --block

volumes:
  postgres-data:
  mlflow-artifacts:
  results:
