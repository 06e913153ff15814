# User entry points. Every target bootstraps .venv on a fresh machine (python3 -m venv + pip).
PY     ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cksum pyproject.toml | cut -d' ' -f1)
ARGS   ?=

.PHONY: setup test test-fast lint bench-sim

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[dev]"
	rm -f $(VENV)/.installed-* && touch $(STAMP)

setup: $(STAMP)

# The whole CPU-backend suite (what CI runs).
test: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest tests

# Skip the longer physical-behaviour tests.
test-fast: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest tests -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check src tests experiments

# Env-steps/s of the simulator, Warp and the pure-JAX twin side by side; JSON to experiments/results/.
bench-sim: $(STAMP)
	$(BIN)/python experiments/bench_sim.py $(ARGS)
