VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: install test test-unit demo bench lint web

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/install.sh
	bash scripts/install.sh

# one BLAS/OpenMP thread per process: the tests run several processes (API, Celery workers)
# on two cores, and PyTorch with two threads per process under contention runs ~10x slower
# the unit tests (no server, no shared service) run beside the integration tests, in a
# pytest of their own whose report is printed when both have ended: the integration tests
# spend much of their time waiting on the processes they start (a worker's start-up, the
# reconciler's 4 s, polls); the unit suite and 14 integration modules ran green side by side
# here at load 5-6 (UNIT= and INTEGRATION= narrow them)
# the outage tests (they stop and restart the shared PostgreSQL, Redis and S3 server) run in a
# process of their own, after everything else, so no state of earlier tests leaks into them
UNIT ?= tests/unit
INTEGRATION ?= tests/integration
test: install
	bash scripts/services.sh
	@mkdir -p out; OMP_NUM_THREADS=1 $(PY) -m pytest -q -ra --durations=30 -p no:cacheprovider \
	  -m "not outage" $(UNIT) > out/unit-tests.log 2>&1 & unit=$$!; \
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -ra --durations=30 -m "not outage" $(INTEGRATION); \
	integration=$$?; wait $$unit; unit_status=$$?; \
	echo "---- $(UNIT), run beside $(INTEGRATION) (out/unit-tests.log) ----"; \
	cat out/unit-tests.log; \
	echo "$(INTEGRATION): exit $$integration; $(UNIT): exit $$unit_status"; \
	test $$integration -eq 0 && test $$unit_status -eq 0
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
