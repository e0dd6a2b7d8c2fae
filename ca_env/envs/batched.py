"""The one RL step over the batched core: B worlds, every module an agent.

Every env view (the PettingZoo ParallelEnv, the AEC view, the SB3 VecEnv, RLlib) is a thin
adapter over :class:`LatticeBatch`, so observations, masks, rewards and episode ends are computed
here once. The env's semantics (``schedule``), the move shield and the reward shaping are options
of :class:`~ca_env.envs.config.EnvConfig`.
"""

from __future__ import annotations

import numpy as np

from ca_env.core import kernels as K
from ca_env.core.geometry import NUM_ACTIONS
from ca_env.core.local import neighbourhoods, safe_move_masks
from ca_env.core.observe import observe_all, observe_all_serial, state_bits
from ca_env.core.simulator import first_round
from ca_env.core.step import (
    NO_LOG,
    begin_round,
    round_and_observe,
    round_and_observe_serial,
    select_turns,
    turns_step,
)
from ca_env.core.terrain import Terrain, parse_terrain
from ca_env.core.world import Shape, WorldBatch, initial_positions, parse_shape
from ca_env.envs.config import EnvConfig

_ALL_MOVES = (1 << NUM_ACTIONS) - 1


class LatticeBatch:
    """B worlds of one config, stepped together by arrays of actions.

    ``step(actions, legal)`` takes (B, N) int64 action indices chosen on the last observations.
    An action that was masked out is replaced by "stay" and counted in ``illegal``; a legal move
    that has become illegal by its turn is skipped by the kernel and counted in
    ``stats[:, S_SKIPPED]``. Under ``schedule="turns"`` only the modules of the step's batch of
    turns (``active``) may move; the others' masks allow only "stay".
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
        #: Chebyshev distance beyond which a move cannot change what another module observes
        self.reach = max(1, config.obs_range) + 1
        self._start = initial_positions(self.shape)
        self.reset(seed)

    # ----------------------------------------------------------------- episode control
    def reset(self, seed: int) -> None:
        """All worlds back to the start block; scheduler streams re-seeded from (seed, world)."""
        self.world = WorldBatch.create(
            self.shape,
            self.terrain,
            batch=self.batch,
            seed=seed,
            radius=(self.margin, self.margin),
            support=self.config.support,
        )
        b, n = self.batch, self.shape.modules
        self.illegal = np.zeros(b, dtype=np.int64)  # masked-out actions this episode
        self.last_illegal = np.zeros(b, dtype=np.int64)
        self.last_skipped = np.zeros(b, dtype=np.int64)
        self.round_ended = np.ones(b, dtype=bool)
        self.steps = np.zeros(b, dtype=np.int64)  # steps this episode (= rounds unless schedule="turns")
        self._spacing = np.random.default_rng(seed)  # schedule="spaced": the class of each round
        self.turn_order = np.zeros((b, n), dtype=np.int64)
        self.next_turn = np.zeros(b, dtype=np.int64)
        self.active = np.ones((b, n), dtype=bool)
        self.active_count = np.full(b, n, dtype=np.int64)
        if self.config.schedule == "turns":
            for w in range(b):  # per finished world, not per module
                self._begin_turns(w)

    def _begin_turns(self, b: int) -> None:
        w = self.world
        self.next_turn[b] = 0
        begin_round(w.rng, b, self.turn_order)
        select_turns(w.pos, b, self.turn_order, self.next_turn, self.reach, self.active, self.active_count)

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
            self.steps[b] = 0
            self.last_illegal[b] = 0
            self.last_skipped[b] = 0
            if self.config.schedule == "turns":
                self._begin_turns(int(b))

    # ----------------------------------------------------------------- observation
    def observe(
        self, masks_out: np.ndarray | None = None, obs_out: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fresh arrays: obs (B, N, C, k, k) int8, action masks (B, N, 9S) int8, legal bits (B, N).

        ``masks_out``, a C-contiguous (B, N, 9S) int8 array, receives the masks instead of a
        fresh one (and is what is returned); ``obs_out``, a C-contiguous (B, N, C, k, k) int8
        array, the observations (the TorchRL env steps into its tensors' memory this way)."""
        w, cfg = self.world, self.config
        b, n = w.batch, w.modules
        obs = self._obs_out(obs_out)
        mask = self._masks_out(masks_out)
        legal = np.empty((b, n), dtype=np.int64)
        (observe_all if self.parallel else observe_all_serial)(
            w.cells, w.pos, w.x0, w.y0, cfg.obs_range, self.nbits, cfg.num_states, obs, mask, legal
        )
        self._restrict(mask, legal)
        return obs, mask, legal

    def _obs_out(self, obs_out: np.ndarray | None) -> np.ndarray:
        shape = (self.batch, self.shape.modules, *self.config.obs_shape)
        if obs_out is None:
            return np.empty(shape, dtype=np.int8)
        if obs_out.shape != shape or obs_out.dtype != np.int8 or not obs_out.flags.c_contiguous:
            raise ValueError(f"obs_out must be a C-contiguous {shape} int8 array")
        return obs_out

    def _masks_out(self, masks_out: np.ndarray | None) -> np.ndarray:
        shape = (self.batch, self.shape.modules, self.config.num_actions)
        if masks_out is None:
            return np.empty(shape, dtype=np.int8)
        if masks_out.shape != shape or masks_out.dtype != np.int8 or not masks_out.flags.c_contiguous:
            raise ValueError(f"masks_out must be a C-contiguous {shape} int8 array")
        return masks_out

    def allowed_moves(self) -> np.ndarray | None:
        """(B, N) 9-bit masks the schedule and the shield allow now (None: no restriction).

        Under ``schedule="spaced"`` each call draws the round's class of movers, so it is called
        once per observation (by :meth:`observe` and :meth:`step`)."""
        cfg, w = self.config, self.world
        if cfg.shield == "none" and cfg.schedule == "round":
            return None
        allowed = np.full((w.batch, w.modules), _ALL_MOVES, dtype=np.int64)
        if cfg.shield == "local":
            b_idx = np.repeat(np.arange(w.batch), w.modules)
            i_idx = np.tile(np.arange(w.modules), w.batch)
            allowed &= safe_move_masks(neighbourhoods(w, b_idx, i_idx, 1)).reshape(w.batch, w.modules)
        if cfg.schedule == "spaced":
            cls = self._spacing.integers(0, 3, size=(w.batch, 1, 2))  # one class per world and round
            may_move = ((w.pos[:, :, :2] % 3) == cls).all(axis=2)
            allowed[~may_move] = 1
        elif cfg.schedule == "turns":
            allowed[~self.active] = 1
        return allowed

    def _restrict(self, mask: np.ndarray, legal: np.ndarray) -> None:
        """Narrow the legal bits and the action masks (in place) to :meth:`allowed_moves`."""
        allowed = self.allowed_moves()
        if allowed is None:
            return
        legal &= allowed
        bits = ((legal[:, :, None] >> np.arange(NUM_ACTIONS)) & 1).astype(np.int8)
        mask[:] = np.tile(bits, (1, 1, self.config.num_states))

    # ----------------------------------------------------------------- dynamics
    def step(
        self,
        actions: np.ndarray,
        legal: np.ndarray,
        masks_out: np.ndarray | None = None,
        obs_out: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One step for every world, then the new observations.

        ``actions`` (B, N) int64 already range-checked, ``legal`` the (B, N) bit masks they
        were chosen on. Returns (obs, masks, legal bits) as :meth:`observe` does (``masks_out``
        and ``obs_out`` as there), and rewards (B, N) float64 (per module), terminated (B,) bool,
        components (B,) int64.
        """
        w, cfg = self.world, self.config
        b, n = w.batch, w.modules
        actions = np.ascontiguousarray(actions, dtype=np.int64)
        shaping = cfg.reward == "local" or cfg.width_penalty
        x_before = w.pos[:, :, 0].copy() if shaping else None
        self.last_illegal = np.empty(b, dtype=np.int64)
        before = np.empty((b, 2), dtype=np.int64)
        if cfg.schedule == "turns":
            turns_step(
                w.cells, w.pos, w.state, w.x0, w.y0, w.rng, w.stats, NO_LOG, actions, legal, cfg.num_states,
                w.tmap, w.terrain.x_min, w.terrain.y_min, w.radius_x, w.radius_y, cfg.check_connectivity,
                self.turn_order, self.next_turn, self.active, self.active_count, self.reach,
                self.last_illegal, before, self.round_ended,
            )  # fmt: skip
            w.handle_growth()
            obs, mask, new_legal = self.observe(masks_out, obs_out)
        else:
            obs = self._obs_out(obs_out)
            mask = self._masks_out(masks_out)
            new_legal = np.empty((b, n), dtype=np.int64)
            (round_and_observe if self.parallel else round_and_observe_serial)(
                w.cells, w.pos, w.state, w.x0, w.y0, w.rng, w.stats, NO_LOG,
                actions, legal, cfg.num_states,
                w.tmap, w.terrain.x_min, w.terrain.y_min, w.radius_x, w.radius_y, cfg.check_connectivity,
                cfg.obs_range, self.nbits, obs, mask, new_legal, self.last_illegal, before,
            )  # fmt: skip
            if w.handle_growth():  # a window was reallocated: observe again (rare)
                obs, mask, new_legal = self.observe(mask, obs)
            else:
                self._restrict(mask, new_legal)
        self.illegal += self.last_illegal
        self.steps += 1
        self.last_skipped = w.stats[:, K.S_SKIPPED] - before[:, 1]
        tried = None
        if cfg.reward == "local":  # the one reward that looks at who tried to move
            tried = (((legal >> (actions % NUM_ACTIONS)) & 1) == 1) & (actions % NUM_ACTIONS != 0)
        ended = self.round_ended if cfg.schedule == "turns" else np.ones(b, dtype=bool)
        rewards, terminated = self.outcome(before[:, 0], x_before, tried, ended)
        return obs, mask, new_legal, rewards, terminated, w.stats[:, K.S_COMPONENTS].copy()

    def outcome(
        self,
        sum_x_before: np.ndarray,
        x_before: np.ndarray | None,
        tried: np.ndarray | None,
        ended: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-module rewards (B, N) and terminations (B,) of the step that just ran: the one
        place where the MDP's reward and episode end are defined (every view calls it).

        ``sum_x_before`` (B,) and ``x_before`` (B, N, or None without shaping) are the module x
        before the step, ``tried`` (B, N) the modules that attempted a move (needed, and then not
        None, only under ``reward="local"``), ``ended`` (B,) the
        worlds whose round ended in this step (splits are counted at round ends)."""
        w, cfg = self.world, self.config
        n = w.modules
        components = w.stats[:, K.S_COMPONENTS]
        split = ended & (components > 1)
        team = cfg.progress_weight * (w.stats[:, K.S_SUM_X] - sum_x_before) / n
        if cfg.split_penalty:
            team = team - cfg.split_penalty * (components - 1) * ended
        rewards = np.repeat(np.asarray(team, dtype=np.float64), n).reshape(w.batch, n)  # a fresh array
        if x_before is not None:
            x_after = w.pos[:, :, 0]
            if cfg.reward == "local":
                step = (x_after - x_before).astype(np.float64)
                rewards += cfg.progress_weight * (step - step.mean(axis=1, keepdims=True))
                assert tried is not None, 'reward="local" needs the modules that tried to move'
                rewards -= cfg.mover_split_penalty * (tried & split[:, None])
            if cfg.width_penalty:
                growth = (x_after.max(axis=1) - x_after.min(axis=1)) - (
                    x_before.max(axis=1) - x_before.min(axis=1)
                )
                rewards -= (cfg.progress_weight * cfg.width_penalty * growth)[:, None]
        terminated = split if cfg.terminate_on_split else np.zeros(w.batch, dtype=bool)
        return rewards, terminated

    # ----------------------------------------------------------------- metrics
    def rounds(self) -> np.ndarray:
        return self.world.stats[:, K.S_ROUNDS]

    def metrics(self, b: int) -> dict[str, float | int | None]:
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
            "refused_moves_total": int(s[K.S_REFUSED]),
            "airborne": bool(s[K.S_TOUCHING] == 0),
            "airborne_rounds": int(s[K.S_AIRBORNE_ROUNDS]),
            "deadlock_round": first_round(s[K.S_DEADLOCK]),
            "livelock_round": first_round(s[K.S_LIVELOCK]),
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
