"""A stable-baselines3 VecEnv straight over the batched core: B worlds x N modules = B*N slots.

Parameter sharing the way SB3 wants it: every module of every world is one slot, with its own
observation and action, and the reward of its world's team. No SuperSuit: the known breakages
of that route (no ``seed``, truncation reported as termination, no ``action_masks``) are what
this class gets right (``shared/design/ecosystem.md``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from ca_env.envs.batched import LatticeBatch
from ca_env.envs.config import EnvConfig
from ca_env.envs.parallel import InvalidActionError, SeedStream
from ca_env.envs.rendering import WorldPainter, check_render_mode


class _NoInfo(dict):
    """The info of a slot whose world did not end this step: empty and read-only.

    One instance is shared by every such slot (no B*N dicts a step); writing to it raises
    instead of leaking into every slot. SB3's wrappers copy before they add keys
    (``VecMonitor``), or touch only the infos of finished slots, which are fresh dicts."""

    def _refuse(self, *args: Any, **kwargs: Any) -> None:
        raise TypeError("the info of a slot whose world did not end is shared and read-only; copy it first")

    __setitem__ = __delitem__ = update = setdefault = pop = popitem = clear = __ior__ = _refuse  # type: ignore[assignment]


NO_INFO: dict[str, Any] = _NoInfo()


class MaskRow(np.ndarray):
    """One slot's action mask, (9S,) bool: a row of a :class:`MaskRows` table, and an ordinary
    array in every other respect.

    ``np.stack`` of a table's whole ``rows`` tuple (what sb3-contrib's ``get_action_masks``
    does with ``env_method("action_masks")``) returns a copy of the table at C speed: numpy's
    own ``np.stack`` would turn each of the num_envs rows into an array and expand it, in
    Python, one by one. Any other call, or any other sequence, takes numpy's ordinary path."""

    _table: MaskRows | None = None  # set on row 0 only: the table whose rows start with it

    def __array_function__(self, func, types, args, kwargs):
        if func is np.stack and args and not kwargs and len(args) == 1:
            rows = args[0]
            table = self._table
            if table is not None and rows is table.rows:  # the table's own (immutable) tuple
                return table.masks.copy()
        return super().__array_function__(func, types, args, kwargs)


class MaskRows:
    """The action masks of num_envs slots as one (num_envs, 9S) bool array ``masks`` and as
    ``rows``, a tuple of num_envs :class:`MaskRow` views of it (built once: 3200 views cost
    about a millisecond, about what a step costs).

    ``buffer`` (the same memory as (B, N, 9S) int8) is where the kernel writes the masks."""

    def __init__(self, worlds: int, modules: int, num_actions: int) -> None:
        self.buffer = np.zeros((worlds, modules, num_actions), dtype=np.int8)
        self.masks = self.buffer.reshape(worlds * modules, num_actions).view(np.bool_)
        self.rows: tuple[MaskRow, ...] = tuple(self.masks.view(MaskRow))
        self.rows[0]._table = self

    def __getstate__(self) -> dict[str, Any]:
        return {"buffer": self.buffer}  # the rows are views: rebuilt, not pickled one by one

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(*state["buffer"].shape)  # type: ignore[misc]
        self.buffer[:] = state["buffer"]

    def held(self) -> bool:
        """Whether anyone but this table holds the ``rows`` tuple (then it must not change)."""
        return sys.getrefcount(self.rows) > 2  # this table's reference and getrefcount's own


class LatticeVecEnv(VecEnv):
    """B lattice worlds as ``num_envs = B * N`` SB3 slots; slot ``b * N + i`` is module i of world b.

    * Observation per slot: the module's one-hot neighbourhood flattened, ``Box(0, 1, (C*k*k,), int8)``
      (the same numbers as the ParallelEnv's ``observation``, ``ravel()``-ed).
    * Action per slot: ``Discrete(9 * num_states)``; ``action_masks()`` gives the legal masks
      as a fresh (num_envs, 9S) bool array. ``env_method("action_masks")`` gives the per-slot
      sequence SB3's contract asks for: a tuple whose item i is slot i's (9S,) bool mask
      (:class:`MaskRow`), and ``np.stack`` of it, which is how sb3-contrib's MaskablePPO
      reads it, returns the (num_envs, 9S) array at C speed. The rows are views of the env's
      mask table: the tuple keeps its masks while it is held (a step then writes to a fresh
      table), but a row taken out of it and kept without the tuple shows the masks of later
      steps; copy it to keep it. Masked-out actions run as "stay".
    * Observations, rewards and dones are arrays end to end, fresh each step (nothing returned
      is overwritten later); ``infos`` is the list SB3 requires, one shared read-only empty
      dict for every slot whose world did not end (no per-slot work on such steps), fresh dicts
      for the slots of worlds that ended.
    * Reward per slot: its world's team reward for the round (see the ParallelEnv docstring).
    * Episode ends: every world truncates at ``max_cycles`` rounds (all together, since they
      start together) and, with ``terminate_on_split``, terminates on its own when it splits.
      A finished world resets at once; its slots' infos carry ``terminal_observation``,
      ``TimeLimit.truncated`` and the world's ``metrics``.
    * ``seed(s)`` takes effect at the next ``reset()``: world b then uses the stream of (s, b),
      the same one a ``Simulator(..., batch=B, seed=s)`` gives world b.
    * ``parallel=False`` (the default) steps the worlds on the calling thread; ``True`` uses
      numba's thread team (set ``OMP_WAIT_POLICY=passive`` before start-up on shared cores).
      Figures: ``benchmarks/bench_env.py`` and ``docs/speed.md``.
    """

    def __init__(
        self,
        num_worlds: int = 64,
        seed: int = 0,
        max_cycles: int = 500,
        render_mode: str | None = None,
        parallel: bool = False,
        **config: Any,
    ) -> None:
        if int(num_worlds) < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        if int(max_cycles) < 1:
            raise ValueError(f"max_cycles must be >= 1, got {max_cycles}")
        self.config = EnvConfig(**config).validated()
        self.max_cycles = int(max_cycles)
        self.render_mode = check_render_mode(render_mode)
        self.num_worlds = int(num_worlds)
        self._seeds_stream = SeedStream()
        self._pending_seed: int | None = int(seed)
        self.lattice = LatticeBatch(self.config, batch=self.num_worlds, seed=int(seed), parallel=parallel)
        self.modules = self.lattice.world.modules
        self._painter = WorldPainter()
        obs_space = spaces.Box(0, 1, (int(np.prod(self.config.obs_shape)),), dtype=np.int8)
        super().__init__(self.num_worlds * self.modules, obs_space, spaces.Discrete(self.config.num_actions))
        self._actions: np.ndarray | None = None
        self._masks = MaskRows(self.num_worlds, self.modules, self.config.num_actions)
        self._observe()

    # ----------------------------------------------------------------- helpers
    def _observe(self) -> np.ndarray:
        obs, _, self._legal = self.lattice.observe(self._masks_to_write())
        return obs.reshape(self.num_envs, -1)

    def _masks_to_write(self) -> np.ndarray:
        """The (B, N, 9S) int8 buffer the next masks go to: the current table's, unless someone
        still holds the rows ``env_method("action_masks")`` gave (then a fresh table, so what
        they hold keeps the masks it was given)."""
        if self._masks.held():
            self._masks = MaskRows(self.num_worlds, self.modules, self.config.num_actions)
        return self._masks.buffer

    def _slot_name(self, slot: int) -> str:
        return f"slot {slot} (world {slot // self.modules}, module_{slot % self.modules})"

    # ----------------------------------------------------------------- VecEnv API
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        self._pending_seed = None if seed is None else int(seed)
        return [seed] * self.num_envs

    def reset(self) -> np.ndarray:
        self.lattice.reset(self._seeds_stream.next(self._pending_seed))
        self._pending_seed = None
        self._reset_seeds()
        self._reset_options()
        return self._observe()

    def step_async(self, actions: np.ndarray) -> None:
        arr = np.asarray(actions)
        if arr.shape == (self.num_envs, 1):
            arr = arr[:, 0]
        if arr.shape == (self.num_envs,) and arr.dtype.kind in "iu":  # the common case: one check
            arr = arr.astype(np.int64, copy=False)
            if arr.size and (int(arr.min()) < 0 or int(arr.max()) >= self.config.num_actions):
                self._refuse_range(arr)
            self._actions = arr.reshape(self.num_worlds, self.modules)
            return
        if arr.shape != (self.num_envs,):
            raise InvalidActionError(
                f"actions must have shape ({self.num_envs},) = {self.num_worlds} worlds x {self.modules} modules, got {arr.shape}"
            )
        if arr.dtype.kind not in "iu":
            if arr.dtype.kind != "f" or not np.array_equal(arr, np.round(arr)):
                k = int(np.argmax(arr != np.round(arr))) if arr.dtype.kind == "f" else 0
                raise InvalidActionError(
                    f"action {arr[k].item()!r} for {self._slot_name(k)} is not an integer"
                )
        arr = arr.astype(np.int64, copy=False)
        if ((arr < 0) | (arr >= self.config.num_actions)).any():
            self._refuse_range(arr)
        self._actions = arr.reshape(self.num_worlds, self.modules)

    def _refuse_range(self, arr: np.ndarray) -> None:
        k = int(np.argmax((arr < 0) | (arr >= self.config.num_actions)))
        raise InvalidActionError(
            f"action {arr[k].item()!r} for {self._slot_name(k)} is outside Discrete({self.config.num_actions})"
        )

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async(); call step(actions)")
        lat, n = self.lattice, self.modules
        obs, _, self._legal, rewards, terminated, _ = lat.step(
            self._actions, self._legal, self._masks_to_write()
        )
        obs = obs.reshape(self.num_envs, -1)
        self._actions = None
        truncated = (lat.steps >= self.max_cycles) & ~terminated
        done = terminated | truncated
        infos: list[dict[str, Any]] = [NO_INFO] * self.num_envs
        if done.any():
            terminal = obs.copy()
            for b in np.flatnonzero(done):  # loop over finished worlds, not modules
                metrics = lat.metrics(int(b))
                trunc = bool(truncated[b])
                for slot in range(b * n, (b + 1) * n):
                    infos[slot] = {
                        "terminal_observation": terminal[slot],
                        "TimeLimit.truncated": trunc,
                        "metrics": metrics,
                    }
            lat.reset_worlds(done)
            obs = self._observe()
        return (
            obs,
            rewards.astype(np.float32).reshape(-1),
            np.repeat(done, n),
            infos,
        )

    def action_masks(self) -> np.ndarray:
        """(num_envs, 9S) bool: the legal actions of every slot now (a fresh array)."""
        return self._masks.masks.copy()

    def close(self) -> None:
        self._painter.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        value = getattr(self, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        if method_name == "action_masks":  # the rows of one table (see the class docstring)
            if indices is None:
                return self._masks.rows  # type: ignore[return-value]
            return list(self.action_masks()[list(self._get_indices(indices))])
        idx = list(self._get_indices(indices))
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in idx]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [self._painter.frame(self.lattice, 0)]

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """World 0: an RGB frame (rgb_array), or text printed to stdout (human/ansi)."""
        mode = mode or self.render_mode
        if mode == "rgb_array":
            return self._painter.frame(self.lattice, 0)
        if mode in ("human", "ansi"):
            print(self._painter.text(self.lattice, 0), end="\n\n")
        return None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_painter"] = WorldPainter(self._painter.cell_px)
        return state
