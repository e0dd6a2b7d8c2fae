"""The runtime's physics: the one arbiter of what a move does to the world.

Modules never read this lattice; they reach it only through local sensing (their own 8
surrounding cells) and through actuation (``move``), and ``move`` enforces the same legal
moves as the core (``tests/test_runtime.py`` checks it against ``ca_env.core.kernels``).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ca_env.core.geometry import DIRECTIONS, EMPTY, MODULE, OBSTACLE
from ca_env.core.terrain import Terrain

Cell = tuple[int, int]
STEP: tuple[tuple[int, int], ...] = tuple((int(dx), int(dy)) for dx, dy in DIRECTIONS)
FACES: tuple[Cell, ...] = ((0, 1), (1, 0), (0, -1), (-1, 0))
GRID_PAD = 16  # free cells kept round the robot in Physics.grid (a flood reaches at most ~8)
MOORE: tuple[Cell, ...] = tuple((dx, dy) for dy in (1, 0, -1) for dx in (-1, 0, 1) if (dx, dy) != (0, 0))


class Physics:
    """A 2D lattice of modules on a terrain: positions, states, legal moves, connectivity."""

    def __init__(self, terrain: Terrain, positions: list[Cell], states: list[int]) -> None:
        self.terrain = terrain
        self.pos = list(positions)  # module id -> (x, y)
        self.state = list(states)  # module id -> state
        self.at: dict[Cell, int] = {p: i for i, p in enumerate(self.pos)}  # (x, y) -> module id
        if len(self.at) != len(self.pos):
            raise ValueError("two modules share a cell")
        self._solid: dict[Cell, bool] = {}  # memo of terrain.is_obstacle (the terrain is static)
        self._sensed: dict[int, tuple[int, ...]] = {}  # memo of sense(), dropped round each move
        self.dead: set[int] = set()  # modules that lost power (a crash): they never move again
        # the same occupancy as ``at``, as an array for the compiled sense flood (runtime.flood):
        # grid[y - grid_y0, x - grid_x0] is the module id there or -1, with GRID_PAD cells of room
        self.grid = np.empty((0, 0), dtype=np.int64)
        self.grid_x0 = self.grid_y0 = 0
        self._regrid()
        self.moves = 0
        self.rejected = 0
        self.state_changes = 0

    @classmethod
    def block(cls, terrain: Terrain, width: int, height: int, initial_state: int) -> Physics:
        """The core's start block: id = y*W + x, south-west module at (0, 0)."""
        positions = [(x, y) for y in range(height) for x in range(width)]
        return cls(terrain, positions, [initial_state] * len(positions))

    def category(self, x: int, y: int) -> int:
        m = self.at.get((x, y))
        if m is not None:
            return MODULE + self.state[m]
        solid = self._solid.get((x, y))
        if solid is None:
            solid = self._solid[(x, y)] = bool(self.terrain.is_obstacle(x, y))
        return OBSTACLE if solid else EMPTY

    def sense(self, module: int) -> tuple[int, ...]:
        """What a module's own sensors see: the categories of its 8 surrounding cells (MOORE order),
        reduced to empty / obstacle / module (sensors see bodies, not states), then who is docked
        on each of its 4 face connectors (FACES order, -1 for none), then whether each docked
        neighbour is powered (1, 0 for a dead one, -1 for none): 16 numbers. The last four are
        the connector's own line, a local electrical signal, not a message: it is neither lost
        nor late, so a crash is known to the modules docked to the dead one without a time-out."""
        memo = self._sensed.get(module)
        if memo is not None:
            return memo
        x, y = self.pos[module]
        out = []
        for dx, dy in MOORE:
            c = self.category(x + dx, y + dy)
            out.append(MODULE if c >= MODULE else c)
        docked = [self.at.get((x + dx, y + dy), -1) for dx, dy in FACES]
        out += docked
        out += [-1 if n < 0 else int(n not in self.dead) for n in docked]
        memo = self._sensed[module] = tuple(out)
        return memo

    def legal(self, module: int, d: int) -> bool:
        """The three motion primitives of rules.md, read literally (as tests/reference_sim.py)."""
        if d == 0:
            return True
        x, y = self.pos[module]
        dx, dy = STEP[d]

        def mod(ax: int, ay: int) -> bool:
            return self.category(x + ax, y + ay) >= MODULE

        def empty(ax: int, ay: int) -> bool:
            return self.category(x + ax, y + ay) == EMPTY

        if not empty(dx, dy):
            return False
        if dx == 0 or dy == 0:
            perp = ((1, 0), (-1, 0)) if dx == 0 else ((0, 1), (0, -1))
            return any(mod(nx, ny) and mod(dx + nx, dy + ny) for nx, ny in perp)
        return (mod(dx, 0) and empty(0, dy)) or (mod(0, dy) and empty(dx, 0))

    def pivots(self, module: int, d: int) -> list[int]:
        """Modules that can actuate corner move ``d`` of ``module`` (pivot at p+a, p+b empty)."""
        x, y = self.pos[module]
        dx, dy = STEP[d]
        out = []
        for (ax, ay), (bx, by) in (((dx, 0), (0, dy)), ((0, dy), (dx, 0))):
            m = self.at.get((x + ax, y + ay))
            if m is not None and self.category(x + bx, y + by) == EMPTY:
                out.append(m)
        return out

    def move(self, module: int, d: int, actuator: int | None = None) -> bool:
        """Apply move ``d`` if legal (and, for a corner move, if ``actuator`` is a pivot)."""
        if not self.legal(module, d):
            self.rejected += 1
            return False
        dx, dy = STEP[d]
        if dx and dy and actuator is not None and actuator not in self.pivots(module, d):
            self.rejected += 1
            return False
        x, y = self.pos[module]
        del self.at[(x, y)]
        self.pos[module] = (x + dx, y + dy)
        self.at[self.pos[module]] = module
        self._forget_sensing(x, y)
        self._forget_sensing(x + dx, y + dy)
        nx, ny = x + dx - self.grid_x0, y + dy - self.grid_y0
        rows, cols = self.grid.shape
        if min(nx, ny, cols - 1 - nx, rows - 1 - ny) < GRID_PAD // 2:
            self._regrid()
        else:
            self.grid[y - self.grid_y0, x - self.grid_x0] = -1
            self.grid[ny, nx] = module
        self.moves += 1
        return True

    def _regrid(self) -> None:
        xs = [x for x, _ in self.pos]
        ys = [y for _, y in self.pos]
        self.grid_x0, self.grid_y0 = min(xs) - GRID_PAD, min(ys) - GRID_PAD
        self.grid = np.full(
            (max(ys) - self.grid_y0 + GRID_PAD + 1, max(xs) - self.grid_x0 + GRID_PAD + 1), -1
        )
        for i, (x, y) in enumerate(self.pos):
            self.grid[y - self.grid_y0, x - self.grid_x0] = i

    def _forget_sensing(self, x: int, y: int) -> None:
        """A body came or went at (x, y): the modules round it and on it sense something new."""
        sensed = self._sensed
        sensed.pop(self.at.get((x, y), -1), None)
        for dx, dy in MOORE:
            m = self.at.get((x + dx, y + dy))
            if m is not None:
                sensed.pop(m, None)

    def kill(self, module: int) -> None:
        """``module`` loses power: its body stays, its docked neighbours' connectors say so."""
        self.dead.add(module)
        x, y = self.pos[module]
        self._forget_sensing(x, y)

    def set_state(self, module: int, s: int) -> None:
        self.state[module] = s
        self.state_changes += 1

    def components(self, members: list[int] | None = None) -> int:
        """Face-connected pieces among ``members`` (every module by default)."""
        ids = range(len(self.pos)) if members is None else members
        todo = {self.pos[i] for i in ids}
        pieces = 0
        while todo:
            pieces += 1
            queue = deque([todo.pop()])
            while queue:
                x, y = queue.popleft()
                for fx, fy in FACES:
                    n = (x + fx, y + fy)
                    if n in todo:
                        todo.remove(n)
                        queue.append(n)
        return pieces
