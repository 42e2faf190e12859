# The two commands of the README: `make reproduce` (the main job) and `make test`.
# Each sets up the virtual environment on first use; ARGS=... passes options to llpl reproduce.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# extra pip options, e.g. where no CPU wheel of torch is at hand (PyPI's default Linux torch is the CUDA
# build): PIP_ARGS='--extra-index-url https://download.pytorch.org/whl/cpu'
PIP_ARGS ?=

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(PIP_ARGS) -c constraints.txt -e '.[dev]'
	touch $(STAMP)

.PHONY: setup reproduce test lint bench check
setup: $(STAMP)

reproduce: $(STAMP)
	$(BIN)/llpl reproduce --out results $(ARGS)

test: $(STAMP)
	$(BIN)/ruff check src tests
	$(BIN)/ruff format --check src tests
	$(BIN)/python -m pytest -q -n 2

bench: $(STAMP)
	$(BIN)/llpl bench --json results/bench.json

check: $(STAMP)
	$(BIN)/llpl check
