# Quick start: `make demo` and `make test` each do their own set-up in .venv.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint clean

$(PY):
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev,distributed,mpc-tools,gem]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) scenarios/pmsm_tracking.py

test: $(STAMP)
	$(VENV)/bin/ruff check icndm_mpc scenarios tests benchmarks
	OMP_NUM_THREADS=2 $(PY) -m pytest

# The inner loop: everything but the tests marked slow.
test-fast: $(STAMP)
	$(VENV)/bin/ruff check icndm_mpc scenarios tests benchmarks
	OMP_NUM_THREADS=2 $(PY) -m pytest -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check icndm_mpc scenarios tests benchmarks

clean:
	rm -rf $(VENV) .pytest_cache
