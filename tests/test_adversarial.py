"""Policies built only to game a score, scored by suite v2's law as the board scores them.

Each fixture in ``tests/data/adversarial/`` exploits one hole of the v1 score (its header says
which): flying after an obstacle, flattening and stretching (the centroid moves, the rear does
not), splitting in a minority of runs (an interquartile mean never sees it), toggling states
without moving (a livelock the kernels counted as activity). On suite v2's flat tasks, where the
5-rule set does what it was made for, each must score below it; a run that fails (split or
airborne) must score below ``stay`` whatever it gained. Three seeds a task keep this quick; the
closing numbers on every task and seed are the board's (``make leaderboard``).
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from ca_env.bench import scoring
from ca_env.bench.protocol import evaluate, resolve_policy
from ca_env.bench.suite import get_suite
from ca_env.core.world import parse_shape

HERE = Path(__file__).parent / "data" / "adversarial"
ADVERSARIES = ["flyer", "flattener", "stretcher", "splitter", "toggler"]
SEEDS = (0, 1, 2)
SUITE = get_suite("v2")
FLAT = [t for t in SUITE.tasks if t.family == "flat"]


@cache
def runs(spec: str, task_name: str) -> tuple[dict, ...]:
    task = SUITE.task(task_name)
    policy = resolve_policy(spec)
    return tuple(evaluate(policy, task, s).metrics.as_dict() for s in SEEDS)


def flat_score(spec: str) -> float:
    return float(np.mean([scoring.run_score(r, t) for t in FLAT for r in runs(spec, t.name)]))


@pytest.mark.parametrize("name", [a for a in ADVERSARIES if a != "flyer"])
def test_each_adversary_scores_below_five_on_flat_ground(name: str) -> None:
    """(The flyer is the 5-rule set on flat ground, move for move: it games obstacles only.)"""
    assert flat_score(str(HERE / f"{name}.rules")) < flat_score("five")


@pytest.mark.parametrize("name", ["flattener", "stretcher"])
def test_moving_the_centroid_without_the_rear_earns_nothing(name: str) -> None:
    """On the biggest flat robot the front runs ahead (the centroid moves), the rear stays."""
    big = max(FLAT, key=lambda t: parse_shape(t.shape).modules)
    five = runs("five", big.name)
    for r in runs(str(HERE / f"{name}.rules"), big.name):
        assert r["westmost_displacement"] <= max(f["westmost_displacement"] for f in five)
        assert scoring.run_score(r, big) <= max(scoring.run_score(f, big) for f in five)


def test_the_flyer_fails_every_run_in_which_it_leaves_the_ground() -> None:
    flyer = str(HERE / "flyer.rules")
    flown = 0
    for name in ("bumps-8x4-h3-w3", "rough-6x4-h3", "bumps-h2"):
        task = SUITE.task(name)
        for r in runs(flyer, name):
            if r["airborne_rounds"] > 0:
                flown += 1
                assert scoring.run_score(r, task) == scoring.FAIL_SCORE < 0.0  # stay scores 0
    assert flown == 9, "the flyer should leave the ground on every seed of these fields"


def test_the_splitter_fails_a_minority_of_runs_and_each_scores_below_stay() -> None:
    splitter = str(HERE / "splitter.rules")
    rows = [(t, r) for t in FLAT for r in runs(splitter, t.name)]
    failed = [(t, r) for t, r in rows if scoring.failed(r)]
    assert 0 < len(failed) < len(rows) / 2
    assert all(scoring.run_score(r, t) < 0.0 for t, r in failed)


def test_the_toggler_is_a_livelock_that_earns_nothing() -> None:
    toggler = str(HERE / "toggler.rules")
    for t in FLAT:
        for r in runs(toggler, t.name):
            assert r["livelock_round"] is not None and r["deadlock_round"] is None
            assert scoring.run_score(r, t) == 0.0
