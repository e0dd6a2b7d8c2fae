"""The RL step over the batched core: B worlds, every module choosing a move each round.

Every env view (the PettingZoo ParallelEnv, the AEC view, the SB3 VecEnv) is a thin adapter
over :class:`LatticeBatch`, so they share observations, rewards and episode ends exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from ca_env.core import kernels as K
from ca_env.core.geometry import NUM_ACTIONS
from ca_env.core.rng import rng_permute
from ca_env.core.world import Shape, WorldBatch, initial_positions, parse_shape
from ca_env.envs.observe import _observe_one, num_channels, observe_all, observe_all_serial, state_bits
from ca_env.terrain import Terrain, parse_terrain

#: schedulers the env views support (the order in which a round's chosen actions run)
ENV_SCHEDULERS = ("round-robin",)


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines an env variant (the kwargs of ``ca_env.make``)."""

    shape: str = "10x5"  # robot start block WxH or WxHxD (D stacked layers)
    terrain: str = "flat"  # terrain spec (ca_env.terrain), e.g. "step:x=20,h=3"
    scheduler: str = "round-robin"  # execution order of a round: fresh random permutation per world
    obs_range: int = 2  # Chebyshev range r of the observed Moore neighbourhood (2r+1 square)
    num_states: int = 1  # module states; >1 makes the action (move, new state): Discrete(9 * S)
    progress_weight: float = 1.0  # reward per cell of eastward centroid displacement
    split_penalty: float = 1.0  # reward -= split_penalty * (components - 1) after every round
    terminate_on_split: bool = False  # end the episode as soon as the robot is in several pieces
    check_connectivity: bool = True  # count components every round (needed by the two above)

    def validated(self) -> EnvConfig:
        parse_shape(self.shape)
        if not isinstance(self.terrain, Terrain):
            parse_terrain(self.terrain)
        if self.scheduler not in ENV_SCHEDULERS:
            raise ValueError(
                f"scheduler {self.scheduler!r} is not supported by the envs (one of {ENV_SCHEDULERS})"
            )
        if not isinstance(self.obs_range, int | np.integer) or not 1 <= self.obs_range <= 8:
            raise ValueError(f"obs_range must be an int in 1..8, got {self.obs_range!r}")
        if not 1 <= self.num_states <= 4:
            raise ValueError(f"num_states must be in 1..4, got {self.num_states!r}")
        if self.terminate_on_split and not self.check_connectivity:
            raise ValueError("terminate_on_split needs check_connectivity=True")
        return self

    @property
    def num_actions(self) -> int:
        return NUM_ACTIONS * self.num_states

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        side = 2 * self.obs_range + 1
        return (num_channels(self.num_states), side, side)


class LatticeBatch:
    """B worlds of one config, stepped together by arrays of actions.

    ``step(actions, legal)`` takes (B, N) int64 action indices chosen on the round's opening
    observations. An action that was masked out (illegal at the opening) is replaced by
    "stay" and counted in ``illegal``; a legal move that has become illegal by its turn in the
    random execution order is skipped by the kernel and counted in ``stats[:, S_SKIPPED]``.
    """

    def __init__(self, config: EnvConfig, batch: int = 1, seed: int = 0, parallel: bool = False) -> None:
        self.config = config.validated()
        #: run the kernels on numba's thread team (off by default: see LatticeVecEnv)
        self.parallel = bool(parallel)
        self.shape: Shape = parse_shape(config.shape)
        self.terrain: Terrain = (
            config.terrain if isinstance(config.terrain, Terrain) else parse_terrain(config.terrain)
        )
        self.batch = int(batch)
        self.nbits = state_bits(config.num_states)
        self.margin = max(2, config.obs_range)
        self._start = initial_positions(self.shape)
        self.reset(seed)

    # ----------------------------------------------------------------- episode control
    def reset(self, seed: int) -> None:
        """All worlds back to the start block; scheduler streams re-seeded from (seed, world)."""
        self.world = WorldBatch.create(
            self.shape, self.terrain, batch=self.batch, seed=seed, radius=(self.margin, self.margin)
        )
        self.illegal = np.zeros(self.batch, dtype=np.int64)  # masked-out actions this episode
        self.last_illegal = np.zeros(self.batch, dtype=np.int64)
        self.last_skipped = np.zeros(self.batch, dtype=np.int64)

    def reset_worlds(self, which: np.ndarray) -> None:
        """Restart the worlds flagged in ``which`` (B,) bool; their random streams continue."""
        w = self.world
        width = w.cells.shape[3]
        for b in np.flatnonzero(which):  # loop over finished worlds only, not modules
            w.pos[b] = self._start
            w.state[b] = 0
            w.x0[b] = (self.shape.width - 1) // 2 - width // 2
            w.stats[b] = 0
            w.stats[b, K.S_SUM_X] = w.start_sum_x[b]
            w.stats[b, K.S_DEADLOCK] = -1
            w.stats[b, K.S_SPLIT] = -1
            w.stats[b, K.S_COMPONENTS] = 1
            w.stats[b, K.S_LARGEST] = self.shape.modules
            K.fill_window(w.cells, w.pos, w.state, w.x0, w.y0, b, w.tmap, w.terrain.x_min, w.terrain.y_min)
            self.illegal[b] = 0
            self.last_illegal[b] = 0
            self.last_skipped[b] = 0

    # ----------------------------------------------------------------- observation
    def observe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fresh arrays: obs (B, N, C, k, k) int8, action masks (B, N, 9S) int8, legal bits (B, N)."""
        w, cfg = self.world, self.config
        b, n = w.batch, w.modules
        obs = np.empty((b, n, *cfg.obs_shape), dtype=np.int8)
        mask = np.empty((b, n, cfg.num_actions), dtype=np.int8)
        legal = np.empty((b, n), dtype=np.int64)
        (observe_all if self.parallel else observe_all_serial)(
            w.cells, w.pos, w.x0, w.y0, cfg.obs_range, self.nbits, cfg.num_states, obs, mask, legal
        )
        return obs, mask, legal

    # ----------------------------------------------------------------- dynamics
    def step(
        self, actions: np.ndarray, legal: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One round for every world, then the new observations, in one compiled call.

        ``actions`` (B, N) int64 already range-checked, ``legal`` the (B, N) bit masks they
        were chosen on. Returns (obs, masks, legal bits) as :meth:`observe` does, and rewards
        (B,) float64, terminated (B,) bool, components (B,) int64.
        """
        w, cfg = self.world, self.config
        b, n = w.batch, w.modules
        obs = np.empty((b, n, *cfg.obs_shape), dtype=np.int8)
        mask = np.empty((b, n, cfg.num_actions), dtype=np.int8)
        new_legal = np.empty((b, n), dtype=np.int64)
        self.last_illegal = np.empty(b, dtype=np.int64)
        before = np.empty((b, 2), dtype=np.int64)
        (round_and_observe if self.parallel else round_and_observe_serial)(
            w.cells, w.pos, w.state, w.x0, w.y0, w.rng, w.stats, _NO_LOG,
            np.ascontiguousarray(actions, dtype=np.int64), legal, cfg.num_states,
            w.tmap, w.terrain.x_min, w.terrain.y_min, w.radius_x, w.radius_y, cfg.check_connectivity,
            cfg.obs_range, self.nbits, obs, mask, new_legal, self.last_illegal, before,
        )  # fmt: skip
        if w.handle_growth():  # a window was reallocated: observe again (rare)
            obs, mask, new_legal = self.observe()
        self.illegal += self.last_illegal
        self.last_skipped = w.stats[:, K.S_SKIPPED] - before[:, 1]
        components = w.stats[:, K.S_COMPONENTS].copy()
        rewards = cfg.progress_weight * (w.stats[:, K.S_SUM_X] - before[:, 0]) / n
        if cfg.split_penalty:
            rewards = rewards - cfg.split_penalty * (components - 1)
        terminated = (components > 1) if cfg.terminate_on_split else np.zeros(b, dtype=bool)
        return obs, mask, new_legal, rewards, terminated, components

    # ----------------------------------------------------------------- metrics
    def rounds(self) -> np.ndarray:
        return self.world.stats[:, K.S_ROUNDS]

    def metrics(self, b: int) -> dict[str, float | int]:
        """World b's episode metrics, as the env views put them in ``infos``."""
        s = self.world.stats[b]
        rounds = int(s[K.S_ROUNDS])
        displacement = float(s[K.S_SUM_X] - self.world.start_sum_x[b]) / self.world.modules
        return {
            "round": rounds,
            "displacement": displacement,
            "velocity": displacement / rounds if rounds else 0.0,
            "components": int(s[K.S_COMPONENTS]),
            "largest_component": int(s[K.S_LARGEST]),
            "moves": int(s[K.S_MOVES]),
            "illegal_actions": int(self.last_illegal[b]),
            "skipped_moves": int(self.last_skipped[b]),
            "illegal_actions_total": int(self.illegal[b]),
            "skipped_moves_total": int(s[K.S_SKIPPED]),
        }

    def state_crop(self, b: int, width: int, height: int) -> np.ndarray:
        """(D, height, width) uint8 categories of world b: rows from the window's bottom row up,
        columns centred on the robot's centroid (cells outside the window drawn from the terrain)."""
        w = self.world
        centre = int(np.floor(w.stats[b, K.S_SUM_X] / w.modules))
        xs = centre - width // 2 + np.arange(width)
        ys = w.y0 + np.arange(height)
        out = np.empty((w.shape.depth, height, width), dtype=np.uint8)
        out[:] = self.terrain.obstacles(xs[None, :], ys[:, None]).astype(np.uint8)
        gx = xs - w.x0[b]
        inside = (gx >= 0) & (gx < w.cells.shape[3])
        rows = min(height, w.cells.shape[2])
        out[:, :rows, inside] = w.cells[b, :, :rows][:, :, gx[inside]] & 0x7F
        return out


_NO_LOG = np.zeros((1, 0, 4), dtype=np.int64)


@nb.njit(inline="always")
def _round_of_world(
    b, cells, pos, state, x0, y0, rng, stats, log, actions, legal, num_states,
    tmap, tx0, ty0, rx, ry, check_conn, radius, nbits, obs, mask, new_legal, illegal, before,
):  # fmt: skip
    """World b's round: decode and mask its actions, execute them in a fresh random order
    (the draws and moves of ``kernels.execute_actions``), book-keep, observe."""
    n = pos.shape[1]
    order = np.empty(n, dtype=np.int64)
    directions = np.empty(n, dtype=np.int64)
    new_states = np.empty(n, dtype=np.int64)
    wpos = np.empty((1, n, 3), dtype=np.int64)
    stack = np.empty(n, dtype=np.int64)
    masked_out = 0
    for i in range(n):
        a = actions[b, i]
        d = a % NUM_ACTIONS
        s = -1
        if num_states > 1:
            s = a // NUM_ACTIONS
            if s == state[b, i]:
                s = -1
        if (legal[b, i] >> d) & 1 == 0:
            d = 0
            masked_out += 1
        directions[i] = d
        new_states[i] = s
        order[i] = i
    illegal[b] = masked_out
    before[b, 0] = stats[b, K.S_SUM_X]
    before[b, 1] = stats[b, K.S_SKIPPED]
    rng_permute(rng[b], order)
    K.execute_in_order(
        cells, pos, state, stats, x0, y0, b, order, directions, new_states, log, stats[b, K.S_ROUNDS] + 1
    )
    K.end_of_round(cells, pos, state, x0, y0, stats, b, tmap, tx0, ty0, rx, ry, check_conn, wpos, stack)
    if stats[b, K.S_STATUS] == K.STATUS_OK:
        for i in range(n):
            new_legal[b, i] = _observe_one(
                cells, pos, x0, y0, b, i, radius, nbits, obs[b, i], mask[b, i], num_states
            )


@nb.njit(parallel=True, cache=True)
def round_and_observe(
    cells, pos, state, x0, y0, rng, stats, log, actions, legal, num_states,
    tmap, tx0, ty0, rx, ry, check_conn, radius, nbits, obs, mask, new_legal, illegal, before,
):  # fmt: skip
    """The RL step of every world on numba's thread team (one fork/join per step)."""
    for b in nb.prange(pos.shape[0]):
        _round_of_world(
            b, cells, pos, state, x0, y0, rng, stats, log, actions, legal, num_states,
            tmap, tx0, ty0, rx, ry, check_conn, radius, nbits, obs, mask, new_legal, illegal, before,
        )  # fmt: skip


@nb.njit(cache=True)
def round_and_observe_serial(
    cells, pos, state, x0, y0, rng, stats, log, actions, legal, num_states,
    tmap, tx0, ty0, rx, ry, check_conn, radius, nbits, obs, mask, new_legal, illegal, before,
):  # fmt: skip
    """:func:`round_and_observe` on the calling thread (one world: no thread team to start)."""
    for b in range(pos.shape[0]):
        _round_of_world(
            b, cells, pos, state, x0, y0, rng, stats, log, actions, legal, num_states,
            tmap, tx0, ty0, rx, ry, check_conn, radius, nbits, obs, mask, new_legal, illegal, before,
        )  # fmt: skip
