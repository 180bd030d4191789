# The two commands: `make demo` (the main job) and `make test`. Both set up first when needed.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
TRISYSTEM := $(VENV)/bin/trisystem
STAMP := $(VENV)/.installed
GEN := trisystem/v1/.generated
PROTOS := $(wildcard proto/trisystem/v1/*.proto)
PYTEST_ARGS ?=

export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup proto test test-slow demo bench lint observe compose-test models data

setup: $(STAMP) $(GEN)

$(STAMP): pyproject.toml requirements.lock scripts/setup.sh
	bash scripts/setup.sh
	touch $@

$(GEN): $(PROTOS) $(STAMP)
	$(PY) -m trisystem.protogen
	touch $@

proto: $(GEN)

test: setup
	$(PY) -m pytest -q $(PYTEST_ARGS)

test-slow: setup
	$(PY) -m pytest -q -m slow $(PYTEST_ARGS)

demo: setup
	$(TRISYSTEM) run --scenario fallen --mode tri --seed 0

bench: setup
	$(TRISYSTEM) bench --json bench/results/latest.json

compose-test: setup
	bash scripts/compose-test.sh

data: setup
	bash scripts/collect-data.sh

models: setup
	bash scripts/train-models.sh

observe: setup
	bash scripts/observe.sh

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports
	$(VENV)/bin/mypy orchestrator
