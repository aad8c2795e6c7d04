# The MLflow tracking server alone: slim Python, MLflow with its basic-auth app, the PostgreSQL driver and
# boto3 (artifacts on S3 through the server's own role), every version from docker/constraints.txt, the
# project's tested ones. No Ray, no torch: a few hundred MB, where the cluster's GPU image is ~10 GB.
#   docker build --platform linux/amd64 -f docker/mlflow.Dockerfile -t tmcl-mlflow:3.18.2 .
# docs/cluster.md, "The tracking server", runs it on the cluster's head; docker/tracking.yaml on a host.
FROM python:3.11-slim

WORKDIR /opt/mlflow
COPY docker/constraints.txt ./constraints.txt
# DL3013 (pip versions): every version comes from the constraints file
# hadolint ignore=DL3013
RUN pip install --no-cache-dir -c constraints.txt "mlflow[auth]" "psycopg[binary]" "boto3" \
    && python -c "import mlflow, psycopg, boto3, flask_wtf; print('mlflow', mlflow.__version__)" \
    && useradd --uid 1000 --create-home mlflow \
    && mkdir -p /mlflow/artifacts /mlflow/auth \
    && chown 1000:1000 /mlflow/artifacts /mlflow/auth
COPY docker/mlflow-auth.ini docker/mlflow_entrypoint.py ./
ENV MLFLOW_AUTH_CONFIG_PATH=/opt/mlflow/mlflow-auth.ini
USER 1000:1000
EXPOSE 5000
# the secrets from /run/secrets, the users' database made where missing, then `mlflow server` with the
# container's arguments (docker/mlflow_entrypoint.py)
ENTRYPOINT ["python", "/opt/mlflow/mlflow_entrypoint.py"]
CMD ["--host", "0.0.0.0", "--port", "5000"]
