"""A long walk: the window follows the robot without growing, so a round costs the same for ever."""

from __future__ import annotations

from ca_env.core import kernels as K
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
