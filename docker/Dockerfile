# Ray node image for tmcl-platform: the head (CPU) and the workers (GPU) of a Ray cluster. Built for the
# nodes' platform whatever the machine that builds it (docs/cluster.md: build on an EC2 instance in the region):
#   CPU:  docker build --platform linux/amd64 -f docker/Dockerfile -t tmcl-platform:cpu .
#   GPU:  docker build --platform linux/amd64 -f docker/Dockerfile --build-arg VARIANT=-gpu -t tmcl-platform:gpu .
# The versions below must match pyproject.toml and the Makefile (tests/test_docker.py checks them); every
# other Python distribution is pinned by docker/constraints.txt (regenerate it: docker/README.md).
ARG RAY_VERSION=2.61.0
ARG PYTHON_TAG=py311
ARG VARIANT=
FROM rayproject/ray:${RAY_VERSION}-${PYTHON_TAG}${VARIANT}
# an ARG set before FROM is visible to FROM only: declared again, the stage's RUNs see its value
ARG RAY_VERSION
ARG VARIANT

# headless MuJoCo rendering (EGL) for the episode videos; the compose volumes' mount points, owned by ray
# (a new named volume is filled with what the image has at its mount point, owner included)
# (user ids as numbers, hadolint DL3066: the base image's ray user is 1000 in group users, 100)
USER 0
# DL3008 (apt versions unpinned): Ubuntu's archive drops a package's old versions on every update, so an
# apt pin breaks the next build; the base image's tag fixes the Ubuntu release
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libgl1 libglvnd0 \
    && rm -rf /var/lib/apt/lists/* \
    && mkdir -p /mlflow/artifacts /mlflow/auth /shared/results \
    && chown ray:users /mlflow/artifacts /mlflow/auth /shared/results
USER 1000:100

WORKDIR /home/ray/tmcl-platform
COPY --chown=ray:users docker/constraints.txt ./docker/constraints.txt
# PyTorch first, alone (its dependencies come pinned with the project's below), from PyTorch's CPU wheel
# index for the CPU image and PyPI (whose Linux wheel is the CUDA build) for the GPU one; TORCH_INDEX_URL
# overrides either
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=
RUN index="${TORCH_INDEX_URL}"; \
    if [ -z "$index" ]; then \
        if [ "${VARIANT}" = "-gpu" ]; then index=https://pypi.org/simple; \
        else index=https://download.pytorch.org/whl/cpu; fi; \
    fi; \
    pip install --no-cache-dir --no-deps --index-url "$index" "torch==${TORCH_VERSION}"

COPY --chown=ray:users pyproject.toml README.md ./
COPY --chown=ray:users platform ./platform
COPY --chown=ray:users tmcl_cli ./tmcl_cli
COPY --chown=ray:users workers ./workers
COPY --chown=ray:users sweeps ./sweeps
COPY --chown=ray:users dashboards ./dashboards
COPY --chown=ray:users docker/mlflow-auth.ini ./docker/mlflow-auth.ini
# the project and its test extra, the PostgreSQL driver (psycopg 3: SQLAlchemy 2.1 takes it for
# postgresql:// URIs) for the MLflow server's backend store, MLflow's auth extra (its basic-auth app), boto3
# (Ray's AWS provider on the head; cluster.yaml states every set-up command, so Ray installs none), every
# version from the constraints; then the build fails unless the image holds the Ray it was named for and a
# CUDA build of torch exactly when VARIANT=-gpu
RUN pip install --no-cache-dir -c docker/constraints.txt ".[test]" "psycopg[binary]" "mlflow[auth]" "boto3" \
    && python -c "import os, ray, torch, tmcl, mlflow, mujoco, flask_wtf, psycopg; \
gpu = os.environ['VARIANT'] == '-gpu'; \
assert ray.__version__ == os.environ['RAY_VERSION'], ('ray', ray.__version__); \
assert torch.__version__.split('+')[0] == os.environ['TORCH_VERSION'], ('torch', torch.__version__); \
assert (torch.version.cuda is not None) == gpu, ('VARIANT=' + os.environ['VARIANT'], 'torch', torch.__version__, 'CUDA', torch.version.cuda)"

# the NVIDIA container runtime exposes what these name: CUDA (compute, utility) and the EGL that MuJoCo
# renders the episode videos with (graphics)
ENV MUJOCO_GL=egl \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics \
    MALLOC_MMAP_THRESHOLD_=33554432 \
    MALLOC_TRIM_THRESHOLD_=4294967296 \
    MALLOC_TOP_PAD_=268435456
