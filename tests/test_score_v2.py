"""The v2 law: failed runs count, whole-robot progress, no trimming (properties on synthetic runs)."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ca_env.bench import scoring
from ca_env.bench.report import build_board
from ca_env.bench.suite import Suite, get_suite, make_task

SUITE = Suite(
    "v2-synthetic",
    (
        dataclasses.replace(
            make_task("flat-a", "ca_env/Locomotion-v0", "6x3", "flat", 100, None, "", seeds=tuple(range(6))),
            family="flat",
            split="test",
        ),
        dataclasses.replace(
            make_task(
                "bump-b",
                "ca_env/Obstacles-v0",
                "6x3",
                "bumps:x=8,h=2,w=1,gap=4,n=1",
                100,
                9,
                "",
                seeds=tuple(range(6)),
            ),
            family="obstacles",
            split="test",
        ),
        dataclasses.replace(
            make_task("flat-c", "ca_env/Locomotion-v0", "4x3", "flat", 100, None, "", seeds=tuple(range(6))),
            family="flat",
            split="train",
        ),
    ),
)


def _row(policy: str, task, seed: int, westmost: float, failed: bool, pass_round: int | None = None) -> dict:
    return {
        "policy": policy,
        "policy_digest": "0" * 16,
        "suite": SUITE.version,
        "suite_hash": SUITE.hash,
        "task": task.name,
        "seed": seed,
        "rounds": task.rounds,
        "modules": 18,
        "velocity": westmost / task.rounds,
        "displacement": westmost,
        "passed": int(pass_round is not None),
        "pass_round": pass_round,
        "connected_share": 1.0,
        "splits": int(failed and seed % 2 == 0),
        "first_split_round": 5 if failed and seed % 2 == 0 else None,
        "components_final": 1,
        "largest_final": 1.0,
        "deadlock_round": None,
        "moves": 10,
        "evaluator": "simulator",
        "git_commit": "x",
        "hardware": "x",
        "date": "2026-12-18T00:00:00+00:00",
        "wall_s": 0.1,
        "airborne_rounds": 3 if failed and seed % 2 == 1 else 0,
        "first_airborne_round": 4 if failed and seed % 2 == 1 else None,
        "livelock_round": None,
        "final_min_y": 0,
        "final_width": 6,
        "final_height": 3,
        "compactness": 1.0,
        "westmost_displacement": westmost,
        "mean_height": 3.0,
        "shape_round": None,
    }


gains = st.lists(st.floats(-50, 400, allow_nan=False), min_size=18, max_size=18)


@settings(max_examples=60, deadline=None)
@given(gains=gains, fail=st.lists(st.booleans(), min_size=18, max_size=18).filter(any))
def test_a_policy_that_fails_in_some_runs_ranks_below_the_same_runs_without_failures(gains, fail) -> None:
    rows = []
    cells = [(task, seed) for task in SUITE.tasks for seed in task.seeds]
    for k, (t, seed) in enumerate(cells):
        gain = gains[k] / 100 * t.rounds * t.v_ref  # a displacement worth gains[k] points
        pr = 50 if t.pass_x is not None else None
        test_run = t.split == "test"
        rows.append(_row("clean", t, seed, gain, False, pr))
        rows.append(_row("failing", t, seed, gain, fail[k] and test_run, pr))
    if not any(
        fail[k] for k, (t, _) in enumerate((t, s) for t in SUITE.tasks for s in t.seeds) if t.split == "test"
    ):
        return  # every failure fell on the train split: nothing to compare on the headline
    board = build_board(SUITE, rows)
    names = [p.policy for p in board.policies]
    assert names.index("clean") < names.index("failing")
    clean, failing = board.policies[names.index("clean")], board.policies[names.index("failing")]
    assert failing.score < clean.score
    assert failing.failure_rate > 0 and clean.failure_rate == 0


def test_a_failed_run_scores_below_stay_whatever_it_gained() -> None:
    for t in get_suite("v2").tasks:
        for gain in (0.0, 10.0, 1e6):
            row = _row("x", t, 0, gain, True, 1 if t.pass_x is not None else None)
            assert scoring.run_score(row, t) < 0.0  # stay scores 0 on every task
            assert scoring.run_score(row, t) == scoring.FAIL_SCORE


def test_stretching_and_flattening_earn_nothing_beyond_moving_every_module() -> None:
    t = get_suite("v2").task("flat-8x4")  # H = 4: the caterpillar's speed is 1/13
    walker = _row("w", t, 0, t.rounds / 13, False)  # the whole robot at the caterpillar's speed
    walker["mean_height"] = 4.0
    assert scoring.run_score(walker, t) == pytest.approx(100.0)
    # a stretcher: the front runs far ahead, the westmost module stays: nothing earned
    stretcher = {**walker, "westmost_displacement": 0.0, "displacement": 500.0, "velocity": 0.5}
    assert scoring.run_score(stretcher, t) == 0.0
    # a flattener: twice as fast as the 4-high caterpillar, but 2 high over the run, so it is
    # measured against the 2-high caterpillar (1/7): not paid for the flattening
    flat = {**walker, "westmost_displacement": t.rounds / 7, "mean_height": 2.0}
    assert scoring.run_score(flat, t) == pytest.approx(100.0)


def test_no_cap_separates_two_fast_policies() -> None:
    t = get_suite("v2").task("flat-8x4")
    a = _row("a", t, 0, 3 * t.rounds / 13, False)
    b = _row("b", t, 0, 4 * t.rounds / 13, False)
    a["mean_height"] = b["mean_height"] = 4.0
    assert scoring.run_score(b, t) > scoring.run_score(a, t) > 200.0


def test_shape_tasks_pay_only_a_robot_back_in_shape() -> None:
    t = get_suite("v2").task("shape-10x5-bump4")
    row = _row("s", t, 0, 300.0, False, pass_round=500)
    row["mean_height"] = 5.0
    row["shape_round"] = None
    assert scoring.run_score(row, t) == 0.0
    row["shape_round"] = 500 + scoring.SHAPE_ROUNDS + 1
    assert scoring.run_score(row, t) == 0.0
    row["shape_round"] = 700
    assert scoring.run_score(row, t) > 100.0
