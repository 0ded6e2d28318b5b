# Every target that runs code first creates (or reuses) $(VENV) and installs the project into
# it, with the exact versions of constraints.txt (pyproject.toml declares the ranges).
PY      ?= python3.11
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export JAX_COMPILATION_CACHE_DIR := $(CURDIR)/build/jax_cache
export MPLBACKEND := Agg

.PHONY: train test test-slow bench lint clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[dev]"
	touch $(STAMP)

.PHONY: install
install: $(STAMP)

train: $(STAMP)
	$(BIN)/python -m experiments.train --demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n auto --dist loadfile

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --dist loadfile -m slow

bench: $(STAMP)
	$(BIN)/python -m experiments.bench_envs
	$(BIN)/python -m experiments.bench_matching
	$(BIN)/python -m experiments.bench_cnml
	$(BIN)/python -m experiments.bench_learners
	$(BIN)/python -m experiments.bench_trainer

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build runs *.egg-info .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
