# sacla-jax: every target that needs Python depends on the venv, so `make train` and
# `make test` work on a fresh clone. The venv is rebuilt only when pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
EXTRAS ?= test,tensorboard
ENV ?= pendulum
STEPS ?=
SEEDS ?=
METHODS ?=
OUT ?=
# evaluate / figures / export: RUN=DIR, or (empty) the run directory under runs/ trained last
RUN ?=
TRAIN_ARGS := $(if $(STEPS),--steps $(STEPS)) $(if $(SEEDS),--seeds $(SEEDS)) \
              $(if $(METHODS),--methods $(METHODS)) $(if $(OUT),--out $(OUT))

.PHONY: install test test-slow lint bench train evaluate figures export paper stability wheels clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@echo ">> creating $(VENV) and installing sacla-jax with the extras $(EXTRAS) (a minute or two)"
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m pip install -q --upgrade pip
	@$(PY) -m pip install -q -e '.[$(EXTRAS)]'
	@touch $(STAMP)
	@echo ">> environment ready"

# Two workers, one test file each at a time: a file's compiled functions are module fixtures,
# so splitting a file would compile them twice. TEST_WORKERS=0 runs in this process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# One process: each of its learning tests keeps both cores busy.
test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) -m sacla_jax.bench $(BENCH_ARGS)

train: $(STAMP)
	$(PY) -m sacla_jax train --env $(ENV) $(TRAIN_ARGS) $(ARGS)

evaluate: $(STAMP)
	$(PY) -m sacla_jax evaluate $(RUN) $(ARGS)

figures: $(STAMP)
	$(PY) -m sacla_jax plot $(RUN) $(ARGS)

export: $(STAMP)
	$(PY) -m sacla_jax export $(RUN) $(ARGS)

paper: $(STAMP)
	$(PY) -m experiments.paper --env $(ENV) $(ARGS)

# The stability report over run directories evaluated with `evaluate --stability`:
# make stability RUNS="runs/a runs/b" REPORT=experiments/results/pendulum_stability.md
RUNS ?= $(RUN)
REPORT ?= stability.md
stability: $(STAMP)
	$(PY) -m experiments.stability $(RUNS) --out $(REPORT) --figures $(dir $(REPORT))figures_stability $(ARGS)

# Wheels of the dependencies for a GPU host without network access that has its own JAX
# (docs/devices.md): PYVER=3.12 by default, into .whl/.
PYVER ?= 3.12
wheels:
	bash tools/offline_wheels.sh $(PYVER) .whl

clean:
	rm -rf $(VENV) *.egg-info
