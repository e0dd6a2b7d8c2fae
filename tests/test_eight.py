"""The 8-rule set (rules/eight.rules) does what the paper says it does (issue 27).

Claims (Butler, Kotay, Rus and Tomita, section 4, as restated in shared/design/rules.md), each a
test below, on courses that no search run used (the search courses are listed in docs/search.md,
"The 8-rule set that complies with the terrain"; every course here has its obstacles 3 columns
east of the robot, gaps of 9 or 5, robot seeds 101-105 and random fields of seed 21-23, none of
which a search used):

* it crosses any field of obstacles up to h-1 high (steps, bumps, stairs, random fields) without a
  split or a deadlock;
* it complies with the terrain: no round ends airborne (no module with floor or obstacle as a
  face neighbour, issue 23), and after each obstacle a module is back on the ground within
  ``floor_lag_bound(h)`` = 6h rounds of the first module passing its east edge (measured: 4h-3
  after every bump below, at most 5h+1 after the random fields of seeds 21-30); the north-west
  (R6) and south-west (R7) rules fire;
* on flat ground it moves exactly like the 5-rule set (same seeds, same moves);
* it deadlocks, still connected, at an obstacle of height h;
* over floor pits up to h-1 deep (1-4 wide) it crosses without a split for robots at least
  ``PIT_SAFE_WIDTH`` = 6 wide; robots 3-5 wide split on some pits (a test documents it; the
  search's evidence that no compliant set of these eight moves avoids it: docs/search.md);
* the 5-layer robot of Fig. 4 (10x5x5) stays one body and complies on a layered field.

The old flying set (tests/data/adversarial/flyer.rules) fails the compliance checks, so they can
fail.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "rules" / "tools"))
from compliance import Track, track  # noqa: E402

FLYER = REPO / "tests" / "data" / "adversarial" / "flyer.rules"
SIZES = [(3, 2), (4, 3), (5, 3), (6, 4), (8, 4), (10, 5)]
#: the same sizes for ``make test``: the two biggest robots run only with the slow tests
FAST_SIZES = [pytest.param(w, h, marks=pytest.mark.slow) if w * h >= 32 else (w, h) for w, h in SIZES]
#: robots at least this wide cross every pit up to h-1 deep (and 1-4 wide) without a split
PIT_SAFE_WIDTH = 6


def floor_lag_bound(height: int) -> int:
    """Rounds from the first module past an obstacle's east edge to a module there on the ground."""
    return 6 * height


def simulate(rules: str | Path, shape: str, terrain: str, batch: int = 8, seed: int = 101) -> Simulator:
    return Simulator(load_rules(rules), shape=shape, terrain=terrain, batch=batch, seed=seed)


def rounds_for(width: int, height: int) -> int:
    return 40 * width * height + 400


def field_courses(width: int, height: int) -> list[tuple[str, list[int]]]:
    """(terrain, east edges of its obstacles) of obstacle fields up to h-1 high, 3 columns ahead."""
    x, top = width + 3, height - 1
    courses = [(f"step:x={x},h={top}", []), (f"stairs:x={x},h=1,w=3,n={top}", [])]
    for h in sorted({1, top}):
        courses.append((f"bumps:x={x},h={h},w=1,gap=9,n=2", [x, x + 10]))
        courses.append((f"bumps:x={x},h={h},w=3,gap=9,n=2", [x + 2, x + 14]))
    courses += [(f"random:h={top},seed={s},x={x},length=15", [x + 14]) for s in (21, 22)]
    return courses


def assert_crossed(sim: Simulator, spec: str, goal_x: int) -> None:
    for b, s in enumerate(sim.summaries()):
        assert s.disconnected_round is None, f"{spec} world {b}: split at round {s.disconnected_round}"
        assert s.deadlock_round is None, f"{spec} world {b}: deadlock at round {s.deadlock_round}"
    west = sim.world.pos[:, :, 0].min(axis=1)
    assert (west > goal_x).all(), f"{spec}: did not get across ({west})"


def assert_complies(t: Track, spec: str, height: int) -> None:
    air = t.airborne_rounds
    assert (air == 0).all(), f"{spec}: rounds ending airborne per world {air} (first {t.first_airborne})"
    assert (t.passed >= 0).all(), f"{spec}: some world never got a module past an obstacle"
    lag = t.worst_floor_lag()
    assert 0 <= lag <= floor_lag_bound(height), (
        f"{spec}: floor lag {lag} (per obstacle {t.floor_lag.max(axis=0)})"
    )


@pytest.mark.parametrize(("width", "height"), FAST_SIZES)
def test_crosses_obstacle_fields_up_to_h_minus_1_and_complies(width: int, height: int) -> None:
    r6 = r7 = 0
    for spec, ends in field_courses(width, height):
        sim = simulate("eight", f"{width}x{height}", spec, batch=8, seed=101 + width)
        t = track(sim, rounds_for(width, height), ends)
        assert_crossed(sim, spec, width + 3 + 16)
        assert_complies(t, spec, height)
        for s in sim.summaries():
            assert s.airborne_rounds == 0, spec  # the simulator's count agrees
            r6 += s.moves_per_rule["R6"]
            r7 += s.moves_per_rule["R7"]
    assert r6 > 0 and r7 > 0, (r6, r7)


def test_the_flyer_fails_the_compliance_checks() -> None:
    """The same check on the set shipped as ``eight`` before: it ends rounds airborne and never
    lands after a bump (floor lag -1), and its south-west rules never fire."""
    sim = simulate(FLYER, "6x4", "bumps:x=9,h=3,w=1,gap=9,n=2")
    t = track(sim, rounds_for(6, 4), [9, 19])
    assert (t.airborne_rounds > 0).all()
    # the simulator's own count (issue 23) agrees with the round-by-round tracking
    assert [s.airborne_rounds for s in sim.summaries()] == t.airborne_rounds.tolist()
    assert t.worst_floor_lag() == -1
    assert all(s.moves_per_rule["R7"] == s.moves_per_rule["R8"] == 0 for s in sim.summaries())


@pytest.mark.parametrize("shape", ["3x2", "5x3", "6x4", "10x5", "4x3x2"])
def test_moves_exactly_like_five_on_flat_ground(shape: str) -> None:
    logs = []
    for rules in ("five", "eight"):
        sim = Simulator(load_rules(rules), shape=shape, batch=4, seed=103, log_capacity=60_000)
        sim.run(400)
        logs.append(sim)
    five, eight = logs
    for b in range(4):
        assert five.logged_moves(b).shape[0] < 60_000
        # R1..R5 are the first five rules of both sets, so rule indices line up
        np.testing.assert_array_equal(five.logged_moves(b), eight.logged_moves(b))
        assert all(eight.summary(b).moves_per_rule[r] == 0 for r in ("R6", "R7", "R8"))
    np.testing.assert_array_equal(five.world.pos, eight.world.pos)


@pytest.mark.parametrize(("width", "height"), SIZES)
def test_deadlocks_connected_at_height_h(width: int, height: int) -> None:
    x = width + 3
    for spec in (
        f"step:x={x},h={height}",
        f"wall:x={x},h={height},w=2",
        f"bumps:x={x},h={height},w=1,gap=5,n=2",
    ):
        sim = simulate("eight", f"{width}x{height}", spec, seed=104)
        sim.run(rounds_for(width, height))
        for b, s in enumerate(sim.summaries()):
            assert s.deadlock_round is not None, f"{spec} world {b}: no deadlock"
            assert s.disconnected_round is None and s.components == 1, f"{spec} world {b}: split"
        assert (sim.world.pos[:, :, 0].max(axis=1) < x + 2).all(), f"{spec}: got over"


PIT_ROBOTS = [(6, 2), (6, 3), (7, 4), (8, 4), (10, 5), (6, 6)]


@pytest.mark.parametrize(("width", "height"), PIT_ROBOTS)
def test_crosses_pits_without_split_from_the_safe_width(width: int, height: int) -> None:
    assert width >= PIT_SAFE_WIDTH
    x = width + 3
    for depth in range(1, height):
        for pit_width in (1, 2, 3, 4):
            spec = f"pits:x={x},d={depth},w={pit_width},gap=5,n=2"
            sim = simulate("eight", f"{width}x{height}", spec, batch=8, seed=105)
            sim.run(rounds_for(width, height))
            assert_crossed(sim, spec, x + 2 * pit_width + 8)
            # the simulator's airborne count (issue 23; it agrees with the tracker, test above)
            assert all(s.airborne_rounds == 0 for s in sim.summaries()), spec


NARROW_PIT_SPLITS = [("3x2", "d=1,w=2"), ("4x3", "d=2,w=2"), ("5x4", "d=3,w=3")]


@pytest.mark.parametrize(("shape", "pit"), NARROW_PIT_SPLITS)
def test_narrower_robots_split_on_some_pits(shape: str, pit: str) -> None:
    """The stated limit: below PIT_SAFE_WIDTH a robot can split over a pit up to h-1 deep (the
    paper claims it never does; docs/search.md has the search's evidence that no terrain-compliant
    set of these eight moves was found that avoids it)."""
    width = int(shape.split("x")[0])
    sim = simulate("eight", shape, f"pits:x={width + 3},{pit},gap=5,n=2", batch=16)
    sim.run(rounds_for(width, 4))
    assert sum(s.disconnected_round is not None for s in sim.summaries()) >= 8


def test_fig4_five_layers_stay_one_body_and_comply() -> None:
    """Fig. 4: five stacked 10x5 layers, each running the 8-rule set, over a field of bumps and a
    step: one 3D body (6-connected), across, no round airborne, back on the floor after each bump."""
    spec = "bumps:x=13,h=2,w=1,gap=9,n=3"
    sim = simulate("eight", "10x5x5", spec, batch=4, seed=102)
    t = track(sim, 1800, [13, 23, 33])
    assert_crossed(sim, spec, 33 + 4)
    assert (sim.world.components()[:, 0] == 1).all()
    assert_complies(t, spec, 5)
