# Quick start: `make demo` and `make test` each do their own set-up in .venv.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint clean cross-tools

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

test: $(STAMP) cross-tools
	$(VENV)/bin/ruff check icndm_mpc scenarios tests benchmarks
	$(PYTEST)

# The inner loop: everything but the tests marked slow.
test-fast: $(STAMP) cross-tools
	$(VENV)/bin/ruff check icndm_mpc scenarios tests benchmarks
	$(PYTEST) -m "not slow"

# Cross toolchains and emulators for the ARM tests (Debian packages), installed only where
# missing; without root or apt the tests that need them skip, naming the missing tool.
CROSS_PKGS := gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm qemu-user \
	gcc-aarch64-linux-gnu libc6-dev-arm64-cross
cross-tools:
	@missing=$$(for p in $(CROSS_PKGS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done | tr "\n" " "); \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then \
		echo "cross-tools: not root or no apt-get; missing $$missing (their tests skip)"; exit 0; fi; \
	echo "cross-tools: installing $$missing"; \
	export DEBIAN_FRONTEND=noninteractive; \
	apt-get update -q >/dev/null 2>&1 || echo "cross-tools: apt-get update failed"; \
	apt-get install -y -q --no-install-recommends $$missing >/dev/null 2>&1 \
		|| echo "cross-tools: apt-get install failed for $$missing (their tests skip)"

lint: $(STAMP)
	$(VENV)/bin/ruff check icndm_mpc scenarios tests benchmarks

clean:
	rm -rf $(VENV) .pytest_cache
