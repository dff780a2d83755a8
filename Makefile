# The two commands of README.md:   make demo   |   make test
# `make setup` is idempotent: on a ready machine it only compares a stamp (seconds).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.egomono4d-installed
TORCH  ?= torch==2.13.0

.PHONY: setup demo test test-fast lint bench gpu-check clean

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check --upgrade pip
	$(PY) -m pip install -q --disable-pip-version-check "$(TORCH)"
	$(PY) -m pip install -q --disable-pip-version-check -e ".[dev,metrics,test]" "$(TORCH)"
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(VENV)/bin/egomono4d demo

# two xdist workers, one module per worker at a time (`--dist loadfile`: module fixtures made once), one torch /
# BLAS thread each (two 2-thread processes on 2 cores oversubscribe: small-op torch work cost 4-9x the CPU);
# the longest modules are collected first (tests/conftest.py LONGEST_MODULES)
test: setup
	$(VENV)/bin/ruff check .
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -n 2 --dist loadfile

# the inner loop (<= 3 min on 2 cores): pure units, no Ray (ray.init fails under EGOMONO4D_TEST_FAST=1),
# nothing marked slow, no full-network reference run (`parity`: the ViT-S/14 loss step alone is ~70 s);
# CI and `make test` still run everything
FAST_TESTS := tests/egomono4d tests/jobs tests/test_skip_guard.py tests/service/test_scheduler.py \
              tests/service/test_train_units.py
test-fast: setup
	EGOMONO4D_TEST_FAST=1 $(PY) -m pytest -q -m "not slow and not ray and not parity" $(FAST_TESTS)

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(VENV)/bin/egomono4d bench --help

# one CUDA GPU, <= 8 minutes: CUDA tests, GPU parity, bench model, GMFlow, a GPU job, 20 training steps
# (docs/model.md, GPU check); skips cleanly without CUDA
gpu-check: setup
	$(PY) -m service.bench.gpu_check --json gpu-check.json

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
