# The README's two commands: `make demo` (the simulated stack end to end) and `make test`.
VENV ?= .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup demo test test-fast bench up clean

setup:
	@bash scripts/setup_env.sh

demo: setup
	$(BIN)/egosteer demo

up: setup
	$(BIN)/egosteer up

test: setup
	$(BIN)/python -m pytest -q --durations=25

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow"

bench: setup
	$(BIN)/python benchmarks/bus.py

clean:
	rm -rf $(VENV) .pytest_cache runs
