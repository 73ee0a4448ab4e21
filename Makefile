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

# Two pytest workers (pytest-xdist), one per core; a test file stays on one worker, so that
# its module fixtures (trained models, compiled controllers) are built once.
PYTEST := OMP_NUM_THREADS=1 $(PY) -m pytest -n 2 --dist loadfile --durations=15

test: $(STAMP)
	$(VENV)/bin/ruff check icndm_mpc scenarios tests benchmarks
	$(PYTEST)

# The inner loop: everything but the tests marked slow.
test-fast: $(STAMP)
	$(VENV)/bin/ruff check icndm_mpc scenarios tests benchmarks
	$(PYTEST) -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check icndm_mpc scenarios tests benchmarks

clean:
	rm -rf $(VENV) .pytest_cache
