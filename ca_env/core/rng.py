"""xoshiro256** random streams, one per world, identical in compiled and pure-Python code.

The fast core and the reference simulator must draw the same schedule from the same seed,
so the generator is written out here rather than borrowed from numpy (whose streams can't be
advanced inside numba kernels in a reproducible, per-world way).
"""

from __future__ import annotations

from collections.abc import Sequence

import numba as nb
import numpy as np

MASK64 = (1 << 64) - 1


def _splitmix64(x: int) -> tuple[int, int]:
    x = (x + 0x9E3779B97F4A7C15) & MASK64
    z = x
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return x, z ^ (z >> 31)


def seed_states(seed: int, count: int) -> np.ndarray:
    """(count, 4) uint64 xoshiro states: world b gets a stream derived from (seed, b)."""
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    out = np.empty((count, 4), dtype=np.uint64)
    for b in range(count):
        x = (seed * 0x100000001B3 + b * 0xD1B54A32D192ED03) & MASK64
        for k in range(4):
            x, z = _splitmix64(x)
            out[b, k] = z
    return out


def seed_states_each(seeds: Sequence[int]) -> np.ndarray:
    """(len(seeds), 4) uint64 states: row b is world 0's stream of ``seed_states(seeds[b], ...)``,
    so a batch of one world per seed plays each seed exactly as a single-world run would."""
    if len(seeds) == 0:
        raise ValueError("seeds must not be empty")
    return np.concatenate([seed_states(int(s), 1) for s in seeds])


class PyRng:
    """Pure-Python twin of the compiled generator (used by the reference simulator)."""

    def __init__(self, state: np.ndarray) -> None:
        self.s = [int(v) for v in state]

    def next(self) -> int:
        s = self.s
        result = (((s[1] * 5) & MASK64) << 7 | ((s[1] * 5) & MASK64) >> 57) & MASK64
        result = (result * 9) & MASK64
        t = (s[1] << 17) & MASK64
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = ((s[3] << 45) | (s[3] >> 19)) & MASK64
        return result

    def bounded(self, n: int) -> int:
        """Uniform-enough integer in [0, n) (Lemire's multiply-shift on 32 bits)."""
        return ((self.next() >> 32) * n) >> 32

    def permutation(self, n: int) -> list[int]:
        order = list(range(n))
        for i in range(n - 1, 0, -1):
            j = self.bounded(i + 1)
            order[i], order[j] = order[j], order[i]
        return order


@nb.njit(inline="always", cache=True)
def _rotl(x, k):
    return (x << np.uint64(k)) | (x >> np.uint64(64 - k))


@nb.njit(cache=True)
def rng_next(s):
    """Advance the (4,) uint64 state ``s`` in place and return the next 64-bit output."""
    s1 = s[1]
    result = _rotl(s1 * np.uint64(5), 7) * np.uint64(9)
    t = s1 << np.uint64(17)
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = _rotl(s[3], 45)
    return result


@nb.njit(cache=True)
def rng_bounded(s, n):
    """Integer in [0, n) from state ``s``; same formula as PyRng.bounded."""
    return np.int64(((rng_next(s) >> np.uint64(32)) * np.uint64(n)) >> np.uint64(32))


@nb.njit(cache=True)
def rng_permute(s, order):
    """Fisher-Yates shuffle of ``order`` (already filled) in place; same draws as PyRng.

    :func:`rng_next` written out on locals: the state stays in registers for the whole
    shuffle instead of going through memory at every draw (the shuffle is a large part of a
    round of a mostly idle robot)."""
    n = order.shape[0]
    s0 = s[0]
    s1 = s[1]
    s2 = s[2]
    s3 = s[3]
    for i in range(n - 1, 0, -1):
        result = _rotl(s1 * np.uint64(5), 7) * np.uint64(9)
        t = s1 << np.uint64(17)
        s2 ^= s0
        s3 ^= s1
        s1 ^= s2
        s0 ^= s3
        s2 ^= t
        s3 = _rotl(s3, 45)
        j = np.int64(((result >> np.uint64(32)) * np.uint64(i + 1)) >> np.uint64(32))
        tmp = order[i]
        order[i] = order[j]
        order[j] = tmp
    s[0] = s0
    s[1] = s1
    s[2] = s2
    s[3] = s3
