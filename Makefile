VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: install test test-unit demo bench lint

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/install.sh
	bash scripts/install.sh

# one BLAS/OpenMP thread per process: the tests run several processes (API, Celery workers)
# on two cores, and PyTorch with two threads per process under contention runs ~10x slower
test: install
	bash scripts/services.sh
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -ra

test-unit: install
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -ra tests/unit

demo: install
	$(VENV)/bin/pirqa demo --out-dir demo-out

bench: install
	bash scripts/services.sh
	$(PY) bench/run_all.py --out BENCHMARKS.md

lint: install
	$(VENV)/bin/ruff check shared services tests bench
