"""Agent-steps per second of the env views, with PettingZoo's pursuit as a yardstick.

    .venv/bin/python benchmarks/bench_env.py [--seconds 3] [--json]

* ParallelEnv, dict API, 10x5 = 50 modules, random legal actions (masks read from the obs dicts).
* VecEnv (SB3), 64 worlds x 50 modules = 3200 slots, random legal actions from ``action_masks()``;
  on the calling thread (the default) and on numba's thread team (``parallel=True``, whose speed
  depends on ``OMP_WAIT_POLICY`` and on what else runs on the cores: run it with and without
  ``OMP_WAIT_POLICY=passive``).
* The MaskablePPO path, 64 x 50 slots on one thread: sb3-contrib's ``get_action_masks(env)``
  then ``env.step`` (the env's side of ``collect_rollouts``), per wall-clock and per CPU second
  of this process (on a loaded machine the CPU figure is the one that says what the code costs),
  the draw of the random legal actions that stand in for the network timed apart
  (``..._with_draw`` includes it); and the whole ``MaskablePPO.collect_rollouts`` with its
  network, for scale.
* ``pettingzoo.sisl.pursuit_vN`` parallel API (8 pursuers), the newest version the installed
  pettingzoo ships (v5 in 1.27, v6 in 1.28, which turned v5 into a stub that raises), picked at
  run time; uniformly random actions; needs pygame and scipy (``pip install 'pettingzoo[sisl]'``).
  The JSON keeps the key ``pursuit_v5`` (a figure only when v5 is what ran) and adds ``pursuit``
  (the yardstick's figure, whichever version) and ``pursuit_version``.

An agent-step is one agent's action executed; every figure is measured in this one process.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import platform
import re
import time

import numpy as np

import ca_env


def _masked_random(masks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    scores = rng.random(masks.shape, dtype=np.float32) * masks
    scores[:, 0] += 1e-6  # stay is always legal
    return scores.argmax(axis=1)


def _timed(step, seconds: float, warmup: int = 20) -> tuple[int, float]:
    """Run ``step() -> agent-steps`` for about ``seconds``; return (agent-steps, elapsed)."""
    for _ in range(warmup):
        step()
    total, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(10):
            total += step()
    return total, time.perf_counter() - start


def bench_parallel(seconds: float) -> float:
    env = ca_env.make("ca_env/Locomotion-v0", shape="10x5", max_cycles=500)
    rng = np.random.default_rng(0)
    state = {"obs": env.reset(seed=0)[0]}

    def step() -> int:
        if not env.agents:
            state["obs"] = env.reset()[0]
        agents = env.agents
        obs = state["obs"]
        masks = np.stack([obs[a]["action_mask"] for a in agents])
        actions = dict(zip(agents, _masked_random(masks, rng).tolist(), strict=True))
        state["obs"] = env.step(actions)[0]
        return len(agents)

    n, dt = _timed(step, seconds)
    return n / dt


def bench_vec(seconds: float, worlds: int = 64, parallel: bool = False) -> float:
    venv = ca_env.make_vec(
        "ca_env/Locomotion-v0", shape="10x5", num_worlds=worlds, seed=0, max_cycles=500, parallel=parallel
    )
    venv.reset()
    rng = np.random.default_rng(0)

    def step() -> int:
        venv.step(_masked_random(venv.action_masks(), rng))
        return venv.num_envs

    n, dt = _timed(step, seconds)
    return n / dt


def bench_maskable_path(seconds: float, worlds: int = 64) -> dict[str, float]:
    """The env side of MaskablePPO's rollout collection, call for call: sb3-contrib's
    ``get_action_masks(env)`` (``np.stack(env.env_method("action_masks"))``), then
    ``env.step(actions)``. Random legal actions stand in for the network; their draw is timed
    apart: ``wall`` and ``cpu`` (CPU time of this process) count the two env calls only,
    ``with_draw`` the wall time with the draw."""
    from sb3_contrib.common.maskable.utils import get_action_masks

    venv = ca_env.make_vec("ca_env/Locomotion-v0", shape="10x5", num_worlds=worlds, seed=0, max_cycles=500)
    venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        venv.step(_masked_random(get_action_masks(venv), rng))
    clock, cpu_clock = time.perf_counter, time.process_time
    total, wall, cpu, draw = 0, 0.0, 0.0, 0.0
    start = clock()
    while clock() - start < seconds:
        w0, c0 = clock(), cpu_clock()
        masks = get_action_masks(venv)
        w1, c1 = clock(), cpu_clock()
        actions = _masked_random(masks, rng)
        w2, c2 = clock(), cpu_clock()
        venv.step(actions)
        w3, c3 = clock(), cpu_clock()
        wall += (w1 - w0) + (w3 - w2)
        cpu += (c1 - c0) + (c3 - c2)
        draw += w2 - w1
        total += venv.num_envs
    return {"wall": total / wall, "cpu": total / cpu, "with_draw": total / (wall + draw)}


def bench_maskable_collect(seconds: float, worlds: int = 64) -> float:
    """Whole ``MaskablePPO.collect_rollouts`` (network forward, buffer, SB3's per-slot info loop
    included) on one thread: what training actually gets, for scale."""
    import torch
    from sb3_contrib import MaskablePPO

    torch.set_num_threads(1)
    venv = ca_env.make_vec("ca_env/Locomotion-v0", shape="10x5", num_worlds=worlds, seed=0, max_cycles=500)
    model = MaskablePPO("MlpPolicy", venv, n_steps=16, batch_size=256, device="cpu", seed=0)
    _, callback = model._setup_learn(10**9, callback=None)
    callback.on_training_start(locals(), globals())

    def step() -> int:
        model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=model.n_steps)
        return venv.num_envs * model.n_steps

    n, dt = _timed(step, seconds, warmup=1)
    return n / dt


def pursuit_version() -> str | None:
    """The newest ``pursuit_vN`` module the installed pettingzoo ships, e.g. "pursuit_v6"."""
    try:
        import pettingzoo.sisl as sisl
    except ImportError:
        return None
    versions = [
        int(m.group(1))
        for info in pkgutil.iter_modules(sisl.__path__)
        if (m := re.fullmatch(r"pursuit_v(\d+)", info.name))
    ]
    return f"pursuit_v{max(versions)}" if versions else None


def bench_pursuit(seconds: float, version: str | None) -> float | str:
    if version is None:
        return "not available in this pettingzoo"
    try:
        module = importlib.import_module(f"pettingzoo.sisl.{version}")
        env = module.parallel_env()
    except ImportError as err:  # pygame / scipy missing
        return f"not installed ({err})"
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n_actions = env.action_space(env.possible_agents[0]).n

    def step() -> int:
        if not env.agents:
            env.reset()
        agents = env.agents
        env.step(dict(zip(agents, rng.integers(0, n_actions, len(agents)).tolist(), strict=True)))
        return len(agents)

    n, dt = _timed(step, seconds, warmup=5)
    return n / dt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per env")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    import numba

    version = pursuit_version()
    pursuit = bench_pursuit(args.seconds, version)
    results: dict[str, float | str | None] = {
        "parallel_env_10x5": bench_parallel(args.seconds),
        "vec_env_64x50": bench_vec(args.seconds),
        "vec_env_64x50_threads": bench_vec(args.seconds, parallel=True),
        "pursuit_v5": pursuit if version == "pursuit_v5" else f"not in this pettingzoo (measured {version})",
        "pursuit": pursuit,
        "pursuit_version": version,
    }
    maskable = bench_maskable_path(args.seconds)
    results["vec_env_64x50_maskable_path"] = maskable["wall"]
    results["vec_env_64x50_maskable_path_per_cpu_s"] = maskable["cpu"]
    results["vec_env_64x50_maskable_path_with_draw"] = maskable["with_draw"]
    results["maskable_ppo_collect_rollouts_64x50"] = bench_maskable_collect(args.seconds)
    meta = {
        "numba_threads": numba.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(unset)"),
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
        "machine": platform.processor() or platform.machine(),
    }
    if args.json:
        print(json.dumps({"agent_steps_per_s": results, **meta}))
        return
    figures = {k: v for k, v in results.items() if k not in ("pursuit_v5", "pursuit", "pursuit_version")}
    figures[version or "pursuit"] = pursuit
    for name, value in figures.items():
        text = f"{value:>14,.0f}" if isinstance(value, float) else f"  {value}"
        print(f"{name:<22} agent-steps/s {text}")
    parallel = results["parallel_env_10x5"]
    vec = results["vec_env_64x50"]
    if isinstance(pursuit, float) and isinstance(parallel, float):
        print(f"ParallelEnv / {version} per agent-step: {parallel / pursuit:.1f}x")
    print(f"VecEnv target 1,000,000: {'met' if isinstance(vec, float) and vec >= 1e6 else 'NOT met'}")
    for key in ("vec_env_64x50_maskable_path", "vec_env_64x50_maskable_path_per_cpu_s"):
        value = results[key]
        print(f"{key} target 5,000,000: {'met' if isinstance(value, float) and value >= 5e6 else 'NOT met'}")
    print(
        f"numba threads {meta['numba_threads']} (OMP_WAIT_POLICY {meta['omp_wait_policy']}), "
        f"cpus {meta['cpu_count']}, load average {tuple(round(x, 2) for x in meta['load_average'])}"
    )


if __name__ == "__main__":
    main()
