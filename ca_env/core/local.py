"""Local views of a world: a module's neighbourhood, the space of all 3x3 windows, and the
local-connectivity shield (moves that cannot split a robot, as far as a 3x3 window can tell).

Policies read neighbourhoods through :func:`neighbourhoods`; the env's ``shield="local"``, learned
policies trained with it and the tabulator share :func:`local_safety_table`.
"""

from __future__ import annotations

import functools
import itertools

import numba as nb
import numpy as np

from ca_env.core import kernels as K
from ca_env.core.geometry import DIRECTIONS, MAX_STATES, MODULE, NUM_ACTIONS
from ca_env.core.world import WorldBatch

#: SHIELDS[k]: the values of the env's and the checkpoints' ``shield`` setting
SHIELDS = ("none", "local")
#: the 8 outer cells of a 3x3 window, (row, col) with row = dy + 1, in neighbourhood_space order
NEIGHBOURS = [(r, c) for r in range(3) for c in range(3) if (r, c) != (1, 1)]


@nb.njit(parallel=True, cache=True)
def gather_neighbourhoods(cells, pos, x0, y0, b_idx, i_idx, radius, out, legal):
    """``out[m]`` = categories around module ``i_idx[m]`` of world ``b_idx[m]`` (row = dy + r),
    ``legal[m]`` its 9-bit legal-move mask."""
    side = 2 * radius + 1
    for m in nb.prange(b_idx.shape[0]):
        b = b_idx[m]
        i = i_idx[m]
        z = pos[b, i, 2]
        gx = pos[b, i, 0] - x0[b]
        gy = pos[b, i, 1] - y0
        for row in range(side):
            for col in range(side):
                out[m, row, col] = cells[b, z, gy + row - radius, gx + col - radius] & 0x7F
        legal[m] = K.legal_mask(cells, b, z, gx, gy)


def neighbourhoods(world: WorldBatch, b_idx: np.ndarray, i_idx: np.ndarray, radius: int) -> np.ndarray:
    """(M, 2r+1, 2r+1) uint8 categories around the given modules (the input of every policy)."""
    if radius > min(world.radius_x, world.radius_y):
        raise ValueError(f"radius {radius} exceeds the world's margin ({world.radius_x}, {world.radius_y})")
    b_idx = np.ascontiguousarray(b_idx, dtype=np.int64)
    i_idx = np.ascontiguousarray(i_idx, dtype=np.int64)
    out = np.empty((len(b_idx), 2 * radius + 1, 2 * radius + 1), dtype=np.uint8)
    legal = np.empty(len(b_idx), dtype=np.int64)
    gather_neighbourhoods(world.cells, world.pos, world.x0, world.y0, b_idx, i_idx, radius, out, legal)
    return out


def neighbourhood_space(num_states: int = 1) -> np.ndarray:
    """Every 3x3 neighbourhood, (K, 3, 3) uint8 categories; row index grows north.

    With one state, K = 3**8 (the centre a module); with S states, each of the 8 outer cells is
    empty, obstacle or a module in one of S states and the centre a module in one of S states:
    K = S * (2 + S)**8, ordered by the centre's state first, then the outer cells in
    :data:`NEIGHBOURS` order, the first most significant (:func:`neighbourhood_codes`).
    """
    if not 1 <= num_states <= MAX_STATES:
        raise ValueError(f"num_states must be 1..{MAX_STATES}, got {num_states}")
    cats = MODULE + num_states
    combos = np.array(list(itertools.product(range(cats), repeat=8)), dtype=np.uint8)  # (cats**8, 8)
    out = np.empty((num_states, len(combos), 3, 3), dtype=np.uint8)
    for s in range(num_states):
        out[s, :, 1, 1] = MODULE + s
        for k, (r, c) in enumerate(NEIGHBOURS):
            out[s, :, r, c] = combos[:, k]
    return out.reshape(-1, 3, 3)


def neighbourhood_codes(windows: np.ndarray, num_states: int = 1) -> np.ndarray:
    """Index in :func:`neighbourhood_space` of each (M, k, k) neighbourhood's central 3x3 window."""
    cats = np.asarray(windows)
    r = (cats.shape[1] - 1) // 2
    base = MODULE + num_states
    code = np.maximum(cats[:, r, r].astype(np.int64) - MODULE, 0)
    for row, col in NEIGHBOURS:
        code = code * base + cats[:, r - 1 + row, r - 1 + col]
    return code


@functools.lru_cache(maxsize=1)
def local_safety_table() -> np.ndarray:
    """(3**8,) int64 9-bit masks, in :func:`neighbourhood_space` order: bit d set
    when moving the centre module in direction d leaves every module of the 3x3 window (the mover
    at its destination included) face-connected *inside the window*.

    Such a move can never split a connected robot: any path through the vacated cell enters and
    leaves through window cells, which stay connected. It is a sufficient test, not a necessary
    one (it forbids some moves that are safe because of a path outside the window).
    """
    windows = neighbourhood_space() >= MODULE  # (K, 3, 3) occupancy, row = dy + 1
    masks = np.ones(len(windows), dtype=np.int64)  # staying is always safe
    for d in range(1, NUM_ACTIONS):
        dx, dy = DIRECTIONS[d]
        occ = windows.copy()
        occ[:, 1, 1] = False
        occ[:, 1 + dy, 1 + dx] = True
        reach = np.zeros_like(occ)
        reach[:, 1 + dy, 1 + dx] = True  # flood from the mover's destination
        for _ in range(8):
            grown = reach.copy()
            grown[:, 1:, :] |= reach[:, :-1, :]
            grown[:, :-1, :] |= reach[:, 1:, :]
            grown[:, :, 1:] |= reach[:, :, :-1]
            grown[:, :, :-1] |= reach[:, :, 1:]
            reach = grown & occ
        connected = (reach == occ).all(axis=(1, 2))
        masks |= connected.astype(np.int64) << d
    return masks


def safe_move_masks(neighbourhoods: np.ndarray) -> np.ndarray:
    """(M,) 9-bit masks of the moves that pass :func:`local_safety_table` for (M, k, k) categories."""
    cats = np.asarray(neighbourhoods)
    r = (cats.shape[1] - 1) // 2
    code = np.zeros(len(cats), dtype=np.int64)
    for row in range(3):
        for col in range(3):
            if (row, col) != (1, 1):
                code = code * 3 + np.minimum(cats[:, r - 1 + row, r - 1 + col], MODULE)
    return local_safety_table()[code]
