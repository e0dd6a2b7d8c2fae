"""The batched lattice state: B independent worlds, each a robot of N modules on one terrain.

Each world keeps a window of the infinite lattice around its robot. When the robot nears an
edge the window is re-centred (redrawn from the terrain), and grown only if the robot itself
got wider than the window, so a robot walking east for ever costs the same per round.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ca_env.core import kernels as K
from ca_env.core.geometry import MAX_STATES, MODULE
from ca_env.core.limits import check_bytes
from ca_env.core.rng import seed_states, seed_states_each
from ca_env.core.terrain import Terrain, parse_terrain

MAX_MODULES = 1_000_000

#: the support rules a world can run under (``kernels.S_SUPPORT``): "none", the paper's model
#: (no gravity: a robot may leave the ground), and "ground" (a move that would leave no module
#: touching the floor or an obstacle is refused)
SUPPORTS = {"none": K.SUPPORT_NONE, "ground": K.SUPPORT_GROUND}


def check_support(support: str) -> int:
    """The kernel code of a support rule, or a ValueError naming the choices."""
    try:
        return SUPPORTS[support]
    except (KeyError, TypeError):
        raise ValueError(
            f"support must be one of {', '.join(map(repr, SUPPORTS))}, got {support!r}"
        ) from None


class ShapeError(ValueError):
    """An impossible robot shape or start position."""


@dataclass(frozen=True)
class Shape:
    """A robot that starts as a W x H block (D layers deep) with its south-west module at (0, 0)."""

    width: int
    height: int
    depth: int = 1

    @property
    def modules(self) -> int:
        return self.width * self.height * self.depth

    def __str__(self) -> str:
        return f"{self.width}x{self.height}" + (f"x{self.depth}" if self.depth > 1 else "")


def parse_shape(spec: str | Shape | tuple[int, ...]) -> Shape:
    """``"10x5"`` or ``"10x5x5"`` (width x height x layers) -> Shape, with clear errors."""
    if isinstance(spec, Shape):
        shape = spec
    elif isinstance(spec, tuple):
        shape = Shape(*spec)
    else:
        m = re.fullmatch(r"\s*(\d+)x(\d+)(?:x(\d+))?\s*", str(spec))
        if not m:
            raise ShapeError(f"shape {spec!r} must read WxH or WxHxD, e.g. 10x5 or 10x5x5")
        shape = Shape(int(m[1]), int(m[2]), int(m[3] or 1))
    for name, value in (("width", shape.width), ("height", shape.height), ("depth", shape.depth)):
        if value < 1:
            raise ShapeError(f"shape {spec!r}: {name} must be at least 1, got {value}")
    if shape.modules > MAX_MODULES:
        raise ShapeError(f"shape {spec!r} has {shape.modules} modules; at most {MAX_MODULES} are supported")
    return shape


def initial_positions(shape: Shape) -> np.ndarray:
    """(N, 3) int64 positions; module id = z*W*H + y*W + x."""
    z, y, x = np.meshgrid(
        np.arange(shape.depth), np.arange(shape.height), np.arange(shape.width), indexing="ij"
    )
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1).astype(np.int64)


@dataclass
class WorldBatch:
    """All lattice state of B worlds; every array has the batch axis first."""

    shape: Shape
    terrain: Terrain
    cells: np.ndarray  # (B, D, Hg, Wg) uint8 category per window cell
    pos: np.ndarray  # (B, N, 3) int64 world (x, y, z) per module
    state: np.ndarray  # (B, N) uint8 module state
    x0: np.ndarray  # (B,) int64 world x of window column 0
    y0: int  # world y of window row 0 (same for all worlds)
    rng: np.ndarray  # (B, 4) uint64 scheduler random streams
    stats: np.ndarray  # (B, NUM_STATS) int64 counters (kernels.S_*)
    start_sum_x: np.ndarray  # (B,) int64 sum of module x at reset
    radius_x: int  # neighbourhood half-width the window keeps free around the robot
    radius_y: int
    tmap: np.ndarray = field(repr=False)  # (Ht, Wt) uint8 terrain map for window redraws

    @classmethod
    def create(
        cls,
        shape: str | Shape,
        terrain: str | Terrain = "flat",
        batch: int = 1,
        seed: int = 0,
        radius: tuple[int, int] = (2, 2),
        initial_state: int = 0,
        seeds: Sequence[int] | None = None,
        support: str = "none",
    ) -> WorldBatch:
        """B copies of the start configuration, each with its own random stream.

        ``support`` is the world's support rule (:data:`SUPPORTS`), kept in its stats row.

        World b's stream comes from (seed, b); with ``seeds`` (then ``batch = len(seeds)``) it is
        instead the stream a one-world batch seeded ``seeds[b]`` gets, so one batch can play
        several seeds exactly as separate runs would (the benchmark's batched path)."""
        if seeds is not None:
            batch = len(seeds)
        support_code = check_support(support)
        shape = parse_shape(shape)
        terrain = parse_terrain(terrain) if isinstance(terrain, str) else terrain
        if batch < 1:
            raise ValueError(f"batch must be at least 1, got {batch}")
        if not 0 <= initial_state < MAX_STATES:
            raise ValueError(f"initial_state must be in [0, {MAX_STATES}), got {initial_state}")
        start = initial_positions(shape)
        blocked = terrain.obstacles(start[:, 0], start[:, 1])
        if blocked.any():
            x, y, _ = start[np.argmax(blocked)]
            raise ShapeError(f"robot {shape} overlaps terrain {terrain.spec!r} at ({x}, {y})")
        rx, ry = radius
        margin = max(rx, ry) + 2
        width = _round_up(max(32, shape.width + 2 * margin + 16), 8)
        y0 = terrain.y_min - ry
        height = (max(terrain.y_top, 0) - y0) + shape.height + 2 * margin + 4
        check_bytes(
            batch * (shape.depth * height * width + 33 * shape.modules) + terrain.solid.size,
            f"{batch} world(s) of a {shape} robot on {terrain.spec!r}",
        )
        world = cls(
            shape=shape,
            terrain=terrain,
            cells=np.zeros((batch, shape.depth, height, width), dtype=np.uint8),
            pos=np.broadcast_to(start, (batch, *start.shape)).copy(),
            state=np.full((batch, shape.modules), initial_state, dtype=np.uint8),
            x0=np.full(batch, (shape.width - 1) // 2 - width // 2, dtype=np.int64),
            y0=y0,
            rng=seed_states(seed, batch) if seeds is None else seed_states_each(seeds),
            stats=np.zeros((batch, K.NUM_STATS), dtype=np.int64),
            start_sum_x=np.full(batch, int(start[:, 0].sum()), dtype=np.int64),
            radius_x=rx,
            radius_y=ry,
            tmap=np.ascontiguousarray(terrain.solid, dtype=np.uint8),
        )
        world.stats[:, K.S_SUM_X] = world.start_sum_x
        world.stats[:, K.S_DEADLOCK] = -1
        world.stats[:, K.S_SPLIT] = -1
        world.stats[:, K.S_COMPONENTS] = 1
        world.stats[:, K.S_LARGEST] = shape.modules
        world.stats[:, K.S_SUPPORT] = support_code
        world.stats[:, K.S_FIRST_AIRBORNE] = -1
        world.stats[:, K.S_LIVELOCK] = -1
        world.stats[:, K.S_MIN_X] = start[:, 0].min()
        world.stats[:, K.S_MAX_X] = start[:, 0].max()
        world.stats[:, K.S_MIN_Y] = start[:, 1].min()
        world.stats[:, K.S_MAX_Y] = start[:, 1].max()
        world.redraw()
        world.stats[:, K.S_TOUCHING] = world.touching()
        return world

    @property
    def batch(self) -> int:
        return self.pos.shape[0]

    @property
    def modules(self) -> int:
        return self.pos.shape[1]

    def redraw(self) -> None:
        """Rebuild every window from the terrain and the module positions."""
        for b in range(self.batch):
            K.fill_window(
                self.cells,
                self.pos,
                self.state,
                self.x0,
                self.y0,
                b,
                self.tmap,
                self.terrain.x_min,
                self.terrain.y_min,
            )

    def handle_growth(self) -> bool:
        """Grow the windows of worlds that asked for it; True if any did."""
        status = self.stats[:, K.S_STATUS]
        if not status.any():
            return False
        _, depth, height, width = self.cells.shape
        if (status == K.STATUS_GROW_X).any():
            width *= 2
        if (status == K.STATUS_GROW_Y).any():
            height += max(8, height // 2)
        check_bytes(
            self.batch * depth * height * width,
            f"growing the windows of {self.batch} world(s) to {height}x{width}",
        )
        self.cells = np.zeros((self.batch, depth, height, width), dtype=np.uint8)
        self.x0 = (self.pos[:, :, 0].min(axis=1) + self.pos[:, :, 0].max(axis=1)) // 2 - width // 2
        self.stats[:, K.S_STATUS] = K.STATUS_OK
        self.redraw()
        return True

    def legal_masks(self) -> np.ndarray:
        """(B, N) int64: bit d set when direction d is a legal move (bit 0, stay, always)."""
        out = np.empty((self.batch, self.modules), dtype=np.int64)
        K.legal_masks(self.cells, self.pos, self.x0, self.y0, out)
        return out

    def components(self) -> np.ndarray:
        """(B, 2) int64: number of face-connected pieces and size of the largest, per world."""
        out = np.empty((self.batch, 2), dtype=np.int64)
        K.count_components(self.cells, self.pos, self.x0, self.y0, out)
        return out

    def touching(self) -> np.ndarray:
        """(B,) int64: modules touching the terrain (a face neighbour is floor or obstacle)."""
        out = np.empty(self.batch, dtype=np.int64)
        K.count_touching(self.cells, self.pos, self.x0, self.y0, out)
        return out

    def centroid_x(self) -> np.ndarray:
        """(B,) float64 mean module x."""
        return self.stats[:, K.S_SUM_X] / self.modules

    def occupancy(self, b: int = 0) -> set[tuple[int, int, int]]:
        """World b's occupied cells (for tests and debugging; not for hot paths)."""
        return {(int(p[0]), int(p[1]), int(p[2])) for p in self.pos[b]}

    def copy(self) -> WorldBatch:
        return WorldBatch(
            shape=self.shape,
            terrain=self.terrain,
            cells=self.cells.copy(),
            pos=self.pos.copy(),
            state=self.state.copy(),
            x0=self.x0.copy(),
            y0=self.y0,
            rng=self.rng.copy(),
            stats=self.stats.copy(),
            start_sum_x=self.start_sum_x.copy(),
            radius_x=self.radius_x,
            radius_y=self.radius_y,
            tmap=self.tmap,
        )

    def check_invariants(self) -> None:
        """Raise AssertionError if the window disagrees with the positions (debug aid)."""
        for b in range(self.batch):
            occ = self.occupancy(b)
            assert len(occ) == self.modules, "two modules share a cell"
            xs, ys = self.pos[b, :, 0], self.pos[b, :, 1]
            assert not self.terrain.obstacles(xs, ys).any(), "a module is inside an obstacle"
            gx, gy = xs - self.x0[b], ys - self.y0
            cats = self.cells[b, self.pos[b, :, 2], gy, gx]
            assert (cats == MODULE + self.state[b]).all(), "window out of step with positions"
            assert int((self.cells[b] >= MODULE).sum()) == self.modules, "stray module cell in window"


def _round_up(n: int, k: int) -> int:
    return (n + k - 1) // k * k
