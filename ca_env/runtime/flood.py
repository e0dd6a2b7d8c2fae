"""The sense flood of one turn, computed in one compiled step (``RunConfig.flood="collapsed"``).

A module's turn starts by flooding ``SENSE`` over face links inside its window (plus a relay
margin) and collecting the ``REPORT`` s relayed back before a time-out (``module.py``). Run hop
by hop (``flood="hops"``) that is about 150 events per turn and most of a run's time. Here the
same messages are sampled: each module forwards once, on the first ``SENSE`` to reach it, to its
face neighbours other than the sender and the origin; every hop has its own exponential delay
and loss draw; a report comes back over as many hops as its ``SENSE`` took, each delayed and
possibly lost, and counts if it arrives before the time-out. First arrivals are Dijkstra over
the sampled delays. Paths and reports are read from the lattice as it is when the flood starts
rather than a few delays later (the lock step re-reads each locked module's own word, so a stale
report can cost a turn, never a wrong move).
"""

from __future__ import annotations

import numba as nb
import numpy as np

_FACES_X = np.array([0, 1, 0, -1], dtype=np.int64)
_FACES_Y = np.array([1, 0, -1, 0], dtype=np.int64)


@nb.njit(cache=True)
def _flood(
    grid: np.ndarray,
    gx0: int,
    gy0: int,
    ox: int,
    oy: int,
    origin: int,
    crashed: np.ndarray,
    wx: int,
    wy: int,
    margin: int,
    deadline: float,
    mean: float,
    loss: float,
    expo: np.ndarray,
    ei: int,
    unif: np.ndarray,
    ui: int,
    out_ids: np.ndarray,
    out_depth: np.ndarray,
) -> tuple[int, int, int, int, int, int]:
    """Reports (ids, depths) written to ``out_*``; returns (reports, SENSE hops, REPORT hops,
    lost hops, next exponential index, next uniform index)."""
    rx = wx + margin
    ry = wy + margin
    side = 2 * rx + 1
    cells = side * (2 * ry + 1)
    arrival = np.full(cells, np.inf)
    depth = np.zeros(cells, dtype=np.int64)
    sender = np.full(cells, -1, dtype=np.int64)
    done = np.zeros(cells, dtype=np.bool_)
    arrival[ry * side + rx] = 0.0
    reports = sent = returned = lost = 0
    while True:
        c = -1
        t = np.inf
        for k in range(cells):
            if not done[k] and arrival[k] < t:
                t = arrival[k]
                c = k
        if c < 0:
            break
        done[c] = True
        x = c % side - rx + ox
        y = c // side - ry + oy
        m = grid[y - gy0, x - gx0]
        if m != origin:
            if crashed[m]:  # a crashed module drops what it is sent
                continue
            if abs(x - ox) <= wx and abs(y - oy) <= wy:  # modules in the margin only relay
                d = depth[c]
                returned += d
                back = 0.0
                arrived = True
                for _ in range(d):
                    if loss > 0.0:
                        ui += 1
                        if unif[ui - 1] < loss:
                            lost += 1
                            arrived = False
                            break
                    back += expo[ei] * mean
                    ei += 1
                if arrived and t + back <= deadline:
                    out_ids[reports] = m
                    out_depth[reports] = d
                    reports += 1
        for f in range(4):
            nx = x + _FACES_X[f]
            ny = y + _FACES_Y[f]
            if abs(nx - ox) > rx or abs(ny - oy) > ry:
                continue
            n = grid[ny - gy0, nx - gx0]
            if n < 0 or n == sender[c] or n == origin:
                continue
            sent += 1
            if loss > 0.0:
                ui += 1
                if unif[ui - 1] < loss:
                    lost += 1
                    continue
            k = (ny - oy + ry) * side + (nx - ox + rx)
            if not done[k]:
                arrive = t + expo[ei] * mean
                ei += 1
                if arrive < arrival[k]:
                    arrival[k] = arrive
                    depth[k] = depth[c] + 1
                    sender[k] = m
    return reports, sent, returned, lost, ei, ui


class Flood:
    """The compiled flood with its own seeded pools of exponential and uniform draws."""

    POOL = 1 << 16

    def __init__(self, seed: int, window: tuple[int, int], margin: int, modules: int) -> None:
        self._gen = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, 17])))
        self.wx, self.wy = window
        self.margin = margin
        cells = (2 * (self.wx + margin) + 1) * (2 * (self.wy + margin) + 1)
        self._need = cells * (4 + cells)  # draws one flood can take at most
        self._expo = self._gen.standard_exponential(max(self.POOL, self._need))
        self._unif = self._gen.random(max(self.POOL, self._need))
        self._ei = self._ui = 0
        self.ids = np.empty(cells, dtype=np.int64)
        self.depths = np.empty(cells, dtype=np.int64)
        self.crashed = np.zeros(modules, dtype=np.bool_)

    def run(
        self, physics, origin: int, deadline: float, mean: float, loss: float
    ) -> tuple[int, int, int, int]:
        """Flood from ``origin``: (reports in ``ids``/``depths``, SENSE hops, REPORT hops, lost)."""
        if self._ei + self._need > len(self._expo):
            self._expo = self._gen.standard_exponential(len(self._expo))
            self._ei = 0
        if self._ui + self._need > len(self._unif):
            self._unif = self._gen.random(len(self._unif))
            self._ui = 0
        x, y = physics.pos[origin]
        n, sent, returned, lost, self._ei, self._ui = _flood(
            physics.grid,
            physics.grid_x0,
            physics.grid_y0,
            x,
            y,
            origin,
            self.crashed,
            self.wx,
            self.wy,
            self.margin,
            deadline,
            mean,
            loss,
            self._expo,
            self._ei,
            self._unif,
            self._ui,
            self.ids,
            self.depths,
        )
        return n, sent, returned, lost
