# The runtime environment of `ray job submit` (docs/cluster.md): the code that runs is the code submitted,
# and nothing else of the checkout. `python -m workers.infra.runtime_env` prints it as JSON, paths made absolute,
# with the checkout's commit added (Ray's upload never carries .git) and TMCL_GIT_DIRTY=true where the
# upload holds a change or a file git does not track:
#   ray job submit --address http://127.0.0.1:8265 --runtime-env-json "$(python -m workers.infra.runtime_env)" -- tmcl ...
# `py_modules` uploads the five packages and puts them first on the job's import path, ahead of any copy
# installed on the nodes (the image's, or an editable install), for the entrypoint and every actor: the
# `tmcl` console script the entrypoint names is the image's, but the `tmcl_cli` it imports is the one
# submitted. There is no working_dir: the job needs nothing else of the checkout (tests, docs, benchmarks,
# local stores).
py_modules:
  - platform/tmcl
  - tmcl_cli
  - workers
  - sweeps
  - dashboards
# `ray job stop` sends SIGTERM, then SIGKILL after RAY_JOB_STOP_WAIT_TIME_S (Ray's default: 3 s); a sweep
# needs longer to end its trials and mark their runs KILLED (the job's supervisor reads it from here)
env_vars:
  RAY_JOB_STOP_WAIT_TIME_S: "120"
# gitignore patterns, matched inside each package (Ray applies them to py_modules too): caches, and
# anything that may hold a secret or local data
excludes:
  - __pycache__
  - "*.pyc"
  - "*.egg-info"
  - .pytest_cache
  - .ruff_cache
  - .env
  - .env.*
  - "*.env"
  - .envrc
  - .netrc
  - "*.pem"
  - "*.key"
  - "*.p12"
  - "*.pfx"
  - "*.crt"
  - id_rsa*
  - id_ecdsa*
  - id_ed25519*
  - "*credentials*"
  - "*secret*"
  - "*token*"
  - mlflow.db
  - "*.db"
  - mlruns
  - mlartifacts
  - runs
  - results
  - reports
  - ray_results
  - .git
