# The few targets people type. Each creates .venv from nothing when needed.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
EXTRAS ?= test,plots,rl,ray,docs
STAMP := $(VENV)/.installed-$(EXTRAS)

.PHONY: run test lint bench docs clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[$(EXTRAS)]"
	touch $@

# The main job: evaluate the reference policies afresh on suite v0 (--rerun replaces their rows;
# rows of other policies in the database, e.g. learned checkpoints, are kept and ranked too).
run: $(STAMP)  ## benchmark the reference policies, write the leaderboard and pictures
	$(BIN)/ca-env bench run --suite v0 --rerun
	$(BIN)/ca-env bench show --suite v0

# Two pytest workers on two cores: each runs numba single-threaded, and OpenMP threads sleep
# rather than spin while they wait (spinning teams on shared cores lose most of their time).
test: $(STAMP)  ## the test suite (lint and type check first: they are cheap)
	$(BIN)/ruff check .
	$(BIN)/mypy
	OMP_WAIT_POLICY=passive NUMBA_NUM_THREADS=1 $(BIN)/python -m pytest -q -n 2

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(STAMP)  ## speed figures of the simulator core
	OMP_WAIT_POLICY=passive $(BIN)/python benchmarks/bench_core.py
	OMP_WAIT_POLICY=passive $(BIN)/python benchmarks/bench_env.py

# The documentation site, built from the code (env pages, GIFs, the leaderboard, API pages) into
# site/ (ignored); --strict turns every warning (a broken link, a missing reference) into a failure.
docs: $(STAMP)  ## build the documentation site into site/
	OMP_WAIT_POLICY=passive NUMBA_NUM_THREADS=1 NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info site site-shots
