# Two commands on a fresh machine: `make demo` (set up, then run the end-to-end demo) and
# `make test` (set up, then lint and run the test suite). Both create .venv on first use.
PYTHON ?= $(shell command -v python3.12 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl

.PHONY: setup demo test bench clean

setup: $(VENV)/.installed

# plugins/lerobot_env_hmer: the distribution by whose name LeRobot's scripts find --env.type=hmer.
$(VENV)/.installed: pyproject.toml plugins/lerobot_env_hmer/pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 12), f"Python >= 3.12 required, found {sys.version.split()[0]}: make PYTHON=/path/to/python3.12"'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev,ray,sb3]' -e plugins/lerobot_env_hmer
	touch $@

demo: setup
	$(BIN)/hmer-demo

test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n 2 -q

bench: setup
	$(BIN)/python benchmarks/env_throughput.py
	$(BIN)/python benchmarks/vector_scaling.py

clean:
	rm -rf $(VENV)
