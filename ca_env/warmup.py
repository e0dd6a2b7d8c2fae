"""``ca-env warmup``: compile every numba kernel once, into numba's on-disk cache.

The first command after an install otherwise spends most of its time in the compiler (about a
minute on a 2-core machine). The kernels are compiled for the argument types the package calls
them with, so the way to compile them all is to run the package's own paths once, on tiny
inputs: each of :data:`WORKLOADS` is one such path. :func:`kernels` lists every numba
dispatcher of the package and :func:`uncompiled` those that no workload compiled (the test
``tests/test_warmup.py`` keeps that list to the kernels named in :data:`NOT_WARMED`).
"""

from __future__ import annotations

import importlib
import os
import pkgutil
import time
from collections.abc import Callable

#: modules whose import needs an optional extra: never imported by the census
_OPTIONAL = (
    "ca_env.envs.vec",
    "ca_env.envs.rllib",
    "ca_env.envs.torchrl",
    "ca_env.envs.benchmarl",
    "ca_env.runtime.ray_actors",
)
#: kernels no workload reaches, and why (kept short: each is compiled on first use instead)
NOT_WARMED: dict[str, str] = {}


def _simulator() -> None:
    from ca_env.core.simulator import Simulator
    from ca_env.rulelang import load_rules

    for scheduler in ("round-robin", "async", "sync"):
        for shape, terrain in (("4x2", "flat"), ("4x2x2", "flat"), ("4x2", "step:x=6,h=1")):
            sim = Simulator(load_rules("five"), shape=shape, terrain=terrain, scheduler=scheduler, batch=2)
            sim.run(3)
            sim.summaries()
            sim.world.legal_masks()
            sim.world.components()
    two = Simulator(load_rules("twentytwo"), shape="4x2", terrain="step:x=6,h=1", batch=1)
    two.run(3)


def _envs() -> None:
    import numpy as np

    from ca_env.envs.registration import make, make_aec

    for schedule in ("round", "turns", "spaced"):
        for shield in ("none", "local"):
            env = make("ca_env/Locomotion-v1", shape="3x2", max_cycles=3, schedule=schedule, shield=shield)
            obs, _ = env.reset(seed=0)
            while env.agents:
                obs, *_ = env.step({a: int(np.flatnonzero(obs[a]["action_mask"])[0]) for a in env.agents})
            env.close()
    from ca_env.envs.batched import EnvConfig, LatticeBatch

    rng = np.random.default_rng(0)
    for parallel in (False, True):  # the batched step behind make_vec, serial and threaded
        lattice = LatticeBatch(
            EnvConfig(shape="4x2", terrain="step:x=6,h=1"), batch=2, seed=0, parallel=parallel
        )
        _, mask, legal = lattice.observe()
        for _ in range(3):
            scores = rng.random(mask.shape) * mask
            _, mask, legal, *_ = lattice.step(scores.argmax(axis=-1), legal)
    env = make_aec("ca_env/Locomotion-v0", shape="3x2", max_cycles=2)
    env.reset(seed=0)
    for _agent in env.agent_iter():
        _, _, terminated, truncated, _ = env.last()
        env.step(None if terminated or truncated else 0)


def _policies() -> None:
    from ca_env.bench.protocol import evaluate, evaluate_seeds, resolve_policy
    from ca_env.bench.suite import get_suite

    task = get_suite("v0").task("flat-3x2")
    for spec in ("five", "random", "stay", "switch"):
        policy = resolve_policy(spec)
        evaluate(policy, task, 0, snapshot_every=10)
        evaluate_seeds(policy, task, [0, 1])
    from ca_env.policies.base import StayPolicy
    from ca_env.policies.runner import PolicyRunner
    from ca_env.policies.table import LookupTablePolicy

    table = LookupTablePolicy.from_policy(StayPolicy())  # a 3x3 lookup table: the memo path
    for scheduler in ("round-robin", "async", "sync"):
        PolicyRunner(table, shape="3x2", scheduler=scheduler, batch=2).run(3)


def _verify() -> None:
    from ca_env.verify.report import verify

    verify("five", "3x2")
    verify("five", "3x2", scheduler="async")
    verify("five", "3x2", reference=True)  # the reference explorer's edge lists


def _graphs() -> None:
    """The verifier's cycle search on a tiny graph with a zero cycle (a real one rarely has any),
    and the small helpers the learned policies and tests call directly."""
    import numpy as np

    from ca_env.core import kernels as K
    from ca_env.core.observe import one_hot
    from ca_env.core.rng import seed_states
    from ca_env.verify.graph import find_non_progress_cycle

    src = np.array([0, 1, 2, 2], np.int64)
    dst = np.array([1, 2, 0, 3], np.int64)
    for dx in ([1, -1, 0, 1], [1, 1, 1, 1], [-1, -1, 0, 1]):
        find_non_progress_cycle(4, src, dst, np.array(dx, np.int64), np.arange(4, dtype=np.int64))
    one_hot(np.zeros((2, 3, 3), np.uint8), 2)
    K.draw_next(seed_states(0, 1)[0])


def _runtime() -> None:
    from ca_env.runtime.runner import RunConfig, run_messages

    run_messages(RunConfig(shape="3x2", rounds=3))


#: (what it compiles, the function that runs it)
WORKLOADS: tuple[tuple[str, Callable[[], None]], ...] = (
    ("the simulator (round-robin, async, sync; 2D and layered; terrain)", _simulator),
    ("the environments (parallel and AEC; every schedule and shield)", _envs),
    ("the benchmark's policies and executor", _policies),
    ("the model checker", _verify),
    ("the verifier's cycle search and small helpers", _graphs),
    ("the message runtime", _runtime),
)


def kernels() -> dict[str, object]:
    """Every numba dispatcher defined in the package: ``module.name`` -> dispatcher."""
    from numba.core.registry import CPUDispatcher

    out: dict[str, object] = {}
    for info in pkgutil.walk_packages([os.path.dirname(__file__)], "ca_env."):
        if info.name in _OPTIONAL or info.name == "ca_env.rulesets":
            continue
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if isinstance(obj, CPUDispatcher) and obj.__module__ == info.name:
                out[f"{info.name}.{name}"] = obj
    return out


def _cached_on_disk(dispatcher: object) -> bool:
    """Whether numba's on-disk cache holds a compiled version of ``dispatcher`` (numba's own
    index file; a kernel compiled only inside a caller loaded from the cache has none loaded
    in this process, yet is ready)."""
    index = getattr(getattr(getattr(dispatcher, "_cache", None), "_cache_file", None), "_index_path", None)
    return bool(index) and os.path.exists(index)


def cache_is_cold() -> bool:
    """True when the simulator's main kernel was never compiled into numba's on-disk cache
    (a fresh install): the next command will spend most of its time compiling."""
    from ca_env.core import kernels

    return not kernels.run_rule_rounds.signatures and not _cached_on_disk(kernels.run_rule_rounds)


def uncompiled() -> list[str]:
    """The dispatchers neither compiled in this process nor held in numba's on-disk cache.
    Kernels declared ``inline="always"`` are compiled into their callers, never on their own:
    left out."""
    return sorted(
        name
        for name, d in kernels().items()
        if not d.signatures  # type: ignore[attr-defined]
        and not _cached_on_disk(d)
        and d.targetoptions.get("inline", "never") != "always"  # type: ignore[attr-defined]
    )


def warmup(report: Callable[[str], None] = print) -> float:
    """Run every workload once (compiling, or loading from numba's cache, what each needs) and
    report each with its time; returns the total seconds."""
    began = time.perf_counter()
    for what, run in WORKLOADS:
        start = time.perf_counter()
        report(f"compiling {what} ...")
        run()
        report(f"  done in {time.perf_counter() - start:.1f} s")
    total = time.perf_counter() - began
    left = [n for n in uncompiled() if n not in NOT_WARMED]
    ready = f"warmup: {total:.1f} s; {len(kernels()) - len(left)} kernels ready"
    report(ready + (f", not reached: {', '.join(left)}" if left else ""))
    return total
