# Every target bootstraps .venv from pyproject.toml on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint bench clean

# uv installs the dependencies, the versions pip would (docs/benchmarks.md "Test suite": 6.4 s
# of CPU where pip took 60 s). It writes no bytecode: the tests compile what they import.
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet uv
	$(BIN)/uv pip install --quiet --python $(BIN)/python -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/pac demo --out out/demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

# Tests compile and cache their modules (pytest's rewritten test modules included) even where
# the environment asks Python not to write bytecode: each pytest worker and each process of a
# system test would compile them again (__pycache__ is ignored by git).
unexport PYTHONDONTWRITEBYTECODE

# The unit and contract tests on both cores, a file per worker (the fuzzer counts its cases
# per module). Then the system tests (real processes, each test on free loopback ports of its
# own): those that wall time does not judge (lockstep loops, supervisors, refusals) on
# SYSTEM_WORKERS xdist workers, a file per worker so that a module's shared loop runs once;
# then those marked `serial` (real time, a restart's rejoin, late messages counted: with both
# cores busy they failed, docs/benchmarks.md "Test suite") one at a time; then the tests in
# network namespaces, one at a time (their namespace names and addresses are fixed).
SYSTEM_WORKERS ?= 2
test: lint
	$(BIN)/python -m pytest -q -n 2 --dist loadfile tests/unit tests/contract
	$(BIN)/python -m pytest -q -n $(SYSTEM_WORKERS) --dist loadfile -m "not netns and not serial" --durations=15 tests/system
	$(BIN)/python -m pytest -q -m "serial and not netns" --durations=15 tests/system
	$(BIN)/python -m pytest -q -m netns tests/system

# Unit and contract tests without the slow ones, on both cores (pytest-xdist): under 40 s,
# for the edit-test loop. `make test` runs them all.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "not slow" tests/unit tests/contract

bench: $(STAMP)
	$(BIN)/python bench/bench_engine.py

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
