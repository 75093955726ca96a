# Two set-up commands: `make demo` and `make test`. Both create .venv (Python >= 3.11) if missing.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# two test processes (pytest-xdist, in the test extras; work stealing balances the long tests): the suite takes
# ~9-11 min on 2 cores
PYTEST_ARGS ?= -n 2 --dist worksteal

.PHONY: demo test lint bench venv clean oracle docs docs-check

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(VENV)/.installed $@

venv: $(VENV)/.installed

demo: $(VENV)/.installed
	$(BIN)/jaxspectral demo

# one BLAS thread per test process: pytest imports numpy (via the pyproject warning filter) before conftest.py
# could set it, and two xdist workers with two OpenBLAS threads each oversubscribe a 2-core machine
test: $(VENV)/.installed-test
	$(BIN)/python -m ruff check jaxspectral tests benchmarks
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest $(PYTEST_ARGS)

# torch-based oracles (largesteps, geomfum): the oracle extra (torch 2.13.0, several hundred MB) and the tests marked oracle
$(VENV)/.installed-oracle: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e ".[test,oracle]"
	touch $(VENV)/.installed $(VENV)/.installed-test $@

oracle: $(VENV)/.installed-oracle
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -p no:xdist -m oracle tests

lint: $(VENV)/.installed-test
	$(BIN)/python -m ruff check jaxspectral tests benchmarks

bench: $(VENV)/.installed-test
	$(BIN)/python benchmarks/bench_operators.py

# the documentation site, strict (any warning fails), notebooks executed in quick mode (JAXSPECTRAL_NB_QUICK=0 for
# the full settings), into site/; docs-check loads it in headless Chromium (tests/test_docs.py, also part of
# `make test`, which builds the site itself) and saves screenshots into site/_screenshots/
docs: $(VENV)/.installed-test
	NO_MKDOCS_2_WARNING=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python -m mkdocs build --strict --site-dir site

docs-check: docs
	JAXSPECTRAL_DOCS_SITE=$(CURDIR)/site $(BIN)/python -m pytest -p no:xdist tests/test_docs.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis site
