"""SwitchingPolicy: the selector, the one-way switch to the 22-rule mode, the simple-move table,
the no-split invariant round by round, and the claims of rules/README.md: on the mixed course zero
splits and at least the 22-rule set's success; stacked layers over bumps stay one piece; on flat
open ground the 8-rule set does the work."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

from ca_env.core import kernels as K
from ca_env.core.geometry import DIRECTIONS, EMPTY, MODULE, OBSTACLE
from ca_env.policies import RulePolicy
from ca_env.policies.runner import PolicyRunner
from ca_env.policies.switching import ACTIVE, RING, SETTLED, SwitchingPolicy, simple_move_table

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rules" / "tools"))
from eval_switching import mixed_terrain, run_course  # noqa: E402

SEEDS = 16
ROUNDS = 600


def test_selector():
    pol = SwitchingPolicy()
    nb = np.full((8, 5, 5), EMPTY, dtype=np.uint8)
    nb[:, 2, 2] = MODULE
    nb[:, 0, :] = OBSTACLE  # floor two rows below: never counts
    nb[1, 2, 4] = OBSTACLE  # obstacle level with the module
    nb[2, 4, 0] = ACTIVE  # an active module in the window
    nb[3, 2, 2] = ACTIVE  # the module itself is active
    nb[4, 1, 3] = SETTLED  # structure the 22-rule set laid down
    nb[5, 1, :] = OBSTACLE  # a plateau just below: open ground
    nb[6, 1, 3:] = OBSTACLE  # the edge of a bump below: rough ground
    nb[7, 0, 1] = EMPTY  # a pit in the floor: rough ground
    assert pol.uses_twentytwo(nb).tolist() == [False, True, True, True, True, False, True, True]


def test_bad_input():
    with pytest.raises(ValueError, match="range 2"):
        SwitchingPolicy().uses_twentytwo(np.zeros((1, 3, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="neighbourhoods"):
        SwitchingPolicy().uses_twentytwo(np.zeros((1, 5, 3), dtype=np.uint8))


def test_first_twentytwo_decision_is_for_good():
    """A state-0 module that sees an obstacle is settled even if it does not move, so the mode
    spreads; a settled module is never given state 0 again; on open ground nothing changes."""
    pol = SwitchingPolicy()
    nb = np.full((3, 5, 5), EMPTY, dtype=np.uint8)
    nb[:, :2, :] = OBSTACLE  # floor
    nb[:, 2, :] = MODULE  # a row of modules on it, the centre among them
    nb[0, 3, 4] = OBSTACLE  # module 0 sees a raised obstacle
    nb[1, 2, 2] = SETTLED  # module 1 is settled already
    legal = np.zeros(3, dtype=np.int64)  # nothing may move: decisions are state changes only
    d = pol.act(nb, legal, np.random.default_rng(0))
    assert d.moves.tolist() == [0, 0, 0]
    assert d.new_states.tolist() == [SETTLED - MODULE, -1, -1]


def test_lone_module_on_top_wakes_and_walkers_do_not_rest_against_it():
    """An 8-rule walker frozen on top turns active; a walker east of it waits instead of resting
    (resting there would start a new row); with a module west of it, it stays structure."""
    pol = SwitchingPolicy()
    nb = np.full((3, 5, 5), EMPTY, dtype=np.uint8)
    nb[:, 0, :] = OBSTACLE
    nb[:, 1, :] = SETTLED  # the top row of the structure
    nb[:, 2, 2] = SETTLED  # a lone module on it
    nb[1, 2, 1] = SETTLED  # ... not lone: a module west of it
    nb[2, 2, 3] = ACTIVE  # a walker east of it, held from below too
    assert pol.lone_top(nb, 0).tolist() == [True, False, True]
    walker = np.full((1, 5, 5), EMPTY, dtype=np.uint8)
    walker[0, 0, :] = OBSTACLE
    walker[0, 1, :] = SETTLED
    walker[0, 2, 1] = SETTLED  # the lone module, west of the walker at the centre
    walker[0, 2, 2] = ACTIVE
    assert pol.lone_top(walker, -1).tolist() == [True]
    d = pol.act(walker, np.zeros(1, dtype=np.int64), np.random.default_rng(0))
    assert d.moves.tolist() == [0] and d.new_states.tolist() == [-1]  # no rest (R1) against it
    d = pol.act(nb[:1], np.zeros(1, dtype=np.int64), np.random.default_rng(0))
    assert d.new_states.tolist() == [ACTIVE - MODULE]


def _grid_connected(cells: set[tuple[int, int]], needed: set[tuple[int, int]]) -> bool:
    """Are all of `needed` in one face-connected component of `cells`?"""
    start = next(iter(needed))
    seen, stack = {start}, [start]
    while stack:
        x, y = stack.pop()
        for dx, dy in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            c = (x + dx, y + dy)
            if c in cells and c not in seen:
                seen.add(c)
                stack.append(c)
    return needed <= seen


def test_simple_move_table_by_flood_fill():
    table = simple_move_table()
    for d, ring in itertools.product(range(1, 9), range(256)):
        q = (int(DIRECTIONS[d, 0]), int(DIRECTIONS[d, 1]))
        before = {RING[k] for k in range(8) if ring >> k & 1}
        if q in before:
            assert not table[d, ring]
            continue
        after = before | {q}
        faces = {c for c in before if abs(c[0]) + abs(c[1]) == 1}
        assert table[d, ring] == _grid_connected(after, faces | {q}), (d, ring)
    assert not table[0].any()  # 'stay' is handled by the caller


def _invariant_holds(pos: np.ndarray, state: np.ndarray) -> bool:
    """Inactive (state 0 or 2) modules are one face-connected piece; every active one touches one."""
    cells = {(int(x), int(y)): int(s) for (x, y, _), s in zip(pos, state, strict=True)}
    structure = {c for c, s in cells.items() if s != 1}
    faces = ((0, 1), (1, 0), (0, -1), (-1, 0))
    for c, s in cells.items():
        if s == 1 and not any((c[0] + dx, c[1] + dy) in structure for dx, dy in faces):
            return False
    return _grid_connected(structure, structure) if structure else True


def test_invariant_every_round_on_mixed_course(tmp_path):
    terrain, _ = mixed_terrain(3, str(tmp_path))
    runner = PolicyRunner(SwitchingPolicy(), shape="6x3", terrain=terrain, batch=8, seed=1)
    for _ in range(200):
        runner.run(1)
        w = runner.world
        for b in range(w.batch):
            assert _invariant_holds(w.pos[b], w.state[b]), f"world {b} round {runner.rounds}"


@pytest.fixture(scope="module")
def mixed_results(tmp_path_factory):
    terrain, goal = mixed_terrain(3, str(tmp_path_factory.mktemp("course")))
    return {
        name: run_course(pol, "6x3", terrain, goal, SEEDS, ROUNDS)
        for name, pol in (("twentytwo", RulePolicy("twentytwo")), ("switch", SwitchingPolicy()))
    }


def test_mixed_course_never_splits_and_matches_twentytwo(mixed_results):
    """Zero splits and the 22-rule set's success; not faster (every 8-rule stretch costs time:
    the 22-rule set is the faster one everywhere), but within 10% at the median."""
    sw, tt = mixed_results["switch"], mixed_results["twentytwo"]
    assert sw.splits == 0 and tt.splits == 0
    assert sw.success == SEEDS and sw.success >= tt.success
    assert sw.median is not None and tt.median is not None and sw.median <= 1.1 * tt.median


def test_switcher_really_switches(mixed_results):
    """Before the first obstacle comes into view the 8-rule set moves, then the 22-rule set."""
    share = mixed_results["switch"].share8
    assert share is not None and 0.03 < share < 0.5


def test_flat_open_ground_is_eight_rule_ground():
    """Far from obstacles every executed decision is an 8-rule move (and nothing splits)."""
    runner = PolicyRunner(SwitchingPolicy(), shape="6x3", terrain="flat", batch=4, seed=0)
    runner.run(150)
    names = runner.rule_names
    counts = runner.rule_counts.sum(axis=0)
    eight = sum(int(c) for n, c in zip(names, counts, strict=True) if n.startswith("8:"))
    assert counts.sum() > 0 and eight == counts.sum()
    assert (runner.world.stats[:, K.S_SPLIT] < 0).all()


def test_stacked_layers_over_bumps_stay_together():
    """Layers touch only through overlapping cells: if some layer kept the slower 8-rule mode
    after the bumps, the layers would drift apart in x and split (the old switcher: 2 of 3 seeds
    of the benchmark's layers-10x5x5-bumps). All 3 seeds of that task, as the benchmark plays it."""
    from ca_env.bench.protocol import evaluate
    from ca_env.bench.suite import get_suite

    task = get_suite("v0").task("layers-10x5x5-bumps")
    for seed in task.seeds:
        m = evaluate(SwitchingPolicy(), task, seed).metrics
        assert m.splits == 0 and m.passed, (seed, m)


class _Unremembered(SwitchingPolicy):
    """The switcher asked afresh about every window (the runner's speculative passes)."""

    pure = False


@pytest.mark.parametrize("terrain", ["bumps:x=8,h=2,w=2,gap=4,n=2", "step:x=8,h=2"])
def test_remembered_decisions_change_nothing(terrain):
    """``pure = True`` lets PolicyRunner play rounds from remembered decisions: positions,
    states and statistics are those of asking the policy about every window."""
    runs = []
    for policy in (SwitchingPolicy(), _Unremembered()):
        runner = PolicyRunner(policy, shape="6x3", terrain=terrain, batch=4, seed=2)
        runner.run(250)
        runs.append(runner)
    fast, slow = runs
    assert (fast.world.stats[:, K.S_MOVES] > 100).all() and (fast.world.stats[:, K.S_STATE_CHANGES] > 0).all()
    np.testing.assert_array_equal(fast.world.pos, slow.world.pos)
    np.testing.assert_array_equal(fast.world.state, slow.world.state)
    np.testing.assert_array_equal(fast.world.stats, slow.world.stats)
