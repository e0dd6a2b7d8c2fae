"""Versioned env ids, ``ca_env.make``, and registration with PettingZoo's own registry.

Importing this module is cheap (no numpy, numba or pettingzoo): the env classes are imported
when an env is made. PettingZoo is registered with as soon as it is imported -- at once if it
already is, otherwise by a one-shot import hook -- so ``import ca_env`` stays fast and
``pettingzoo.make("parallel", "ca_env/Locomotion-v0")`` works after it either way.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import re
import sys
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the config module imports numpy; `import ca_env` stays light
    from ca_env.envs.config import EnvConfig

PARALLEL_ENTRY_POINT = "ca_env.envs.parallel:LatticeParallelEnv"
AEC_ENTRY_POINT = "ca_env.envs.aec:order_enforced_aec"
DEFAULT_MAX_CYCLES = 500

_ID_RE = re.compile(r"^ca_env/[A-Za-z][A-Za-z0-9_]*-v\d+$")


@dataclass(frozen=True)
class EnvSpec:
    """One registered variant: its id and the kwargs it fixes (callers may override them)."""

    id: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    description: str = ""


registry: dict[str, EnvSpec] = {}


def register(id: str, kwargs: dict[str, Any] | None = None, description: str = "") -> EnvSpec:
    """Add a variant under ``ca_env/Name-vN`` (a behaviour change bumps N)."""
    if not _ID_RE.match(id):
        raise ValueError(f"env id {id!r} must read ca_env/Name-vN, e.g. ca_env/Locomotion-v0")
    if id in registry:
        raise ValueError(f"env id {id!r} is already registered")
    spec = EnvSpec(id, dict(kwargs or {}), description)
    registry[id] = spec
    if "pettingzoo" in sys.modules and "pettingzoo.env_registry.registration" in sys.modules:
        _register_spec_with_pettingzoo(spec)
    return spec


def _spec(id: str) -> EnvSpec:
    try:
        return registry[id]
    except KeyError:
        raise ValueError(f"unknown env id {id!r}; registered: {', '.join(sorted(registry))}") from None


def _kwargs(id: str, kwargs: dict[str, Any]) -> dict[str, Any]:
    merged = {"max_cycles": DEFAULT_MAX_CYCLES, **_spec(id).kwargs}
    merged.update(kwargs)
    return merged


def env_config(id: str, **kwargs: Any) -> tuple[EnvConfig, int]:
    """The validated :class:`EnvConfig` and ``max_cycles`` a registered id gives with these
    overrides: what ``make(id, **kwargs)`` would build, without building it."""
    from ca_env.envs.config import EnvConfig

    merged = _kwargs(id, kwargs)
    max_cycles = int(merged.pop("max_cycles"))
    merged.pop("render_mode", None)
    return EnvConfig(**merged).validated(), max_cycles


def make(id: str, **kwargs: Any):
    """The PettingZoo ParallelEnv of a registered id; kwargs override the variant's defaults
    (shape, terrain, scheduler, obs_range, num_states, progress_weight, split_penalty,
    terminate_on_split, check_connectivity, max_cycles, render_mode)."""
    from ca_env.envs.parallel import LatticeParallelEnv

    return LatticeParallelEnv(**_kwargs(id, kwargs))


def make_aec(id: str, **kwargs: Any):
    """The exact-semantics AEC view of a registered id (each module observes at its own turn), in
    PettingZoo's order-enforcing wrapper as every PettingZoo AEC env is: use before ``reset()``
    is a clear error."""
    from ca_env.envs.aec import order_enforced_aec

    return order_enforced_aec(**_kwargs(id, kwargs))


def make_vec(id: str, num_worlds: int = 64, seed: int = 0, **kwargs: Any):
    """The batched stable-baselines3 VecEnv of a registered id: num_worlds x N module slots."""
    from ca_env.envs.vec import LatticeVecEnv

    return LatticeVecEnv(num_worlds=num_worlds, seed=seed, **_kwargs(id, kwargs))


def make_torchrl(id: str, num_worlds: int = 64, device: str = "cpu", seed: int = 0, **kwargs: Any):
    """The native TorchRL env of a registered id (``batch_size=(num_worlds,)``, the modules as
    the agent group ``"agents"``); needs the ``torchrl`` extra. kwargs override the variant's
    defaults as in :func:`make`, plus the view's own ``obs_dtype``, ``state`` and ``copy_outputs``
    (:class:`ca_env.envs.torchrl.LatticeTorchRLEnv`)."""
    from ca_env.envs.torchrl import LatticeTorchRLEnv

    return LatticeTorchRLEnv(num_worlds=num_worlds, seed=seed, device=device, **_kwargs(id, kwargs))


# ---------------------------------------------------------------------------- PettingZoo
def _register_spec_with_pettingzoo(spec: EnvSpec) -> None:
    import pettingzoo

    if not hasattr(pettingzoo, "register"):  # pettingzoo < 1.27 has no registry
        return
    if spec.id not in pettingzoo.parallel_registry:
        kwargs = {k: v for k, v in spec.kwargs.items() if k != "max_cycles"}
        max_cycles = spec.kwargs.get("max_cycles", DEFAULT_MAX_CYCLES)
        pettingzoo.register(
            "parallel", spec.id, entry_point=PARALLEL_ENTRY_POINT, kwargs=kwargs, max_cycles=max_cycles
        )
        pettingzoo.register("aec", spec.id, entry_point=AEC_ENTRY_POINT, kwargs=kwargs, max_cycles=max_cycles)


def register_with_pettingzoo() -> None:
    """Put every ca_env id into pettingzoo's parallel and aec registries (idempotent)."""
    for spec in registry.values():
        _register_spec_with_pettingzoo(spec)


class _PettingZooImportHook(importlib.abc.MetaPathFinder):
    """Registers ca_env's ids right after ``pettingzoo`` finishes importing, then removes itself."""

    def find_spec(self, fullname, path, target=None):  # noqa: ANN001 - importlib protocol
        if fullname != "pettingzoo":
            return None
        if self in sys.meta_path:
            sys.meta_path.remove(self)
        spec = importlib.util.find_spec(fullname)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_register(module):  # noqa: ANN001
            exec_module(module)
            register_with_pettingzoo()

        spec.loader.exec_module = exec_then_register  # the loader object belongs to this spec only
        return spec


def install_pettingzoo_registration() -> None:
    """Register now if pettingzoo is imported already, else as soon as it is."""
    if "pettingzoo" in sys.modules:
        register_with_pettingzoo()
    elif not any(isinstance(f, _PettingZooImportHook) for f in sys.meta_path):
        sys.meta_path.insert(0, _PettingZooImportHook())


register(
    "ca_env/Locomotion-v0",
    {"shape": "10x5", "terrain": "flat"},
    "A 10x5 robot walking east on flat ground.",
)
register(
    "ca_env/Obstacles-v0",
    {"shape": "10x5", "terrain": "step:x=16,h=3"},
    "A 10x5 robot that meets a step 3 cells high at x=16.",
)
register(
    "ca_env/Layers-v0",
    {"shape": "10x5x2", "terrain": "flat"},
    "Two stacked 10x5 layers, face-connected through the layers, on flat ground.",
)
for name_, kwargs_, what_ in (
    ("Locomotion", {"shape": "10x5", "terrain": "flat"}, "A 10x5 robot walking east on flat ground"),
    (
        "Obstacles",
        {"shape": "10x5", "terrain": "step:x=16,h=3"},
        "A 10x5 robot that meets a step 3 high at x=16",
    ),
    ("Layers", {"shape": "10x5x2", "terrain": "flat"}, "Two stacked 10x5 layers on flat ground"),
):
    register(
        f"ca_env/{name_}-v1",
        {**kwargs_, "schedule": "turns"},
        f"{what_}, under the paper's schedule: each module acts on what it sees at its own turn.",
    )
