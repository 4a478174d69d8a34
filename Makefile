# lidpm — `make demo` (main job on the embedded synthetic world), `make test` (quick), `make test-all` (CI).
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.lidpm-installed
# torch's OpenMP threads spin while waiting; on a busy 2-core machine that slows every step many times over.
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: demo test test-all setup lint bench clean

$(STAMP): pyproject.toml
	@bash scripts/ensure_system_deps.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -e ".[dev]" "$(TORCH_SPEC)"
	@touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/lidpm-data demo --out demo_out

# pytest-xdist processes of the test commands (2: one per core of a 2-core machine); worksteal evens out the
# long tests. TEST_WORKERS=0 runs the suite in this process.
TEST_WORKERS ?= 2
PYTEST := $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist worksteal

# the quick suite (under 3 minutes on 2 cores): everything but the tests marked slow (end-to-end runs, fault
# injection)
test: $(STAMP)
	$(BIN)/ruff check .
	$(PYTEST) -m "not slow"

# every test (what CI runs)
test-all: $(STAMP)
	$(BIN)/ruff check .
	$(PYTEST) --durations=25

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_synth.py

clean:
	rm -rf $(VENV) demo_out .pytest_cache
