"""SwitchingPolicy: the selector, the simple-move table, the no-split invariant round by round,
and the claims of rules/README.md on the mixed course (zero splits, at least the 22-rule set's
success and rounds, with a real share of 8-rule moves)."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

from ca_env.core.geometry import DIRECTIONS, EMPTY, MODULE, OBSTACLE
from ca_env.executor import PolicyRunner
from ca_env.policies import RulePolicy
from ca_env.switching import ACTIVE, RING, SETTLED, SwitchingPolicy, simple_move_table

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rules" / "tools"))
from eval_switching import mixed_terrain, run_course  # noqa: E402

SEEDS = 16
ROUNDS = 600


def test_selector():
    pol = SwitchingPolicy()
    nb = np.full((6, 5, 5), EMPTY, dtype=np.uint8)
    nb[:, 2, 2] = MODULE
    nb[:, 0, :] = OBSTACLE  # floor two rows below: never counts
    nb[1, 2, 4] = OBSTACLE  # obstacle level with the module
    nb[2, 4, 0] = ACTIVE  # an active module in the window
    nb[3, 2, 2] = ACTIVE  # the module itself is active
    nb[4, 1, 3] = SETTLED  # structure the 22-rule set laid down
    nb[5, 1, :] = OBSTACLE  # a plateau just below: open ground
    assert pol.uses_twentytwo(nb).tolist() == [False, True, True, True, True, False]


def test_bad_input():
    with pytest.raises(ValueError, match="range 2"):
        SwitchingPolicy().uses_twentytwo(np.zeros((1, 3, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="fallback"):
        SwitchingPolicy(fallback="never")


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
    runner = PolicyRunner(SwitchingPolicy(), shape="6x3", terrain=terrain, batch=4, seed=1)
    for _ in range(150):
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


def test_mixed_course_never_splits_and_beats_twentytwo(mixed_results):
    sw, tt = mixed_results["switch"], mixed_results["twentytwo"]
    assert sw.splits == 0 and tt.splits == 0
    assert sw.success == SEEDS and sw.success >= tt.success
    assert sw.median is not None and tt.median is not None and sw.median <= tt.median


def test_switcher_really_switches(mixed_results):
    """A real share of the executed decisions are 8-rule moves, and the 22-rule set does the rest."""
    share = mixed_results["switch"].share8
    assert share is not None and 0.1 < share < 0.9
