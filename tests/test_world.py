"""The window: it follows the robot without growing (a round costs the same for ever), and it is
redrawn from the terrain map as it moves."""

from __future__ import annotations

import numpy as np
import pytest

from ca_env.core import kernels as K
from ca_env.core.geometry import MODULE
from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules


def test_hundred_thousand_rounds_keep_the_window_bounded() -> None:
    sim = Simulator(load_rules("five"), shape="3x2", batch=1, seed=0)
    shape_before = sim.world.cells.shape
    sim.run(100_000)
    s = sim.summary()
    assert s.rounds == 100_000
    assert sim.world.cells.shape == shape_before, "the window grew although the robot did not"
    sim.world.check_invariants()
    assert s.disconnected_round is None and s.deadlock_round is None and s.westward_moves == 0
    assert abs(s.velocity - 0.200) < 0.002, s.velocity
    # the robot walked ~20,000 cells east: far beyond any fixed window
    assert sim.world.pos[0, :, 0].min() > 19_000
    assert sim.world.x0[0] > 19_000 - sim.world.cells.shape[-1]
    assert sim.world.stats[0, K.S_STATUS] == K.STATUS_OK
    # a round's cost depends on the window, which stayed the same size: the speed figures
    # themselves are printed by benchmarks/bench_core.py, never asserted in a timed test


@pytest.mark.parametrize("x0", [-40, -3, 0, 5, 17, 60])
def test_fill_window_draws_the_map_beyond_its_edges(x0):
    """Window cells come from the terrain map: solid below it, empty above, the edge columns
    repeated west and east of it; every layer the same; modules drawn on top."""
    rng = np.random.default_rng(x0 + 50)
    tmap = rng.integers(0, 2, size=(5, 23)).astype(np.uint8)
    tx0, ty0, y0 = -4, -2, -3
    cells = np.full((2, 3, 12, 30), 99, dtype=np.uint8)
    pos = np.array([[[0, 0, 0], [1, 0, 2]], [[x0 + 3, 1, 1], [x0 + 4, 1, 0]]], dtype=np.int64)
    state = np.zeros((2, 2), dtype=np.int64)
    x0s = np.array([0, x0], dtype=np.int64)
    K.fill_window(cells, pos, state, x0s, y0, 1, tmap, tx0, ty0)
    for gy in range(12):
        for gx in range(30):
            ty, tx = y0 + gy - ty0, x0 + gx - tx0
            want = 1 if ty < 0 else 0 if ty >= 5 else tmap[ty, min(max(tx, 0), 22)]
            for z in range(3):
                if (x0 + gx, y0 + gy, z) in {(x0 + 3, 1, 1), (x0 + 4, 1, 0)}:
                    assert cells[1, z, gy, gx] == MODULE
                else:
                    assert cells[1, z, gy, gx] == want, (z, gy, gx)
    assert (cells[0] == 99).all()  # other worlds untouched
