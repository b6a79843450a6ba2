# pushjax: every target sets up .venv (Python 3.11) from the package index on a fresh machine.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
# Compiled XLA programs persist here, so a second run (and CI's later tests) skip recompiles.
export JAX_COMPILATION_CACHE_DIR := $(CURDIR)/.jax_cache
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS := 0.5

.PHONY: install install-test demo test bench experiments clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml $(VENV)/.installed
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $@

install: $(VENV)/.installed

install-test: $(VENV)/.installed-test

demo: install
	$(BIN)/pushjax demo --out results/demo

test: install-test
	$(BIN)/python -m pytest -q tests

bench: install
	$(BIN)/python experiments/bench_sim.py --out results/bench

clean:
	rm -rf $(VENV) .jax_cache results
