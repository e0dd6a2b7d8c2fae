"""Decisions remembered per neighbourhood, in a table compiled code can read.

A policy marked ``pure`` (and deterministic) decides from the module's neighbourhood alone, so
its answer for a window can be kept and reused. The key of a window is its cells' categories,
row by row, then its 9-bit legal mask in two bytes (:func:`window_key` writes it straight from
the lattice); the table is open addressing over those byte strings (FNV-1a hash, linear
probing), so a compiled round looks a decision up without Python, and only windows never met
go back to the policy.

    keys    (C, K) uint8   K = (2r+1)**2 + 2; C a power of two
    values  (C, 3) int64   move, new state (-1 keeps), rule (-1 none); move -1 marks a free slot
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ca_env.core import kernels as K

_FNV_OFFSET = np.uint64(14695981039346656037)
_FNV_PRIME = np.uint64(1099511628211)


@nb.njit(cache=True, inline="always")
def window_key(cells, pos, x0, y0, b, i, radius, key):
    """Write the key of module i's window in world b (categories row by row, legal mask last)."""
    z = pos[b, i, 2]
    gx = pos[b, i, 0] - x0[b]
    gy = pos[b, i, 1] - y0
    side = 2 * radius + 1
    j = 0
    for row in range(side):
        for col in range(side):
            key[j] = cells[b, z, gy + row - radius, gx + col - radius] & 0x7F
            j += 1
    legal = K.ring_legal_mask(cells, b, z, gx, gy)  # legal_mask's value, by one table lookup
    key[j] = legal & 0xFF
    key[j + 1] = legal >> 8


@nb.njit(cache=True)
def memo_find(keys, values, key):
    """The slot holding ``key``, or ``-1 - s`` where s is the free slot it would take."""
    h = _FNV_OFFSET
    for j in range(key.shape[0]):
        h = (h ^ np.uint64(key[j])) * _FNV_PRIME
    mask = keys.shape[0] - 1
    s = np.int64(h & np.uint64(mask))
    while True:
        if values[s, 0] < 0:
            return -1 - s
        same = True
        for j in range(key.shape[0]):
            if keys[s, j] != key[j]:
                same = False
                break
        if same:
            return s
        s = (s + 1) & mask


@nb.njit(cache=True)
def _insert(keys, values, new_keys, new_values):
    added = 0
    for m in range(new_keys.shape[0]):
        s = memo_find(keys, values, new_keys[m])
        if s < 0:
            s = -1 - s
            keys[s] = new_keys[m]
            values[s] = new_values[m]
            added += 1
    return added


@nb.njit(cache=True)
def _find_many(keys, values, queries, out):
    """``out[m]`` = the values for ``queries[m]``; returns a mask of the queries found."""
    found = np.zeros(queries.shape[0], dtype=np.bool_)
    for m in range(queries.shape[0]):
        s = memo_find(keys, values, queries[m])
        if s >= 0:
            out[m] = values[s]
            found[m] = True
    return found


def window_keys(obs: np.ndarray, legal: np.ndarray) -> np.ndarray:
    """(M, K) uint8 keys of gathered windows ``obs`` (M, 2r+1, 2r+1) with legal masks (M,)."""
    m = len(legal)
    legal = np.asarray(legal, dtype=np.int64)
    low = (legal & 0xFF).astype(np.uint8)[:, None]
    high = (legal >> 8).astype(np.uint8)[:, None]
    return np.ascontiguousarray(np.concatenate([obs.reshape(m, -1), low, high], axis=1))


def split_keys(keys: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """The windows (M, 2r+1, 2r+1) uint8 and legal masks (M,) int64 that ``keys`` encode."""
    side = 2 * radius + 1
    obs = np.ascontiguousarray(keys[:, : side * side]).reshape(len(keys), side, side)
    legal = keys[:, side * side].astype(np.int64) | (keys[:, side * side + 1].astype(np.int64) << 8)
    return obs, legal


def unique_rows(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows of a (M, K) uint8 array (any order) and where each first occurs."""
    if len(keys) <= 1:
        return keys, np.arange(len(keys))
    flat = np.ascontiguousarray(keys).view(np.dtype((np.void, keys.shape[1]))).ravel()
    first = np.unique(flat, return_index=True)[1]
    return keys[first], first


class DecisionMemo:
    """The remembered decisions of one policy, for windows of range ``radius``."""

    def __init__(self, radius: int, capacity: int = 1024) -> None:
        self.radius = radius
        self.key_size = (2 * radius + 1) ** 2 + 2
        self.size = 0
        self.keys, self.values = self._empty(max(16, 1 << (capacity - 1).bit_length()))

    def _empty(self, capacity: int) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((capacity, self.key_size), dtype=np.uint8), np.full((capacity, 3), -1, dtype=np.int64)

    def __len__(self) -> int:
        return self.size

    def insert(self, keys: np.ndarray, values: np.ndarray) -> None:
        """Remember ``values[m]`` (move, new state, rule) for ``keys[m]`` (a key already known keeps
        its value); the table doubles to stay at most half full."""
        need = self.size + len(keys)
        if 2 * need > len(self.keys):
            capacity = len(self.keys)
            while 2 * need > capacity:
                capacity *= 2
            used = self.values[:, 0] >= 0
            old_keys, old_values = self.keys[used], self.values[used]
            self.keys, self.values = self._empty(capacity)
            _insert(self.keys, self.values, old_keys, old_values)
        self.size += int(
            _insert(
                self.keys,
                self.values,
                np.ascontiguousarray(keys),
                np.ascontiguousarray(values, dtype=np.int64),
            )
        )

    def find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) values for ``keys`` (rows of -1 where unknown) and the mask of those known."""
        out = np.full((len(keys), 3), -1, dtype=np.int64)
        found = _find_many(self.keys, self.values, np.ascontiguousarray(keys), out)
        return out, found


__all__ = ["DecisionMemo", "memo_find", "split_keys", "unique_rows", "window_key", "window_keys"]
