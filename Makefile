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

# First the unit and contract tests and the system tests marked `serial` (real time, a
# restart's rejoin, late messages counted: beside another loop they failed, docs/benchmarks.md
# "Test suite") in one run on both cores: the `serial` ones form one xdist group (tests/
# conftest.py) that one worker runs one at a time while the other worker runs the unit and
# contract tests, a file at a time (the fuzzer counts its cases per module). Then the other
# system tests (real processes, each test on free loopback ports of its own: lockstep loops,
# supervisors, refusals, judged by no wall time) on SYSTEM_WORKERS xdist workers, a file per
# worker so that a module's shared loop runs once; then the tests in network namespaces.
SYSTEM_WORKERS ?= 2
test: lint
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup --no-loadscope-reorder -m "not netns and (serial or not system)" --durations=15 tests/unit tests/contract tests/system
	$(BIN)/python -m pytest -q -n $(SYSTEM_WORKERS) --dist loadfile -m "not netns and not serial" --durations=15 tests/system
	$(BIN)/python -m pytest -q -m netns tests/system

# Unit and contract tests without the slow ones, on both cores (pytest-xdist): under 40 s,
# for the edit-test loop. `make test` runs them all.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "not slow" tests/unit tests/contract

bench: $(STAMP)
	$(BIN)/python bench/bench_engine.py

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
