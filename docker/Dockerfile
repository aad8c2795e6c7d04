# Ray node image for tmcl-platform: head and workers of a Ray cluster, and the MLflow server.
#   CPU:  docker build -f docker/Dockerfile -t tmcl-platform:cpu .
#   GPU:  docker build -f docker/Dockerfile --build-arg VARIANT=-gpu -t tmcl-platform:gpu .
# The versions below must match pyproject.toml and the Makefile (tests/test_docker.py checks them).
ARG RAY_VERSION=2.61.0
ARG PYTHON_TAG=py311
ARG VARIANT=
FROM rayproject/ray:${RAY_VERSION}-${PYTHON_TAG}${VARIANT}

# PyTorch first and pinned, like the Makefile, so the resolver never picks another build. A CPU image can
# point TORCH_INDEX_URL at a CPU-only wheel index to stay small; empty takes the default (CUDA) wheel.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=
# headless MuJoCo rendering (EGL) for the episode videos
RUN sudo apt-get update \
    && sudo apt-get install -y --no-install-recommends libegl1 libgl1 libglvnd0 \
    && sudo rm -rf /var/lib/apt/lists/*
RUN pip install --no-cache-dir ${TORCH_INDEX_URL:+--index-url ${TORCH_INDEX_URL}} "torch==${TORCH_VERSION}"

WORKDIR /home/ray/tmcl-platform
COPY --chown=ray:users pyproject.toml README.md ./
COPY --chown=ray:users platform ./platform
COPY --chown=ray:users workers ./workers
COPY --chown=ray:users sweeps ./sweeps
COPY --chown=ray:users dashboards ./dashboards
COPY --chown=ray:users docker/mlflow-auth.ini ./docker/mlflow-auth.ini
# the project with its pinned ranges, plus the PostgreSQL driver (psycopg 3: SQLAlchemy 2.1 takes it for
# postgresql:// URIs) for the MLflow server's backend store and MLflow's auth extra (its basic-auth app)
RUN pip install --no-cache-dir ".[test]" "psycopg[binary]>=3.2" "mlflow[auth]>=3.18,<4" \
    && python -c "import tmcl, ray, mlflow, mujoco; assert ray.__version__ == '${RAY_VERSION}', ray.__version__"

ENV MUJOCO_GL=egl \
    MALLOC_MMAP_THRESHOLD_=33554432 \
    MALLOC_TRIM_THRESHOLD_=4294967296 \
    MALLOC_TOP_PAD_=268435456
# the compose volumes' mount points, the ray user's (a new named volume takes the owner of what it covers)
RUN sudo mkdir -p /mlflow/artifacts /mlflow/auth /shared/results \
    && sudo chown ray:users /mlflow/artifacts /mlflow/auth /shared/results
