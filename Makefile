# The two commands of the README: `make run` and `make test`. Both set up .venv when needed and skip
# set-up when nothing changed. Every distribution the cluster image installs is installed here at the
# image's version (docker/constraints.txt): the client's Ray and MLflow are the cluster's. torch 2.13.0
# comes from pip's default index unless TORCH_INDEX names another: on Linux x86-64 PyPI's wheel is the
# CUDA build (GPU machines), so on a CPU-only machine use
#   make setup TORCH_INDEX=https://download.pytorch.org/whl/cpu
# (where pip is configured with a local CPU wheel, as on this project's CI machines, the default is it).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TORCH_INDEX ?=
# glibc's default malloc thresholds page-fault every fresh activation tensor (docs/performance.md,
# "The allocator matters"); these keep freed blocks for reuse.
export MALLOC_MMAP_THRESHOLD_ ?= 33554432
export MALLOC_TRIM_THRESHOLD_ ?= 4294967296
export MALLOC_TOP_PAD_ ?= 268435456

.PHONY: setup run test test-fast test-slow test-extended test-learning test-browser gpu-check lint bench clean clean-runs study study-mujoco study-scaling study-scaling-resume study-attribution study-attribution-resume

setup: $(STAMP)

$(STAMP): pyproject.toml docker/constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	@$(PY) -c "import torch; print('torch', torch.__version__, '(CUDA build)' if torch.version.cuda else '(CPU build)')"
	$(PY) -m pip install -q -c docker/constraints.txt -e '.[dev]'
	@touch $(STAMP)

# the main job: T-MCL on Pendulum, quick preset (minutes on 2 cores), tracked in ./mlflow.db
run: $(STAMP)
	$(VENV)/bin/tmcl train --env pendulum --method tmcl --preset quick

test: $(STAMP)
	$(PY) -m pytest

# the edit loop: the default suite without the tests marked runtime (those that start Ray, an MLflow server
# or a tmcl run; tests/conftest.py fails an unmarked one that does)
test-fast: $(STAMP)
	$(PY) -m pytest -m 'not runtime and not slow and not learning and not browser and not extended'


# the three-seed CPU study (docs/results/cpu-study): 30 runs in a store of its own, then its
# report into docs/results/cpu-study (59 min measured on 2 cores). Two trials at a time, each on one
# core (a trial's small matmuls and per-step Python use a second thread poorly); more cores:
# STUDY_CONCURRENT=<trials>. It replaces an earlier study's store.
STUDY := results/cpu-study
STUDY_CONCURRENT ?= 2
study: $(STAMP)
	rm -rf $(STUDY) && mkdir -p $(STUDY)
	$(VENV)/bin/tmcl sweep study --env pendulum,cartpole_swingup --preset study --seeds 3 --experiment cpu-study \
		--max-concurrent $(STUDY_CONCURRENT) \
		--tracking-uri sqlite:///$(CURDIR)/$(STUDY)/mlflow.db --storage-path $(CURDIR)/$(STUDY)/tune
	$(VENV)/bin/tmcl report --experiment cpu-study --tracking-uri sqlite:///$(CURDIR)/$(STUDY)/mlflow.db \
		--out docs/results/cpu-study

# the three-seed MuJoCo study (docs/results/mujoco-study): T-MCL, PETS and CaDM on HalfCheetah,
# CrippledAnt, Hopper and SlimHumanoid, 36 runs and their exact-simulator references (computed afresh: the study's own cache), then
# the report into docs/results/mujoco-study. It replaces an earlier study's store.
STUDY_MUJOCO := results/mujoco-study
study-mujoco: $(STAMP)
	rm -rf $(STUDY_MUJOCO) && mkdir -p $(STUDY_MUJOCO)
	TMCL_CACHE_DIR=$(CURDIR)/$(STUDY_MUJOCO)/cache $(VENV)/bin/tmcl sweep study-mujoco --env halfcheetah,crippled_ant,hopper,slim_humanoid \
		--preset study-mujoco --seeds 3 --experiment mujoco-study --max-concurrent $(STUDY_CONCURRENT) \
		--tracking-uri sqlite:///$(CURDIR)/$(STUDY_MUJOCO)/mlflow.db --storage-path $(CURDIR)/$(STUDY_MUJOCO)/tune
	$(VENV)/bin/tmcl report --experiment mujoco-study --tracking-uri sqlite:///$(CURDIR)/$(STUDY_MUJOCO)/mlflow.db \
		--out docs/results/mujoco-study

# the HalfCheetah data-scaling study (docs/results/halfcheetah-scaling): T-MCL, PETS and CaDM at 2,000, 8,000
# and 16,000 training transitions, seeds 0-2 paired, 27 runs and their exact-simulator references (the study's
# own cache), then the report into docs/results/halfcheetah-scaling. It replaces an earlier study's store.
# Stopped with Ctrl-C, `make study-scaling-resume` continues it and writes the report. `make test-extended` runs
# it smoke-sized: STUDY_SCALING_PRESET=smoke STUDY_SCALING_SEEDS=1 and a store and report of its own.
STUDY_SCALING ?= results/halfcheetah-scaling
STUDY_SCALING_OUT ?= docs/results/halfcheetah-scaling
STUDY_SCALING_PRESET ?= study-scaling
STUDY_SCALING_SEEDS ?= 3
STUDY_SCALING_DB = sqlite:///$(abspath $(STUDY_SCALING))/mlflow.db
study-scaling: $(STAMP)
	rm -rf $(STUDY_SCALING) && mkdir -p $(STUDY_SCALING)
	TMCL_CACHE_DIR=$(abspath $(STUDY_SCALING))/cache $(VENV)/bin/tmcl sweep study-scaling --env halfcheetah \
		--preset $(STUDY_SCALING_PRESET) --seeds $(STUDY_SCALING_SEEDS) --experiment halfcheetah-scaling \
		--max-concurrent $(STUDY_CONCURRENT) --tracking-uri $(STUDY_SCALING_DB) --storage-path $(abspath $(STUDY_SCALING))/tune
	$(VENV)/bin/tmcl report --experiment halfcheetah-scaling --tracking-uri $(STUDY_SCALING_DB) --out $(STUDY_SCALING_OUT)

study-scaling-resume: $(STAMP)
	@d=$$(ls -d $(abspath $(STUDY_SCALING))/tune/study-scaling-* 2>/dev/null | head -n 1); \
	test -n "$$d" || { echo "no scaling study to continue under $(STUDY_SCALING)/tune: start one with make study-scaling"; exit 2; }; \
	echo "continuing $$d"; TMCL_CACHE_DIR=$(abspath $(STUDY_SCALING))/cache $(VENV)/bin/tmcl sweep --resume "$$d"
	$(VENV)/bin/tmcl report --experiment halfcheetah-scaling --tracking-uri $(STUDY_SCALING_DB) --out $(STUDY_SCALING_OUT)

# the HalfCheetah attribution study (docs/results/halfcheetah-attribution): is T-MCL's gain the heads? At the scaling
# study's largest scale (preset study-scaling, 8 training episodes per iteration, 16,000 transitions): T-MCL, PETS,
# CaDM, MH-PETS, T-MCL non-adaptive and without context on seeds 0-4 (sweep study-attribution), then MCL, GrBAL,
# ReBAL and PEARL on seeds 0-2 (sweep study-attribution-baselines), paired; a store and reference cache of their own,
# then the report into docs/results/halfcheetah-attribution, with the verdicts of its criteria (criteria.yaml there,
# fixed before the runs). It replaces an earlier study's store. Stopped with
# Ctrl-C, `make study-attribution-resume` continues whichever part is unfinished, starts the second if it never
# began, and writes the report. The slow suite runs it smoke-sized (STUDY_ATTRIBUTION_PRESET=smoke, one seed
# each, a store and report of its own).
STUDY_ATTRIBUTION ?= results/halfcheetah-attribution
STUDY_ATTRIBUTION_OUT ?= docs/results/halfcheetah-attribution
STUDY_ATTRIBUTION_PRESET ?= study-scaling
STUDY_ATTRIBUTION_SEEDS ?= 5
STUDY_ATTRIBUTION_BASELINE_SEEDS ?= 3
STUDY_ATTRIBUTION_DB = sqlite:///$(abspath $(STUDY_ATTRIBUTION))/mlflow.db
STUDY_ATTRIBUTION_CRITERIA ?= docs/results/halfcheetah-attribution/criteria.yaml
ATTRIBUTION_SWEEP = TMCL_CACHE_DIR=$(abspath $(STUDY_ATTRIBUTION))/cache $(VENV)/bin/tmcl sweep
ATTRIBUTION_ARGS = --env halfcheetah --preset $(STUDY_ATTRIBUTION_PRESET) --experiment halfcheetah-attribution \
	--max-concurrent $(STUDY_CONCURRENT) --tracking-uri $(STUDY_ATTRIBUTION_DB) --storage-path $(abspath $(STUDY_ATTRIBUTION))/tune
ATTRIBUTION_REPORT = $(VENV)/bin/tmcl report --experiment halfcheetah-attribution --tracking-uri $(STUDY_ATTRIBUTION_DB) \
	--out $(STUDY_ATTRIBUTION_OUT) --paired-iterations 7-9 --criteria $(abspath $(STUDY_ATTRIBUTION_CRITERIA))
# each part in turn: continued where its Tune directory exists (finished trials kept), started where it does not
ATTRIBUTION_PARTS = t=$(abspath $(STUDY_ATTRIBUTION))/tune; \
	for part in study-attribution:$(STUDY_ATTRIBUTION_SEEDS) study-attribution-baselines:$(STUDY_ATTRIBUTION_BASELINE_SEEDS); do \
	  name=$${part%%:*}; d=$$(ls -d $$t/$$name-halfcheetah-* 2>/dev/null | head -n 1); \
	  if test -n "$$d"; then echo "continuing $$d"; $(ATTRIBUTION_SWEEP) --resume "$$d" || exit $$?; \
	  else $(ATTRIBUTION_SWEEP) $$name --seeds $${part\#\#*:} $(ATTRIBUTION_ARGS) || exit $$?; fi; \
	done
study-attribution: $(STAMP)
	rm -rf $(STUDY_ATTRIBUTION) && mkdir -p $(STUDY_ATTRIBUTION)
	@$(ATTRIBUTION_PARTS)
	$(ATTRIBUTION_REPORT)

study-attribution-resume: $(STAMP)
	@ls -d $(abspath $(STUDY_ATTRIBUTION))/tune/study-attribution-* >/dev/null 2>&1 || { echo "no attribution study to \
	continue under $(STUDY_ATTRIBUTION)/tune: start one with make study-attribution"; exit 2; }
	@$(ATTRIBUTION_PARTS)
	$(ATTRIBUTION_REPORT)

# the slow tests; PostgreSQL (Debian's package, installed when missing) for the MLflow-on-PostgreSQL test
test-slow: $(STAMP)
	command -v initdb || ls /usr/lib/postgresql/*/bin/initdb || (apt-get update && apt-get install -y postgresql)
	$(PY) -m pytest -m slow

# the fault and resume tests past CI's time on 2 cores (a worker node lost mid-run and replaced, a sweep
# resumed after Ctrl-C); run them before submitting a change to the runtime or the sweeps
test-extended: $(STAMP)
	$(PY) -m pytest -m extended

# the learning checks too long for CI (PEARL's SAC alone, ~10 minutes on 2 cores, and its posterior, ~20)
test-learning: $(STAMP)
	$(PY) -m pytest -m learning

# in real headless Chromium (Debian's package, installed when missing): the HTML report, and MLflow's own UI
# (a real `mlflow server` over a smoke sweep's store: the runs table, the parent run's report, the runs'
# descriptions); screenshots of those pages in results/test-browser/
test-browser: $(STAMP)
	command -v chromium || (apt-get update && apt-get install -y chromium)
	$(PY) -m pytest -m browser
	@echo "screenshots of MLflow's pages: results/test-browser/"

# everything that needs CUDA (tests, a smoke run, the benchmarks), on a machine with a GPU and a CUDA
# build of torch; appends to bench/RESULTS.md. PY=... runs it under another interpreter.
gpu-check: $(STAMP)
	PY=$(PY) bash bench/gpu_check.sh

lint: $(STAMP)
	$(VENV)/bin/ruff check platform workers sweeps dashboards tests bench tmcl_cli
	$(VENV)/bin/lint-imports --no-cache

# the environment and caches; tracked runs (mlflow.db, mlruns/) and results stay
clean:
	rm -rf $(VENV) MUJOCO_LOG.TXT .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
	@echo "kept tracked runs and results (mlflow.db, mlruns/, runs/, results/, reports/): 'make clean-runs' deletes them"

# deletes every tracked run and result in this directory
clean-runs:
	@echo "deleting mlflow.db, mlruns/, mlartifacts/, runs/, results/, reports/"
	rm -rf mlflow.db mlruns mlartifacts runs results reports
