"""A native TorchRL env over the batched core: B worlds as the batch, the modules as one agent group.

Made by ``ca_env.make_torchrl(id, num_worlds=B, device="cpu", **env_kwargs)``. It is the route
for TorchRL and BenchMARL users (:mod:`ca_env.envs.benchmarl`): TorchRL's generic
``PettingZooWrapper`` turns a step into dicts of per-agent arrays (tens of milliseconds for 50
agents); here a step is one call of the batched kernels, which write the observations and the
action masks straight into the memory of the env's tensors (``torch.from_numpy`` views of the
output arrays :class:`~ca_env.envs.batched.LatticeBatch` fills). Figures:
``benchmarks/bench_torchrl.py`` and ``docs/torchrl.md``.

Layout (TorchRL's multi-agent convention, as VMAS and the PettingZoo wrapper lay it out)::

    ("agents", "observation")   (B, N, C*k*k) int8 (or float32): the one-hot neighbourhood,
                                flattened as the SB3 VecEnv gives it
    ("agents", "action_mask")   (B, N, 9S) bool: the legal actions (masked-out ones run as "stay")
    ("agents", "action")        (B, N) int64 in 0..9S-1
    ("agents", "reward")        (B, N, 1) float32
    ("agents", "done" | "terminated" | "truncated")   (B, N, 1) bool, the world's
    "done" | "terminated" | "truncated"               (B, 1) bool
    "state"                     (B, D*H*W) uint8 (or float32): the ParallelEnv's ``state()`` crop
                                of cell categories, flattened, for centralised critics

Episode ends are the VecEnv's: every world truncates at ``max_cycles`` steps and, with
``terminate_on_split``, terminates when it splits. A finished world keeps its terminal
observation until TorchRL resets it (``_reset`` flags, as ``rollout`` and the collectors pass
them); its random stream then continues, so a rollout matches the VecEnv's steps on the same
seed. Needs the ``torchrl`` extra.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import numba as nb
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ca_env.core import kernels as K
from ca_env.core.geometry import MODULE
from ca_env.envs.batched import LatticeBatch
from ca_env.envs.config import EnvConfig
from ca_env.envs.parallel import InvalidActionError, SeedStream

#: the name of the one agent group (BenchMARL's ``group_map``)
GROUP = "agents"
#: observation dtypes the env can emit
OBS_DTYPES = {"int8": torch.int8, "float32": torch.float32}


def env_config_from_kwargs(config: dict[str, Any]) -> EnvConfig:
    """Every env option goes through :class:`EnvConfig` as it is (so an option added there is
    honoured here too); an unknown name is one clear error listing the known ones."""
    known = {f.name for f in fields(EnvConfig)}
    unknown = sorted(set(config) - known)
    if unknown:
        raise ValueError(
            f"unknown env option {unknown[0]!r} for the TorchRL env (options: max_cycles, "
            f"{', '.join(sorted(known))})"
        )
    return EnvConfig(**config).validated()


class _Buffers:
    """One step's output arrays (what the kernels write) and torch tensors over the same memory."""

    def __init__(self, b: int, n: int, a: int, obs_shape: tuple[int, ...], state_size: int) -> None:
        self.dims = (b, n, a, obs_shape, state_size)
        self.obs = np.empty((b, n, *obs_shape), dtype=np.int8)
        self.mask = np.empty((b, n, a), dtype=np.int8)
        self.reward = np.empty((b, n, 1), dtype=np.float32)
        self.ends = np.zeros((3, b, 1), dtype=bool)  # done, terminated, truncated
        self.agent_ends = np.zeros((3, b, n, 1), dtype=bool)
        self.state = np.empty((b, state_size), dtype=np.uint8)
        self.tensors = {
            "obs": torch.from_numpy(self.obs).view(b, n, -1),
            "mask": torch.from_numpy(self.mask).view(torch.bool),
            "reward": torch.from_numpy(self.reward),
            "ends": torch.from_numpy(self.ends),
            "agent_ends": torch.from_numpy(self.agent_ends),
            "state": torch.from_numpy(self.state),
        }

    @classmethod
    def like(cls, other: _Buffers) -> _Buffers:
        return cls(*other.dims)


@nb.njit(cache=True)
def state_crops(cells, x0, y0, sum_x, modules, tmap, tx_min, ty_min, out):  # noqa: ANN001 - numba
    """``out[b]`` (D, H, W) = world b's cell categories (``LatticeBatch.state_crop``): rows from
    the window's bottom row up, columns centred on the centroid, terrain outside the window."""
    batch, depth, height, width = out.shape
    wh, ww = cells.shape[2], cells.shape[3]
    th, tw = tmap.shape
    for b in range(batch):
        left = (sum_x[b] // modules) - width // 2  # floor division: np.floor(sum_x / modules)
        lo = min(max(x0[b] - left, 0), width)  # columns [lo, hi) lie inside the window
        hi = max(min(x0[b] + ww - left, width), lo)
        off = left - x0[b]
        for y in range(height):
            row = y0 + y - ty_min
            inside = y < wh
            first, last = (lo, hi) if inside else (0, 0)
            for d in range(depth):
                dst = out[b, d, y]
                if inside:
                    src = cells[b, d, y]
                    for x in range(first, last):
                        dst[x] = src[x + off] & 0x7F
                for x in range(0, first):
                    dst[x] = _terrain_at(tmap, row, left + x - tx_min, th, tw)
                for x in range(last, width):
                    dst[x] = _terrain_at(tmap, row, left + x - tx_min, th, tw)


@nb.njit(inline="always")
def _terrain_at(tmap, row, col, th, tw):  # noqa: ANN001, ANN202 - numba
    """``Terrain.obstacles`` at one cell: solid below the map, free above it, edge columns extended."""
    if row < 0:
        return 1
    if row >= th:
        return 0
    return tmap[row, min(max(col, 0), tw - 1)]


class LatticeTorchRLEnv(EnvBase):
    """B lattice worlds as one TorchRL env of ``batch_size=(B,)``; module i of world b is agent
    ``[b, i]`` of the group ``"agents"`` (layout in the module docstring).

    The kernels write each step's observations and masks straight into the memory of the
    tensors handed out (no copy). ``copy_outputs=True`` (the default) gives each step fresh
    arrays to write into, so what ``rollout`` stacks is never overwritten by a later step;
    ``False`` keeps one preallocated set that every step overwrites in place (valid until the
    next step or reset), for a loop that consumes each step before the next. ``state=False``
    drops the global state; ``obs_dtype="float32"`` gives observations and state as float32
    (what BenchMARL's MLPs take). ``seed`` takes effect at the next full reset (``reset()`` without ``_reset`` flags), as
    ``set_seed(s)`` does; world b then plays the stream of (s, b), as in ``make_vec``.
    """

    batch_locked = True

    def __init__(
        self,
        num_worlds: int = 64,
        seed: int = 0,
        max_cycles: int = 500,
        device: str | torch.device = "cpu",
        obs_dtype: str = "int8",
        state: bool = True,
        copy_outputs: bool = True,
        parallel: bool = False,
        **config: Any,
    ) -> None:
        if int(num_worlds) < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        if int(max_cycles) < 1:
            raise ValueError(f"max_cycles must be >= 1, got {max_cycles}")
        if obs_dtype not in OBS_DTYPES:
            raise ValueError(f"obs_dtype must be one of {', '.join(OBS_DTYPES)}, got {obs_dtype!r}")
        self.config = env_config_from_kwargs(config)
        self.num_worlds = b = int(num_worlds)
        self.max_cycles = int(max_cycles)
        self.copy_outputs = bool(copy_outputs)
        self.with_state = bool(state)
        super().__init__(device=device, batch_size=torch.Size([b]))
        self._seeds = SeedStream()
        self._pending_seed: int | None = int(seed)
        self.lattice = LatticeBatch(self.config, batch=b, seed=int(seed), parallel=parallel)
        n = self.modules = self.lattice.world.modules
        a = self.config.num_actions
        f = int(np.prod(self.config.obs_shape))
        _, depth, height, width = self.lattice.world.cells.shape
        self.state_shape = (depth, height, width)  # fixed at construction, as the ParallelEnv's
        self._obs_dtype = OBS_DTYPES[obs_dtype]
        self._td_device = self.device if self.device.type == "cpu" else None
        self._group_shape = torch.Size([b, self.modules])
        self._buf = _Buffers(b, n, a, self.config.obs_shape, int(np.prod(self.state_shape)))
        self._legal = np.zeros((b, n), dtype=np.int64)
        self._make_specs(b, n, a, f)

    # ----------------------------------------------------------------- specs
    def _make_specs(self, b: int, n: int, a: int, f: int) -> None:
        dev = self.device
        if self._obs_dtype == torch.int8:
            obs_spec: Any = Binary(n=f, shape=(b, n, f), dtype=torch.int8, device=dev)
        else:
            obs_spec = Bounded(0.0, 1.0, shape=(b, n, f), dtype=torch.float32, device=dev)
        agents = Composite(
            observation=obs_spec,
            action_mask=Binary(n=a, shape=(b, n, a), dtype=torch.bool, device=dev),
            shape=(b, n),
            device=dev,
        )
        observation = Composite({GROUP: agents}, shape=(b,), device=dev)
        if self.with_state:
            top = MODULE + self.config.num_states - 1
            size = int(np.prod(self.state_shape))
            dtype = torch.uint8 if self._obs_dtype == torch.int8 else torch.float32
            observation["state"] = Bounded(0, top, shape=(b, size), dtype=dtype, device=dev)
        self.observation_spec = observation
        self.action_spec = Composite(
            {
                GROUP: Composite(
                    action=Categorical(n=a, shape=(b, n), dtype=torch.int64, device=dev),
                    shape=(b, n),
                    device=dev,
                )
            },
            shape=(b,),
            device=dev,
        )
        self.reward_spec = Composite(
            {GROUP: Composite(reward=Unbounded(shape=(b, n, 1), device=dev), shape=(b, n), device=dev)},
            shape=(b,),
            device=dev,
        )
        ends = {k: Categorical(n=2, shape=(b, 1), dtype=torch.bool, device=dev) for k in self._END_KEYS}
        agent_ends = {
            k: Categorical(n=2, shape=(b, n, 1), dtype=torch.bool, device=dev) for k in self._END_KEYS
        }
        self.done_spec = Composite(
            {**ends, GROUP: Composite(agent_ends, shape=(b, n), device=dev)}, shape=(b,), device=dev
        )

    _END_KEYS = ("done", "terminated", "truncated")

    # ----------------------------------------------------------------- outputs
    def _write_state(self, out: np.ndarray) -> None:
        """Every world's ``state_crop`` at once (the ParallelEnv's ``state()``, flattened), by one
        compiled pass over the windows."""
        w = self.lattice.world
        depth, height, width = self.state_shape
        t = self.lattice.terrain
        state_crops(
            w.cells, w.x0, w.y0, w.stats[:, K.S_SUM_X], w.modules, w.tmap, t.x_min, t.y_min,
            out.reshape(self.num_worlds, depth, height, width),
        )  # fmt: skip

    def _output(self, buf: _Buffers, reset: bool) -> TensorDictBase:
        """The step's tensordict over ``buf``'s memory (no copy on the CPU)."""
        t = buf.tensors
        ends, agent_ends = t["ends"], t["agent_ends"]
        obs = t["obs"] if self._obs_dtype == torch.int8 else t["obs"].to(self._obs_dtype)
        agents = {
            "observation": obs,
            "action_mask": t["mask"],
            "done": agent_ends[0],
            "terminated": agent_ends[1],
            "truncated": agent_ends[2],
        }
        if not reset:
            agents["reward"] = t["reward"]
        out: dict[str, Any] = {
            GROUP: TensorDict._new_unsafe(agents, batch_size=self._group_shape, device=self._td_device),
            "done": ends[0],
            "terminated": ends[1],
            "truncated": ends[2],
        }
        if self.with_state:
            out["state"] = t["state"] if self._obs_dtype == torch.int8 else t["state"].to(self._obs_dtype)
        td = TensorDict._new_unsafe(out, batch_size=self.batch_size, device=self._td_device)
        return td if self.device.type == "cpu" else td.to(self.device)

    def _next_buffers(self) -> _Buffers:
        """Where the kernels write this step: fresh arrays (``copy_outputs``: what was handed out
        is never overwritten) or the one set the env keeps."""
        if self.copy_outputs:
            self._buf = _Buffers.like(self._buf)
        return self._buf

    # ----------------------------------------------------------------- EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        which = self._reset_flags(tensordict)
        lat = self.lattice
        if which is None:  # a full reset: a fresh episode from the pending seed or the stream
            lat.reset(self._seeds.next(self._pending_seed))
            self._pending_seed = None
        elif which.any():  # the worlds TorchRL flags; their random streams continue
            lat.reset_worlds(which)
        buf = self._next_buffers()
        _, _, self._legal = lat.observe(buf.mask, buf.obs)
        buf.ends[:] = False
        buf.agent_ends[:] = False
        if self.with_state:
            self._write_state(buf.state)
        return self._output(buf, reset=True)

    def _reset_flags(self, tensordict: TensorDictBase | None) -> np.ndarray | None:
        """(B,) bool worlds to reset from the ``_reset`` entries (top level or per agent), or
        None for a full reset."""
        if tensordict is None:
            return None
        flags = [tensordict.get("_reset", None), tensordict.get((GROUP, "_reset"), None)]
        flags = [f for f in flags if f is not None]
        if not flags:
            return None
        which = np.zeros(self.num_worlds, dtype=bool)
        for f in flags:
            which |= f.reshape(self.num_worlds, -1).any(-1).cpu().numpy()
        return which

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action"))
        if action.shape != (self.num_worlds, self.modules):
            if action.shape == (self.num_worlds, self.modules, 1):
                action = action[..., 0]
            else:
                raise InvalidActionError(
                    f"('agents', 'action') must have shape ({self.num_worlds}, {self.modules}), "
                    f"got {tuple(action.shape)}"
                )
        if action.dtype.is_floating_point or action.dtype == torch.bool:
            raise InvalidActionError(f"('agents', 'action') must hold integers, got {action.dtype}")
        acts = action.detach().to("cpu", torch.int64).numpy()
        lo, hi = int(acts.min()), int(acts.max())
        if lo < 0 or hi >= self.config.num_actions:
            bad = np.argwhere((acts < 0) | (acts >= self.config.num_actions))[0]
            raise InvalidActionError(
                f"action {int(acts[tuple(bad)])} for world {bad[0]}, module_{bad[1]} is outside "
                f"Discrete({self.config.num_actions})"
            )
        lat, buf = self.lattice, self._next_buffers()
        _, _, self._legal, rewards, terminated, _ = lat.step(acts, self._legal, buf.mask, buf.obs)
        buf.reward[:, :, 0] = rewards
        ends = buf.ends
        ends[1, :, 0] = terminated
        np.greater_equal(lat.steps, self.max_cycles, out=ends[2, :, 0])
        ends[2, :, 0] &= ~terminated
        np.logical_or(ends[1], ends[2], out=ends[0])
        buf.agent_ends[:] = ends[:, :, None, :]
        if self.with_state:
            self._write_state(buf.state)
        return self._output(buf, reset=False)

    def _set_seed(self, seed: int | None) -> None:
        """Takes effect at the next full reset, as ``LatticeVecEnv.seed`` does."""
        self._pending_seed = None if seed is None else int(seed)

    # ----------------------------------------------------------------- extras
    def action_masks(self) -> torch.Tensor:
        """(B, N, 9S) bool: the legal actions of every module now (a copy)."""
        return self._buf.tensors["mask"].clone()

    def metrics(self, world: int) -> dict[str, float | int | None]:
        """World ``world``'s episode metrics, as the other views put them in ``infos``."""
        return self.lattice.metrics(world)


def make_torchrl_env(
    num_worlds: int = 64, seed: int = 0, device: str | torch.device = "cpu", **kwargs: Any
) -> LatticeTorchRLEnv:
    """The env of :func:`ca_env.make_torchrl` from merged kwargs (``max_cycles`` and env options)."""
    return LatticeTorchRLEnv(num_worlds=num_worlds, seed=seed, device=device, **kwargs)
