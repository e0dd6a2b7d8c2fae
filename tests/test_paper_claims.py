"""The paper's claims, as restated in shared/design/rules.md, over many seeds.

"What the simulation of these tables showed": the 5-rule set moves every rectangle at least 3
wide and 2 high east with no split, no deadlock and no westward move; velocities 3x2 -> 0.200,
10x5 -> 0.0626, wide arrays ~ 1/(3h+1); fully asynchronous scheduling splits the robot; width 2
splits; height 1 never uses R1 or R5; the 8-rule set crosses obstacles up to h-1 high without a
split and deadlocks, still connected, at height h; on flat ground it moves like the 5-rule set.

Where the simulator goes beyond or against that text, a test below documents what it does
(``test_rulesmd_eight_rule_pits_split_narrow_robots``, ``test_eight_rule_crosses_pits_deeper_than_h``).
``eight`` (rules/eight.rules) has rules.md's reconstruction's rules (``eight_rulesmd`` is the same
set under its record name): it complies with the terrain and splits robots 3-5 wide over some
pits; tests/test_eight.py checks each of its claims on courses no search used.
"""

from __future__ import annotations

import numpy as np
import pytest

from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules


def run(
    rules: str, shape: str, terrain: str = "flat", batch: int = 16, rounds: int = 1000, **kw
) -> Simulator:
    sim = Simulator(
        load_rules(rules), shape=shape, terrain=terrain, batch=batch, seed=kw.pop("seed", 0), **kw
    )
    sim.run(rounds)
    return sim


def assert_clean_eastward_walk(sim: Simulator) -> None:
    for b, s in enumerate(sim.summaries()):
        assert s.disconnected_round is None, f"world {b} split at round {s.disconnected_round}"
        assert s.deadlock_round is None, f"world {b} deadlocked at round {s.deadlock_round}"
        assert s.westward_moves == 0, f"world {b} made {s.westward_moves} westward moves"
        assert s.components == 1 and s.connected_rounds == s.rounds
        assert s.velocity > 0


# -- the 5-rule set on flat ground -------------------------------------------------------------------

RECTANGLES = [f"{w}x{h}" for w in range(3, 13) for h in range(2, 7)]


@pytest.mark.parametrize("shape", RECTANGLES)
def test_five_rule_set_walks_every_rectangle(shape: str) -> None:
    assert_clean_eastward_walk(run("five", shape, batch=16, rounds=600, seed=1))


@pytest.mark.parametrize("shape", ["20x10", "30x4", "16x8", "40x3"])
def test_five_rule_set_walks_large_rectangles(shape: str) -> None:
    assert_clean_eastward_walk(run("five", shape, batch=8, rounds=1500, seed=2))


@pytest.mark.slow
@pytest.mark.parametrize("height", range(2, 7))
def test_five_rule_set_100_seeds_2000_rounds(height: int) -> None:
    """rules.md's own protocol: every size 3..12 wide, 100 seeds x 2000 rounds."""
    for width in range(3, 13):
        assert_clean_eastward_walk(run("five", f"{width}x{height}", batch=100, rounds=2000, seed=7))


@pytest.mark.parametrize(
    ("shape", "expected", "tolerance"), [("3x2", 0.200, 0.002), ("10x5", 0.0626, 0.0003)]
)
def test_five_rule_velocities(shape: str, expected: float, tolerance: float) -> None:
    sim = run("five", shape, batch=32, rounds=2000, seed=3)
    velocities = np.array([s.velocity for s in sim.summaries()])
    assert abs(velocities.mean() - expected) < tolerance, velocities.mean()


@pytest.mark.parametrize(("width", "height"), [(30, 3), (30, 4), (40, 6), (30, 8)])
def test_wide_arrays_move_at_one_over_3h_plus_1(width: int, height: int) -> None:
    sim = run("five", f"{width}x{height}", batch=8, rounds=1500, seed=4)
    velocity = np.mean([s.velocity for s in sim.summaries()])
    assert velocity == pytest.approx(1 / (3 * height + 1), rel=0.03)


def test_async_splits_most_runs_within_tens_of_rounds() -> None:
    sim = run("five", "10x5", batch=100, rounds=300, scheduler="async")
    rounds = [s.disconnected_round for s in sim.summaries()]
    split = [r for r in rounds if r is not None]
    assert len(split) >= 90, f"only {len(split)} of 100 async runs split"
    assert np.median(split) < 100


@pytest.mark.parametrize("height", [2, 3, 4, 6])
def test_width_two_splits(height: int) -> None:
    sim = run("five", f"2x{height}", batch=32, rounds=300)
    assert all(s.disconnected_round is not None for s in sim.summaries())


def test_width_two_height_one_does_not_split() -> None:
    """Documents the edge case: a 2x1 robot never splits (nothing to climb), it just sits still."""
    sim = run("five", "2x1", batch=16, rounds=300)
    assert all(s.disconnected_round is None for s in sim.summaries())


@pytest.mark.parametrize("width", [3, 5, 10, 20])
def test_height_one_never_uses_r1_or_r5(width: int) -> None:
    sim = run("five", f"{width}x1", batch=8, rounds=500)
    for s in sim.summaries():
        assert s.moves_per_rule["R1"] == 0 and s.moves_per_rule["R5"] == 0
        assert s.moves_per_rule["R3"] > 0 and s.velocity > 0


# -- the 8-rule set -----------------------------------------------------------------------------------


def obstacle_specs(width: int, h: int) -> list[str]:
    x = width + 2
    return [
        f"step:x={x},h={h}",
        f"wall:x={x},h={h},w=1",
        f"wall:x={x},h={h},w=3",
        f"bumps:x={x},h={h},w=1,gap=2,n=3",
        f"bumps:x={x},h={h},w=2,gap=6,n=2",
        f"stairs:x={x},h=1,w=2,n={h}",
        f"stairs:x={x},h={h},w=4,n=1",
        *[f"random:h={h},seed={s},x={x},length=20" for s in range(3)],
    ]


EIGHT_SIZES = [(3, 2), (4, 3), (6, 3), (8, 4), (10, 5)]


@pytest.mark.parametrize(("width", "height"), EIGHT_SIZES)
def test_eight_rule_set_crosses_obstacles_up_to_h_minus_1(width: int, height: int) -> None:
    for spec in obstacle_specs(width, height - 1):
        sim = run("eight", f"{width}x{height}", spec, batch=8, rounds=400 + 100 * width)
        for b, s in enumerate(sim.summaries()):
            assert s.disconnected_round is None, f"{spec} world {b}: split at {s.disconnected_round}"
            assert s.deadlock_round is None, f"{spec} world {b}: deadlock at {s.deadlock_round}"
        past = sim.world.pos[:, :, 0].min(axis=1)
        assert (past > width + 2 + 25).all(), f"{spec}: did not get across ({past})"


@pytest.mark.parametrize(("width", "height"), EIGHT_SIZES)
def test_eight_rule_set_stops_connected_at_height_h(width: int, height: int) -> None:
    for spec in obstacle_specs(width, height):
        sim = run("eight", f"{width}x{height}", spec, batch=8, rounds=400 + 100 * width)
        for b, s in enumerate(sim.summaries()):
            assert s.deadlock_round is not None, f"{spec} world {b}: no deadlock"
            assert s.disconnected_round is None and s.components == 1, f"{spec} world {b} split"
        stuck = sim.world.pos[:, :, 0].max(axis=1)
        assert (stuck < width + 2 + 25).all(), f"{spec}: got across a wall as high as the robot"


@pytest.mark.parametrize(
    ("width", "height", "pit_width"),
    [(w, h, pw) for w, h in [(5, 2), (6, 3), (8, 4), (10, 5), (12, 6)] for pw in (1, 2, 4)]
    + [(3, 2, 1), (4, 3, 1), (3, 4, 1)],
)
def test_eight_rule_set_crosses_pits(width: int, height: int, pit_width: int) -> None:
    """Pits of every depth up to h-1; wide pits only for robots at least 5 wide (see below)."""
    for depth in range(1, height):
        spec = f"pits:x={width + 3},d={depth},w={pit_width},gap=5,n=2"
        sim = run("eight", f"{width}x{height}", spec, batch=8, rounds=300 + 100 * width)
        assert_no_split_and_across(sim, spec, width + 3 + 20)


def assert_no_split_and_across(sim: Simulator, spec: str, x: int) -> None:
    for b, s in enumerate(sim.summaries()):
        assert s.disconnected_round is None, f"{spec} world {b}: split at {s.disconnected_round}"
        assert s.deadlock_round is None, f"{spec} world {b}: deadlock at {s.deadlock_round}"
    assert (sim.world.pos[:, :, 0].min(axis=1) > x).all(), spec


def test_eight_rule_crosses_pits_deeper_than_h() -> None:
    """Beyond rules.md: a pit as deep as the robot is high does not stop it (pits are crossed, not climbed)."""
    sim = run("eight", "10x5", "pits:x=13,d=5,w=2,gap=5,n=2", batch=8, rounds=1500)
    assert_no_split_and_across(sim, "pits d=5", 13 + 20)


NARROW_PITS = [
    ("3x2", "d=1,w=2"),
    ("4x2", "d=1,w=3"),
    ("3x3", "d=1,w=2"),
    ("4x3", "d=2,w=2"),
    ("3x4", "d=1,w=2"),
    ("4x4", "d=3,w=2"),
    ("5x4", "d=3,w=3"),
]


@pytest.mark.parametrize(("shape", "pit"), NARROW_PITS)
def test_rulesmd_eight_rule_pits_split_narrow_robots(shape: str, pit: str) -> None:
    """DISAGREES with rules.md ("crosses ... pits ... of height up to h-1 without a split"): with
    the reconstruction's 8-rule set a narrow robot (3-5 wide) splits in every run on a pit of
    depth <= h-1 that is 2-3 wide (robots 6+ wide crossed every pit tried). Kept as documented
    behaviour of ``eight_rulesmd`` (and ``eight``, the same rules: tests/test_eight.py states the
    pit limit)."""
    width = int(shape.split("x")[0])
    spec = f"pits:x={width + 3},{pit},gap=5,n=2"
    sim = run("eight_rulesmd", shape, spec, batch=16, rounds=300 + 100 * width)
    assert all(s.disconnected_round is not None for s in sim.summaries())


@pytest.mark.parametrize("shape", ["3x2", "6x3", "10x5", "4x3x2"])
def test_eight_moves_exactly_like_five_on_flat_ground(shape: str) -> None:
    fives = run("five", shape, batch=4, rounds=400, seed=5, log_capacity=60_000)
    eights = run("eight", shape, batch=4, rounds=400, seed=5, log_capacity=60_000)
    for b in range(4):
        # R1..R5 are the first five rules of both sets, so rule indices line up
        np.testing.assert_array_equal(fives.logged_moves(b), eights.logged_moves(b))
        assert fives.logged_moves(b).shape[0] < 60_000
        s = eights.summary(b)
        assert all(s.moves_per_rule[r] == 0 for r in ("R6", "R7", "R8"))
    np.testing.assert_array_equal(fives.world.pos, eights.world.pos)


def test_layers_stay_connected_in_3d() -> None:
    """Fig. 4: five stacked 10x5 layers running the 8-rule set over bumps stay one 3D body."""
    sim = run("eight", "10x5x5", "bumps:x=13,h=2,w=1,gap=4,n=3", batch=4, rounds=1500, seed=6)
    for s in sim.summaries():
        assert s.disconnected_round is None and s.deadlock_round is None and s.components == 1
    assert (sim.world.pos[:, :, 0].min(axis=1) > 13 + 15).all()
    assert (sim.world.components()[:, 0] == 1).all()
