"""The 22-rule set (rules/twentytwo.rules): its local invariant, proved rule by rule over every 3x3
neighbourhood, and its claims (climbs walls up to 2h, never splits) checked over seeds."""

from __future__ import annotations

import itertools
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ca_env.core import kernels as K
from ca_env.core.geometry import DIRECTIONS, EMPTY, MODULE, OBSTACLE
from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules
from ca_env.search import Course, Weights, parse_genome, screen
from ca_env.verify import VIOLATED, verify

INACTIVE, ACTIVE = MODULE, MODULE + 1
RING = [(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)]  # N clockwise
FACES = [(0, 1), (1, 0), (0, -1), (-1, 0)]


def _ring_connected(nb: dict) -> bool:
    """Are p's inactive face neighbours joined by inactive cells of the ring (p removed)?"""
    inact = [nb[o] == INACTIVE for o in RING]
    faces = [k for k in (0, 2, 4, 6) if inact[k]]
    if not faces:
        return False
    seen, stack = {faces[0]}, [faces[0]]
    while stack:
        k = stack.pop()
        for j in ((k + 1) % 8, (k - 1) % 8):
            # ring neighbours k, j touch by a face unless both are corners (never adjacent anyway)
            if inact[j] and j not in seen:
                seen.add(j)
                stack.append(j)
    return all(k in seen for k in faces)


def test_counts_and_reach():
    rs = load_rules("twentytwo")
    assert rs.radius_x == 1 and rs.radius_y == 1 and rs.exclusive and rs.num_states == 2
    kinds = {"act": 0, "move": 0, "rest": 0}
    for r in rs.rules:
        if r.move:
            kinds["move"] += 1
        elif r.set_state == 1:
            kinds["act"] += 1
        else:
            kinds["rest"] += 1
        assert r.comment, f"rule {r.name} has no comment"
    assert kinds == {"act": 5, "move": 8, "rest": 5}


def test_invariant_every_neighbourhood():
    """Inactive modules never move; activation only of a simple point with no active module near;
    every move ends face-to-face with an inactive module; a module inactivates only touching one.
    Together: the inactive modules stay connected and every active one touches them, so no
    sequential schedule (round-robin or async) can split the robot."""
    rs = load_rules("twentytwo")
    cats = (EMPTY, OBSTACLE, INACTIVE, ACTIVE)
    for centre in (INACTIVE, ACTIVE):
        for combo in itertools.product(cats, repeat=8):
            nb = dict(zip(RING, combo, strict=True))
            nb[(0, 0)] = centre
            k = rs.first_match(lambda dx, dy, nb=nb: nb[(dx, dy)])
            if k < 0:
                continue
            move, new = int(rs.moves[k]), int(rs.set_states[k])
            if centre == INACTIVE:
                assert move == 0 and new == 1
                assert _ring_connected(nb), (rs.rules[k].name, combo)
                assert ACTIVE not in combo, (rs.rules[k].name, combo)
            elif move:
                dx, dy = (int(v) for v in DIRECTIONS[move])
                touching = [
                    (dx + fx, dy + fy)
                    for fx, fy in FACES
                    if (dx + fx, dy + fy) in nb and (dx + fx, dy + fy) != (0, 0)
                ]
                assert any(nb[o] == INACTIVE for o in touching), (rs.rules[k].name, combo)
            else:
                assert any(nb[o] == INACTIVE for o in FACES), (rs.rules[k].name, combo)


def _cross(shape: str, terrain: str, goal: int, seeds: int, budget: int, scheduler="round-robin"):
    sim = Simulator(
        load_rules("twentytwo"), shape=shape, terrain=terrain, batch=seeds, seed=1, scheduler=scheduler
    )
    done = np.full(seeds, -1)
    while sim.rounds < budget and (done < 0).any():
        sim.run(10)
        hit = (sim.world.pos[:, :, 0].min(axis=1) >= goal) & (done < 0)
        done[hit] = sim.rounds
    return sim, done


@pytest.mark.parametrize(
    "shape,height",
    [("4x3", 1), ("4x3", 3), ("4x3", 6), ("6x3", 4), ("8x4", 8), ("10x5", 5), ("10x5", 10), ("12x6", 12)],
)
def test_crosses_walls_up_to_twice_its_height(shape, height):
    w = int(shape.split("x")[0])
    x = w + 4
    sim, done = _cross(shape, f"wall:x={x},h={height},w=2", x + 2, seeds=32, budget=600)
    assert (sim.world.stats[:, K.S_SPLIT] < 0).all()
    assert (done > 0).all(), f"{(done < 0).sum()} of 32 worlds did not pass"


@pytest.mark.parametrize(
    "terrain",
    [
        "step:x=14,h=6",
        "bumps:x=14,h=2,w=1,gap=4,n=3",
        "stairs:x=14,h=1,w=3,n=3",
        "pits:x=14,d=3,w=3,gap=6,n=1",
        "random:h=3,seed=1,x=14,length=30",
    ],
)
def test_eight_rule_terrains_and_more(terrain):
    goal = 14 if terrain.startswith("step") else 44
    sim, done = _cross("10x5", terrain, goal, seeds=16, budget=900)
    assert (sim.world.stats[:, K.S_SPLIT] < 0).all() and (done > 0).all()


def test_flat_never_splits_nor_deadlocks_nor_drifts_west():
    sim = Simulator(load_rules("twentytwo"), shape="10x5", batch=32, seed=3)
    sim.run(1000)
    for s in sim.summaries():
        assert s.disconnected_round is None and s.deadlock_round is None
        assert s.westward_moves == 0 and s.velocity > 0.06


def test_async_does_not_split():
    """The invariant holds one module at a time, so fully asynchronous scheduling cannot split it."""
    sim, done = _cross("8x4", "wall:x=12,h=8,w=2", 14, seeds=16, budget=900, scheduler="async")
    assert (sim.world.stats[:, K.S_SPLIT] < 0).all()
    assert (done > 0).sum() >= 4  # most pass; some deadlock at the wall under async (reported)


# -- every rule of twentytwo is necessary -----------------------------------------------------------

TWENTYTWO_FILE = Path(__file__).resolve().parent.parent / "rules" / "twentytwo.rules"
FLAT = "10x5@flat@rounds=600@seeds=8@minvel=0.07"  # twentytwo: 0.0734
WALL = "4x3@wall:x=6,h=6,w=2@rounds=440@seeds=64@goal=auto"
# the rule each check needs; "verify:" checks are exhaustive (deadlock freedom and safety)
NEEDED = {
    FLAT: ("A1", "A2", "M1", "M2", "M3", "M5", "M6", "R1"),
    WALL: ("A3", "A4", "M4", "M8", "R2", "R3", "R4", "R5"),
    "verify:3x2@wall:x=4,h=3,w=1": ("A5",),
    "verify:3x3@wall:x=4,h=4,w=1": ("M7",),
}


def _fails(rules, check: str) -> bool:
    if check.startswith("verify:"):
        shape, terrain = check[len("verify:") :].split("@")
        res = verify(rules, shape, terrain, "round-robin", max_states=3_000_000)
        assert res.complete
        return res.verdicts["deadlock_free"] == VIOLATED or res.verdicts["safety"] == VIOLATED
    row = screen(rules, [Course.parse(check)], Weights()).screen[0]
    return bool(row["splits"] + row["deadlocks"] + row["missed_goal"] or row["slow"])


def test_twentytwo_passes_the_checks_that_show_its_rules_necessary():
    rules = load_rules("twentytwo")
    assert sorted(r for names in NEEDED.values() for r in names) == sorted(rules.rule_names)
    for check in NEEDED:
        assert not _fails(rules, check), check


@pytest.mark.parametrize("check,name", [(c, n) for c, names in NEEDED.items() for n in names])
def test_every_rule_of_twentytwo_is_necessary(check, name):
    """Without any one rule the set fails a named course (split, deadlock, missed goal, or flat
    velocity below 0.07) or an exhaustive verification (deadlock or split)."""
    genome = parse_genome(TWENTYTWO_FILE.read_text(encoding="utf-8"))
    smaller = replace(genome, rules=tuple(r for r in genome.rules if r.name != name))
    rules = smaller.compile()
    assert rules is not None and len(rules.rules) == 17
    assert _fails(rules, check), f"{name} removed: {check} still passes"


# -- issue 27: the paper's claims for the two-state set, measured round by round ---------------------

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "rules" / "tools"))
from compliance import track  # noqa: E402
from twentytwo_claims import run_case  # noqa: E402

#: rounds within which the robot must be back in shape after it is wholly past an obstacle
SHAPE_ROUNDS = 200
TALL_CASES = [
    (w, h, f"{kind}:x={w + 3},h={k * h}" + (",w=2" if kind == "wall" else ""))
    for w, h in [(4, 3), (6, 4), (10, 5)]
    for kind in ("wall", "step")
    for k in (2, 3)
]
#: the same for ``make test``: the 10x5 cases run only with the slow tests
FAST_TALL_CASES = [pytest.param(*c, marks=pytest.mark.slow) if c[0] == 10 else c for c in TALL_CASES]


def test_header_states_the_real_count():
    """The file's header says how many rules it has (the paper's 22 is not met: 18)."""
    text = TWENTYTWO_FILE.read_text(encoding="utf-8")
    n = len(load_rules("twentytwo").rules)
    assert n == 18 and "18 rules" in text.splitlines()[0]


def test_eighteen_is_the_same_set_under_its_honest_name():
    a, b = load_rules("twentytwo"), load_rules("eighteen")
    assert b.name == "eighteen" and len(b.rules) == 18
    assert [(r.name, r.cells, r.move, r.set_state) for r in a.rules] == [
        (r.name, r.cells, r.move, r.set_state) for r in b.rules
    ]


def test_only_active_modules_move():
    """Every moving rule tests ``when active``; and in a run over a wall, every logged move was
    made by a module that was active just before (inactive modules are the structure)."""
    rs = load_rules("twentytwo")
    for r in rs.rules:
        if r.move:
            assert r.cells[(0, 0)] == frozenset({ACTIVE}), r.name
    sim = Simulator(rs, shape="6x4", terrain="wall:x=9,h=8,w=2", batch=4, seed=9, log_capacity=20_000)
    states = []
    for _ in range(300):
        states.append(sim.world.state.copy())
        sim.run(1)
    moving = {i for i, r in enumerate(rs.rules) if r.move}
    for b in range(4):
        log = sim.logged_moves(b)
        assert log.shape[0] < 20_000
        for rnd, _step, module, rule in log:
            if int(rule) in moving:
                # the module's state at the start of that round (a module moves at most once a round)
                assert states[int(rnd) - 1][b, int(module)] == 1, (b, rnd, module)


@pytest.mark.parametrize("width,height,terrain", FAST_TALL_CASES)
def test_climbs_walls_and_steps_up_to_three_times_its_height(width, height, terrain):
    """Walls and steps of height 2h and 3h: no split, no deadlock, no livelock, across."""
    top = int(terrain.split("h=")[1].split(",")[0])
    rounds = 40 * width * height + 60 * top
    east = width + 3 + (1 if terrain.startswith("wall") else 0)
    r = run_case(load_rules("twentytwo"), width, height, terrain, east, 16, 11, rounds, SHAPE_ROUNDS)
    assert r["split"] == r["deadlock"] == r["livelock"] == r["missed"] == 0, r


@pytest.mark.xfail(
    strict=True,
    reason="issue 27: not met; after a wall the robot stays a tower and after a step a low strip (docs/search.md)",
)
@pytest.mark.parametrize("width,height,terrain", [(6, 4, "wall:x=9,h=8,w=2"), (10, 5, "step:x=13,h=10")])
def test_regains_its_shape_after_each_obstacle(width, height, terrain):
    """The paper's claim: back to W-2..W+2 wide and H-1..H+1 high within SHAPE_ROUNDS rounds."""
    east = width + 3 + (1 if terrain.startswith("wall") else 0)
    r = run_case(
        load_rules("twentytwo"), width, height, terrain, east, 8, 12, 40 * width * height + 1200, SHAPE_ROUNDS
    )
    assert r["in_shape"] == r["worlds"], r


@pytest.mark.xfail(
    strict=True, reason="issue 27: not met; flat 10x5 runs at 0.074 cells/round (docs/search.md)"
)
def test_flat_10x5_at_least_0_09():
    sim = Simulator(load_rules("twentytwo"), shape="10x5", batch=16, seed=13)
    sim.run(1000)
    assert np.mean([s.velocity for s in sim.summaries()]) >= 0.09


def test_flat_ground_complies_and_never_livelocks():
    sim = Simulator(load_rules("twentytwo"), shape="6x4", batch=16, seed=14)
    t = track(sim, 600)
    assert (t.airborne_rounds == 0).all() and (t.livelock_round < 0).all()


@pytest.mark.slow
@pytest.mark.parametrize("width,height,terrain", TALL_CASES)
def test_tall_obstacles_many_seeds(width, height, terrain):
    """The same cases over 1,000 seeds for 4x3, 200 for 6x4, 32 for 10x5 (the suite runs slow tests
    too); rules/tools/twentytwo_claims.py runs the 10,000 (docs/search.md)."""
    top = int(terrain.split("h=")[1].split(",")[0])
    east = width + 3 + (1 if terrain.startswith("wall") else 0)
    seeds = {4: 1000, 6: 200}.get(width, 32)
    rounds = 40 * width * height + 60 * top
    r = run_case(load_rules("twentytwo"), width, height, terrain, east, seeds, 0, rounds, SHAPE_ROUNDS)
    assert r["split"] == r["deadlock"] == r["livelock"] == r["missed"] == 0, r
