VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: install test test-unit demo bench lint web

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/install.sh
	bash scripts/install.sh

# one BLAS/OpenMP thread per process: the tests run several processes (API, Celery workers)
# on two cores, and PyTorch with two threads per process under contention runs ~10x slower
# the outage tests (they stop and restart the shared PostgreSQL, Redis and S3 server) run in a
# process of their own, after everything else, so no state of earlier tests leaks into them
test: install
	bash scripts/services.sh
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -ra --durations=30 -m "not outage"
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -ra --durations=30 -m outage

test-unit: install
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -ra tests/unit

demo: install
	$(VENV)/bin/pirqa demo --out-dir demo-out

bench: install
	bash scripts/services.sh
	$(PY) bench/run_all.py --out BENCHMARKS.md

lint: install
	$(VENV)/bin/ruff check shared services tests bench
	$(VENV)/bin/mypy

# rebuild the web app (services/api/web/static/, committed) from web/ with npm; only needed
# after changing web/src or web/package.json
web:
	cd web && npm ci && npm run build
