"""Observation encoding shared by every env view: one-hot channels straight from ``world.cells``.

A module's observation is its Moore neighbourhood of range r in its own layer, as
``(C, 2r+1, 2r+1)`` int8 with row ``dy + r`` and column ``dx + r`` (row index grows north, as in
:mod:`ca_env.policies`) and channels

    0 free     1 module (any state)     2 obstacle     3 + j  bit j of a neighbour's state

where there are ``state_bits(num_states)`` state-bit channels (none for stateless robots). The
encoding is one function, :func:`_encode`, used by the gather kernels and by :func:`one_hot`
(which encodes category arrays such as :func:`ca_env.policies.runner.neighbourhoods` returns), and
:func:`categories_from_observation` inverts it so any :class:`ca_env.policies.Policy` can act on
env observations.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ca_env.core import kernels as K
from ca_env.core.geometry import MODULE, NUM_ACTIONS, OBSTACLE

CH_FREE = 0
CH_MODULE = 1
CH_OBSTACLE = 2
BASE_CHANNELS = 3


def state_bits(num_states: int) -> int:
    """State-bit channels needed for ``num_states`` module states (0 when stateless)."""
    if num_states < 1:
        raise ValueError(f"num_states must be >= 1, got {num_states}")
    return int(num_states - 1).bit_length()


def num_channels(num_states: int) -> int:
    return BASE_CHANNELS + state_bits(num_states)


@nb.njit(inline="always")
def _encode(cat, out, row, col, nbits):
    """Set the channels of one cell of category ``cat`` in ``out[:, row, col]`` (int8, zeroed)."""
    c = cat & 0x7F
    if c >= MODULE:
        out[CH_MODULE, row, col] = 1
        s = c - MODULE
        for j in range(nbits):
            out[BASE_CHANNELS + j, row, col] = (s >> j) & 1
    elif c == OBSTACLE:
        out[CH_OBSTACLE, row, col] = 1
    else:
        out[CH_FREE, row, col] = 1


@nb.njit(inline="always")
def observe_one(cells, pos, x0, y0, b, i, radius, nbits, obs, mask, n_state_choices):
    """Fill ``obs`` (C, k, k) and ``mask`` (9 * S,) for module i of world b; return its legal bits."""
    side = 2 * radius + 1
    z = pos[b, i, 2]
    gx = pos[b, i, 0] - x0[b]
    gy = pos[b, i, 1] - y0
    for row in range(side):  # every channel written (no zeroing pass), as _encode would set it
        for col in range(side):
            c = cells[b, z, gy + row - radius, gx + col - radius] & 0x7F
            is_module = c >= MODULE
            obs[CH_FREE, row, col] = c < MODULE and c != OBSTACLE
            obs[CH_MODULE, row, col] = is_module
            obs[CH_OBSTACLE, row, col] = c == OBSTACLE
            s = c - MODULE if is_module else 0
            for j in range(nbits):
                obs[BASE_CHANNELS + j, row, col] = (s >> j) & 1
    legal = K.ring_legal_mask(cells, b, z, gx, gy)
    for s in range(n_state_choices):
        for d in range(NUM_ACTIONS):
            mask[s * NUM_ACTIONS + d] = (legal >> d) & 1
    return legal


@nb.njit(inline="always")
def observe_world(cells, pos, x0, y0, b, radius, nbits, n_state_choices, obs, mask, legal):
    """:func:`observe_one` for every module of world b into ``obs`` (B, N, C, k, k), ``mask``
    (B, N, 9S) and ``legal`` (B, N): the same numbers, read and written by flat unsigned
    index (no per-module views, no negative-index checks: twice as fast in the RL step).
    Every array C-contiguous."""
    n = pos.shape[1]
    depth, height, width = cells.shape[1], cells.shape[2], cells.shape[3]
    channels = obs.shape[2]
    side = 2 * radius + 1
    plane = side * side
    n_actions = mask.shape[2]
    flat = cells.reshape(-1)
    obs_flat = obs.reshape(-1)
    mask_flat = mask.reshape(-1)
    for i in range(n):
        z = pos[b, i, 2]
        centre = ((b * depth + z) * height + pos[b, i, 1] - y0) * width + pos[b, i, 0] - x0[b]
        out = (b * n + i) * channels * plane
        for row in range(side):  # every channel written (no zeroing pass), as _encode would set it
            line = centre + (row - radius) * width - radius
            for col in range(side):
                c = flat[np.uint64(line + col)] & 0x7F
                is_module = c >= MODULE
                k = out + row * side + col
                obs_flat[np.uint64(k + CH_FREE * plane)] = c < MODULE and c != OBSTACLE
                obs_flat[np.uint64(k + CH_MODULE * plane)] = is_module
                obs_flat[np.uint64(k + CH_OBSTACLE * plane)] = c == OBSTACLE
                s = c - MODULE if is_module else 0
                for j in range(nbits):
                    obs_flat[np.uint64(k + (BASE_CHANNELS + j) * plane)] = (s >> j) & 1
        bits = K.ring_legal_flat(flat, centre, width)
        legal[b, i] = bits
        m = (b * n + i) * n_actions
        for s in range(n_state_choices):
            for d in range(NUM_ACTIONS):
                mask_flat[np.uint64(m + s * NUM_ACTIONS + d)] = (bits >> d) & 1


@nb.njit(parallel=True, cache=True)
def observe_all(cells, pos, x0, y0, radius, nbits, n_state_choices, obs, mask, legal):
    """Every module of every world: ``obs`` (B, N, C, k, k) int8, ``mask`` (B, N, 9S) int8,
    ``legal`` (B, N) int64 9-bit legal-move masks."""
    for b in nb.prange(pos.shape[0]):
        observe_world(cells, pos, x0, y0, b, radius, nbits, n_state_choices, obs, mask, legal)


@nb.njit(cache=True)
def observe_all_serial(cells, pos, x0, y0, radius, nbits, n_state_choices, obs, mask, legal):
    """:func:`observe_all` on the calling thread (small batches: no thread-team start-up)."""
    for b in range(pos.shape[0]):
        observe_world(cells, pos, x0, y0, b, radius, nbits, n_state_choices, obs, mask, legal)


@nb.njit(cache=True)
def observe_module(cells, pos, x0, y0, b, i, radius, nbits, n_state_choices, obs, mask):
    """One module (the AEC view's turn); returns its 9-bit legal mask."""
    return observe_one(cells, pos, x0, y0, b, i, radius, nbits, obs, mask, n_state_choices)


@nb.njit(parallel=True, cache=True)
def _one_hot_kernel(categories, nbits, out):
    side_r = categories.shape[1]
    side_c = categories.shape[2]
    for m in nb.prange(categories.shape[0]):
        out[m] = 0
        for row in range(side_r):
            for col in range(side_c):
                _encode(categories[m, row, col], out[m], row, col, nbits)


def one_hot(categories: np.ndarray, num_states: int = 1) -> np.ndarray:
    """(..., k, k) uint8 cell categories -> (..., C, k, k) int8 observation channels."""
    cats = np.asarray(categories)
    if cats.ndim < 2:
        raise ValueError(f"categories must have shape (..., k, k), got {cats.shape}")
    if cats.size and int(cats.max()) >= MODULE + num_states:
        raise ValueError(
            f"category {int(cats.max())} is beyond MODULE + num_states - 1 = {MODULE + num_states - 1}"
        )
    lead, (h, w) = cats.shape[:-2], cats.shape[-2:]
    flat = np.ascontiguousarray(cats.reshape(-1, h, w), dtype=np.uint8)
    out = np.empty((flat.shape[0], num_channels(num_states), h, w), dtype=np.int8)
    _one_hot_kernel(flat, state_bits(num_states), out)
    return out.reshape(*lead, out.shape[1], h, w)


def categories_from_observation(observation: np.ndarray, num_states: int = 1) -> np.ndarray:
    """Inverse of :func:`one_hot`: (..., C, k, k) channels -> (..., k, k) uint8 categories."""
    obs = np.asarray(observation)
    c = num_channels(num_states)
    if obs.ndim < 3 or obs.shape[-3] != c:
        raise ValueError(
            f"observation must have shape (..., {c}, k, k) for {num_states} states, got {obs.shape}"
        )
    channel_axis = obs.ndim - 3
    module = np.take(obs, CH_MODULE, axis=channel_axis).astype(np.uint8)
    obstacle = np.take(obs, CH_OBSTACLE, axis=channel_axis).astype(np.uint8)
    state = np.zeros_like(module)
    for j in range(state_bits(num_states)):
        state |= np.take(obs, BASE_CHANNELS + j, axis=channel_axis).astype(np.uint8) << j
    return (module * (MODULE + state) + obstacle * OBSTACLE).astype(np.uint8)


def legal_bits_from_mask(action_mask: np.ndarray) -> np.ndarray:
    """(..., 9S) int8 action masks -> (...) int64 9-bit legal-move masks (as policies take them)."""
    m = np.asarray(action_mask)[..., :NUM_ACTIONS].astype(np.int64)
    return (m << np.arange(NUM_ACTIONS, dtype=np.int64)).sum(axis=-1)
