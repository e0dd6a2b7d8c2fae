# The few targets people type. Each creates .venv from nothing when needed.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# every extra of pyproject.toml (the core install needs none of them)
EXTRAS ?= test,bench,rl,ray,docs,torchrl,benchmarl
STAMP := $(VENV)/.installed-$(EXTRAS)

.PHONY: run leaderboard test lint bench docs clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[$(EXTRAS)]"
	touch $@

# Policies of the board. FAST run on the compiled simulator (the learned spaced controller
# through its exported rule file, the evolved lookup tables, stateless and two-state, as the
# rule files they are) plus "stay": `make run` evaluates them afresh. SLOW go through
# the exact Python executor: their rows come from the committed database when their policy is
# unchanged (digest), else they are evaluated. Deterministic, pure policies (the switcher, the
# spaced checkpoint) play their rounds compiled from remembered decisions, every seed of a task at
# once (seconds a task); the sampled checkpoint cannot (seconds to minutes a cell) and runs on a
# budget (tasks below), which the board states.
FAST := --policy five --policy eight --policy twentytwo --policy stay \
	--policy baselines/learned/mppo-spaced-shield-r1.rules \
	--policy baselines/learned/evolved-shield-s1.rules --policy baselines/learned/evolved-steady-s2.rules \
	--policy baselines/learned/evolved-twostate-s1.rules
SLOW := "--policy random" \
	"--policy switch" \
	"--policy baselines/learned/mppo-sync-shield-r1.zip --tasks flat-3x2 flat-10x5" \
	"--policy baselines/learned/mppo-spaced-shield-r1.zip"
#: the policies beyond FAST the report may re-run for its GIFs (a database names paths of its choosing,
#: so `bench report` loads only the built-in policies and those named)
GIF_POLICIES := --policy baselines/learned/mppo-spaced-shield-r1.zip
RUN_DB := out/leaderboard/results.sqlite
BENCH = OMP_WAIT_POLICY=passive NUMBA_NUM_THREADS=1 $(BIN)/ca-env bench

# The main job: the reference policies on the default suite (v1) into out/leaderboard/ (ignored:
# the checkout stays clean), with the leaderboard, plots and GIFs (GIFs whose policies, task and
# seed are unchanged are copied from the committed leaderboard/).
run: $(STAMP)  ## benchmark the reference policies, write out/leaderboard/ (table, HTML, plots, GIFs)
	mkdir -p out/leaderboard
	test -f $(RUN_DB) || cp leaderboard/results.sqlite $(RUN_DB)
	$(BENCH) run --db $(RUN_DB) --rerun --no-report $(FAST)
	for p in $(SLOW); do $(BENCH) run --db $(RUN_DB) --no-report $$p || exit 1; done
	$(BENCH) report --db $(RUN_DB) --out out/leaderboard $(FAST) $(GIF_POLICIES)
	$(BENCH) show --db $(RUN_DB)

# Refresh the committed leaderboard/ (and the README figures drawn from it): the explicit step.
leaderboard: $(STAMP)  ## evaluate what is missing into leaderboard/, rewrite it and the README figures
	$(BENCH) run --db leaderboard/results.sqlite --no-report $(FAST)
	for p in $(SLOW); do $(BENCH) run --db leaderboard/results.sqlite --no-report $$p || exit 1; done
	$(BENCH) report --db leaderboard/results.sqlite --out leaderboard --docs README.md baselines/README.md $(FAST) $(GIF_POLICIES)
	$(BENCH) show --db leaderboard/results.sqlite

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
