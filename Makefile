# pushjax: every target sets up .venv (Python 3.11) from the package index on a fresh machine.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
# Compiled XLA programs persist here, so a second run (and CI's later tests) skip recompiles.
export JAX_COMPILATION_CACHE_DIR := $(CURDIR)/.jax_cache
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS := 0.5

.PHONY: install install-test demo lint format test bench experiments rehearsal assets clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e .
	touch $@

# vesc: pyserial, which the serial VESC adapter's tests drive over a pseudo-terminal; mocap: the
# motioncapture package, whose mock system the motioncapture pose source's test reads.
$(VENV)/.installed-test: pyproject.toml $(VENV)/.installed
	$(BIN)/python -m pip install -q -e '.[test,vesc,mocap]'
	touch $@

install: $(VENV)/.installed

install-test: $(VENV)/.installed-test

demo: install
	$(BIN)/pushjax demo --out results/demo

# ruff (configured in pyproject.toml): lint and formatting are checked before the tests run.
lint: install-test
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install-test
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# --durations=25: CI's log names the slowest tests (the suite must stay under 20 minutes on 2 CPU cores).
test: lint
	$(BIN)/python -m pytest -q --durations=25 tests

bench: install
	$(BIN)/python -m experiments.bench_sim --out results/bench

# A hardware-in-the-loop rehearsal (needs ROS 1, as tests/test_hardware_ros.py does): roscore, the
# simulator with a simulated VESC and a NatNet stream, the car with the ros adapter, the control loop
# with mpc_stable on a planned 2 m push; about a minute on a 2-core CPU. CONFIG=FILE picks another
# (hardware/examples/rehearsal_short.json: the tests' 1 m push).
rehearsal: install
	$(BIN)/python -m hardware.rehearsal --out results/rehearsal $(if $(CONFIG),--config $(CONFIG),)

# The shipped LSTM checkpoint: the default 536-trajectory dataset and 2000 training steps, seed 0.
# About 3 minutes on one H100 (data 50 s, training 90 s); hours on a 2-core CPU.
assets: install
	$(BIN)/pushjax generate --trajectories 536 --seed 0 --out results/assets/data --set data.shard_size=536 --quiet
	$(BIN)/pushjax train lstm --data results/assets/data --out results/assets/lstm --steps 2000 --fresh --quiet
	rm -rf pushjax/assets/lstm_small && mkdir -p pushjax/assets/lstm_small
	cp -r results/assets/lstm/model.json results/assets/lstm/params results/assets/lstm/train_log.json pushjax/assets/lstm_small/

# The thesis' experiments, the robustness grid and the recovery demo: every controller on a GPU;
# SMALL=1 runs the variants that finish on a 2-core CPU.
experiments: install
	$(BIN)/python -m experiments.thesis --out results/thesis $(if $(SMALL),--small,) $(if $(MODELS),--models $(MODELS),)
	$(BIN)/python -m experiments.robustness --out results/robustness $(if $(SMALL),--small,)
	$(BIN)/python -m experiments.recovery_demo --out results/recovery

clean:
	rm -rf $(VENV) .jax_cache results
