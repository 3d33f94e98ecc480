# sacla-jax: every target that needs Python depends on the venv, so `make test` works on a
# fresh clone. The venv is rebuilt only when pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
ENV ?= pendulum
STEPS ?=
SEEDS ?=
METHODS ?=
OUT ?=
# evaluate/figures default to the run directory that `make paper ENV=...` writes
RUN ?= runs/paper-$(ENV)
TRAIN_ARGS := $(if $(STEPS),--steps $(STEPS)) $(if $(SEEDS),--seeds $(SEEDS)) \
              $(if $(METHODS),--methods $(METHODS)) $(if $(OUT),--out $(OUT))

.PHONY: install test test-slow lint bench train evaluate figures paper part part-stop clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@echo ">> creating $(VENV) and installing sacla-jax with its test extra (about a minute)"
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m pip install -q --upgrade pip
	@$(PY) -m pip install -q -e '.[test,tensorboard]'
	@touch $(STAMP)
	@echo ">> environment ready"

# Two workers, one test file each at a time: a file's compiled functions are module fixtures,
# so splitting a file would compile them twice. 1.5x on 2 cores (5:18 -> 3:31, session 21).
# TEST_WORKERS=0 runs in this process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# One process: its two learning tests keep both cores busy, and two workers took 24:18
# against 24:10 (session 21).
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

paper: $(STAMP)
	$(PY) -m experiments.paper --env $(ENV) $(ARGS)

# The grid a part at a time (experiments/parts.py): `make part ENV=fetch_reach` starts,
# detached, the chain that trains (or resumes), evaluates and archives each part left, one
# after another; `make part-stop` stops it: the trainer checkpoints, nothing more starts.
part: $(STAMP)
	$(PY) -m experiments.parts next --start --chain --env $(ENV)

part-stop: $(STAMP)
	$(PY) -m experiments.parts stop --env $(ENV)

clean:
	rm -rf $(VENV) *.egg-info
