# The runtime environment of `ray job submit` (README, "Jobs on a Ray cluster"): the code that runs is
# the code submitted. `python -m workers.runtime_env` prints it as JSON, paths made absolute, with the
# checkout's commit added (Ray's upload always leaves .git out):
#   ray job submit --address http://<head>:8265 --runtime-env-json "$(python -m workers.runtime_env)" -- tmcl ...
# (`--runtime-env workers/runtime_env.yaml` from the repository root works too, without the commit tag.)
# `py_modules` uploads the four packages and puts them first on the job's import path, ahead of any copy
# installed on the nodes (the image's, or an editable install), for the entrypoint and every actor.
working_dir: .
py_modules:
  - platform/tmcl
  - workers
  - sweeps
  - dashboards
excludes:
  - .venv
  - .env
  - docker/.env
  - docker/secrets
  - "*.egg-info"
  - __pycache__
  - .pytest_cache
  - .ruff_cache
  - mlflow.db
  - mlruns
  - mlartifacts
  - runs
  - results
  - reports
  - ray_results
  - .git
