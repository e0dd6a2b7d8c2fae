"""Terrain compliance and shape, measured round by round on a batched Simulator.

Definitions (issue 23): a module *touches the terrain* when one of its face neighbours (four in
2D; the terrain is the same in every layer, so the z neighbours never are) is floor or obstacle;
a round ends *airborne* when no module of the robot touches the terrain. "Back on the floor"
after an obstacle whose east edge is at x = e: a module east of e stands on the ground (the cell
below it is floor or obstacle). The floor lag is the number of rounds from the first round in
which a module is east of e to the first round in which one east of e stands on the ground; a
robot that rides on at the obstacle's height never lands (lag -1).

Used by tests/test_eight.py, tests/test_twentytwo.py and the sweeps of rules/tools/; the
simulator itself does not count airborne rounds yet (issue 23), so this is done here from
``sim.world.pos`` after each ``sim.run(1)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ca_env.core import kernels as K
from ca_env.core.simulator import Simulator

#: a world in which no module moved for this many rounds while module states still changed is
#: livelocked: the simulator's own constant (issue 23), so both counts agree
LIVELOCK_ROUNDS = K.LIVELOCK_ROUNDS

FACES = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.int64)


def touching(sim: Simulator) -> np.ndarray:
    """(B,) bool: some module of world b has floor or an obstacle as a face neighbour."""
    pos = sim.world.pos[:, :, :2]
    nb = pos[:, :, None, :] + FACES[None, None, :, :]
    solid = sim.world.terrain.obstacles(nb[..., 0], nb[..., 1])
    return solid.any(axis=(1, 2))


@dataclass
class Track:
    """What a batch did, round by round (every array has the batch axis first)."""

    rounds: int
    airborne_rounds: np.ndarray  # (B,) rounds that ended with no module touching the terrain
    first_airborne: np.ndarray  # (B,) first such round, -1 if none
    floor_lag: np.ndarray  # (B, K) rounds from a module east of edge k to one there on the ground; -1 never
    passed: np.ndarray  # (B, K) first round with a module east of edge k, -1 never
    extents: np.ndarray  # (B, R, 2) bounding box (width, height) after each round
    min_x: np.ndarray  # (B, R) westmost module x after each round
    lowest: np.ndarray = field(repr=False)  # (B, R) lowest module y after each round
    livelock_round: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # (B,) -1 none

    def in_shape(self, width: int, height: int) -> np.ndarray:
        """(B, R) bool: the bounding box is W-2..W+2 wide and H-1..H+1 high (issue 23's shape)."""
        w, h = self.extents[..., 0], self.extents[..., 1]
        return (abs(w - width) <= 2) & (abs(h - height) <= 1)

    def shape_lag(self, width: int, height: int, past_x: int) -> np.ndarray:
        """(B,) rounds from the robot being wholly east of ``past_x`` to its first round in shape
        there; -1 if it never got past or never regained its shape."""
        past = self.min_x > past_x
        ok = past & self.in_shape(width, height)
        first_past = np.where(past.any(axis=1), past.argmax(axis=1), -1)
        first_ok = np.where(ok.any(axis=1), ok.argmax(axis=1), -1)
        return np.where((first_past >= 0) & (first_ok >= 0), first_ok - first_past, -1)

    def worst_floor_lag(self) -> int:
        """Largest lag over every world and obstacle the robot got past; -1 if one never landed."""
        done = self.passed >= 0
        if (self.floor_lag[done] < 0).any():
            return -1
        return int(self.floor_lag[done].max()) if done.any() else 0


def track(sim: Simulator, rounds: int, obstacle_ends: list[int] | None = None) -> Track:
    """Run ``rounds`` rounds one at a time, recording contact, lowest module and extent.

    ``obstacle_ends``: the east edge x of each obstacle; for each, the first round with a module
    east of it and the rounds from then until a module east of it stands on the ground."""
    b = sim.world.batch
    ends = list(obstacle_ends or [])
    airborne = np.zeros(b, dtype=np.int64)
    first_air = np.full(b, -1, dtype=np.int64)
    passed = np.full((b, len(ends)), -1, dtype=np.int64)
    lag = np.full((b, len(ends)), -1, dtype=np.int64)
    extents = np.zeros((b, rounds, 2), dtype=np.int64)
    min_x = np.zeros((b, rounds), dtype=np.int64)
    lowest = np.zeros((b, rounds), dtype=np.int64)
    livelock = np.full(b, -1, dtype=np.int64)
    last_move = np.zeros(b, dtype=np.int64)  # last round in which a module moved
    moves = sim.world.stats[:, K.S_MOVES].copy()
    changes = sim.world.stats[:, K.S_STATE_CHANGES].copy()
    changes_at_quiet = changes.copy()  # state changes counted at the last round with a move
    for r in range(rounds):
        sim.run(1)
        t = r + 1
        air = ~touching(sim)
        airborne += air
        now_moves = sim.world.stats[:, K.S_MOVES]
        moved = now_moves > moves
        moves = now_moves.copy()
        changes = sim.world.stats[:, K.S_STATE_CHANGES].copy()
        last_move[moved] = t
        changes_at_quiet[moved] = changes[moved]
        stuck = (t - last_move >= LIVELOCK_ROUNDS) & (changes > changes_at_quiet) & (livelock < 0)
        livelock[stuck] = t
        first_air[(first_air < 0) & air] = t
        pos = sim.world.pos
        xs = pos[:, :, 0]
        min_x[:, r] = xs.min(axis=1)
        lowest[:, r] = pos[:, :, 1].min(axis=1)
        extents[:, r, 0] = xs.max(axis=1) - min_x[:, r] + 1
        extents[:, r, 1] = pos[:, :, 1].max(axis=1) - lowest[:, r] + 1
        if ends:
            standing = sim.world.terrain.obstacles(xs, pos[:, :, 1] - 1)  # (B, N)
            for k, e in enumerate(ends):
                east = xs > e
                new = (passed[:, k] < 0) & east.any(axis=1)
                passed[new, k] = t
                land = (passed[:, k] >= 0) & (lag[:, k] < 0) & (east & standing).any(axis=1)
                lag[land, k] = t - passed[land, k]
    return Track(rounds, airborne, first_air, lag, passed, extents, min_x, lowest, livelock)
