"""Directions and cell categories: the vocabulary every layer of ca_env shares."""

from __future__ import annotations

import numpy as np

#: Action / move indices. 0 is "stay"; 1..8 the compass moves clockwise from north.
DIRECTION_NAMES: tuple[str, ...] = ("stay", "N", "NE", "E", "SE", "S", "SW", "W", "NW")
DIRECTIONS = np.array(
    [[0, 0], [0, 1], [1, 1], [1, 0], [1, -1], [0, -1], [-1, -1], [-1, 0], [-1, 1]],
    dtype=np.int64,
)  # (9, 2) of (dx, dy)
DIRECTION_INDEX: dict[str, int] = {name: i for i, name in enumerate(DIRECTION_NAMES)}
NUM_ACTIONS = len(DIRECTION_NAMES)

#: Cell categories stored in the lattice grid (uint8). A module in state s is MODULE + s.
EMPTY = 0
OBSTACLE = 1
MODULE = 2
#: Most module states the kernels support (one state bit, as the 22-rule set needs, is 2).
MAX_STATES = 4


def num_categories(num_states: int) -> int:
    """Categories a grid cell can take when modules have ``num_states`` states."""
    return MODULE + num_states
