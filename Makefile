# Two entry points: `make train` (set up, then train on Pendulum on the CPU) and
# `make test` (set up, then run the test suite). Both create .venv when it is missing.
PYTHON ?= python3
VENV := .venv
OUT ?= runs/pendulum
STAMP := $(VENV)/.installed
# `make test` runs the suite in this many processes (pytest-xdist): the suite is mostly
# single-threaded XLA compiles, so two suit CI's 2-core machine. TEST_WORKERS=0: one process.
TEST_WORKERS ?= 2

.PHONY: setup train test lint

$(STAMP): pyproject.toml constraints.txt
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -q -c constraints.txt -e ".[dev,logging,plot]"
	touch $(STAMP)

setup: $(STAMP)

train: $(STAMP)
	$(VENV)/bin/ppo-jax-train --preset pendulum --out $(OUT) $(ARGS)

test: $(STAMP)
	$(VENV)/bin/python -m pytest -n $(TEST_WORKERS) $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check src envs scripts tests
