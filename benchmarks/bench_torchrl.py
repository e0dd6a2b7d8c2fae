"""Agent-steps per second through the TorchRL routes: the native env, the bare VecEnv, the generic
wrapper.

A random masked policy (a uniform legal action per module, drawn in the route's own array
library) plays on one CPU thread (numba and torch both single-threaded, the kernels serial):

* ``torchrl_env``: ``ca_env.make_torchrl`` (B worlds x N modules), ``step_and_maybe_reset`` the
  way TorchRL's collectors step it;
* ``bare_vec_env``: ``ca_env.make_vec`` (the SB3 VecEnv over the same batched core), ``step``;
* ``pettingzoo_wrapper``: TorchRL's generic ``PettingZooWrapper`` over ``ca_env.make`` (one world
  of N agents: what a TorchRL user without the native env would run; None info values are
  given as -1 first, since the wrapper cannot type them).

``--json`` prints one JSON object: those three keys in agent-steps/s, the same with ``_per_cpu_s``
(agent-steps per second of process CPU time) and the run's settings. The figures are printed,
never asserted: ``docs/torchrl.md`` keeps the table.

    OMP_WAIT_POLICY=passive .venv/bin/python benchmarks/bench_torchrl.py --json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable

os.environ.setdefault("NUMBA_NUM_THREADS", "1")  # one CPU thread, before numba is imported

import numpy as np  # noqa: E402


def _timed(run: Callable[[int], None], steps: int, agents_per_step: int, chunks: int) -> tuple[float, float]:
    """(agent-steps/s of wall time, agent-steps/s of CPU time): the best of ``chunks`` timings of
    ``steps`` steps each (on shared cores the best chunk is the one least disturbed)."""
    best_wall = best_cpu = float("inf")
    for _ in range(chunks):
        wall, cpu = time.perf_counter(), time.process_time()
        run(steps)
        best_wall = min(best_wall, time.perf_counter() - wall)
        best_cpu = min(best_cpu, time.process_time() - cpu)
    done = steps * agents_per_step
    return done / best_wall, done / max(best_cpu, 1e-9)


def bench_torchrl(
    env_id: str, worlds: int, steps: int, warmup: int, chunks: int, copy: bool
) -> tuple[float, float]:
    import torch

    import ca_env

    env = ca_env.make_torchrl(env_id, num_worlds=worlds, seed=0, copy_outputs=copy)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()

    def run(k: int) -> None:
        nonlocal td
        for _ in range(k):
            mask = td.get(("agents", "action_mask"))
            action = (torch.rand(mask.shape, generator=gen) * mask).argmax(-1)
            td.set(("agents", "action"), action)
            _, td = env.step_and_maybe_reset(td)

    run(warmup)
    return _timed(run, steps, worlds * env.modules, chunks)


def bench_vec(env_id: str, worlds: int, steps: int, warmup: int, chunks: int) -> tuple[float, float]:
    import ca_env

    env = ca_env.make_vec(env_id, num_worlds=worlds, seed=0)
    env.reset()
    rng = np.random.default_rng(0)

    def run(k: int) -> None:
        for _ in range(k):
            mask = env.action_masks()
            env.step((rng.random(mask.shape) * mask).argmax(1))

    run(warmup)
    return _timed(run, steps, env.num_envs, chunks)


def _numeric_infos(env):  # noqa: ANN001, ANN202 - a PettingZoo ParallelEnv
    """The ParallelEnv with None info values (a ``deadlock_round`` that never came) as -1:
    TorchRL's wrapper infers an info spec from the first infos and cannot type None."""
    from pettingzoo.utils.wrappers import BaseParallelWrapper

    def fix(infos: dict) -> dict:
        return {a: {k: -1 if v is None else v for k, v in info.items()} for a, info in infos.items()}

    class NumericInfos(BaseParallelWrapper):
        def reset(self, seed=None, options=None):  # noqa: ANN001, ANN202
            obs, infos = self.env.reset(seed=seed, options=options)
            return obs, fix(infos)

        def step(self, actions):  # noqa: ANN001, ANN202
            *out, infos = self.env.step(actions)
            return (*out, fix(infos))

    return NumericInfos(env)


def bench_pettingzoo_wrapper(env_id: str, steps: int, warmup: int) -> tuple[float, float]:
    import torch
    from torchrl.envs import PettingZooWrapper

    import ca_env

    env = PettingZooWrapper(_numeric_infos(ca_env.make(env_id)), use_mask=True)
    gen = torch.Generator().manual_seed(0)
    group = next(iter(env.group_map))
    agents = len(env.group_map[group])
    td = env.reset()

    def run(k: int) -> None:
        nonlocal td
        for _ in range(k):
            obs = td.get(group)
            mask = obs.get("action_mask") if "action_mask" in obs.keys() else td.get(f"{group}_action_mask")
            action = (torch.rand(mask.shape, generator=gen) * mask).argmax(-1)
            td.set((group, "action"), action)
            _, td = env.step_and_maybe_reset(td)

    run(warmup)
    return _timed(run, steps, agents, 1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="ca_env/Locomotion-v0", help="registered env id")
    parser.add_argument("--worlds", type=int, default=64, help="worlds B of the batched routes")
    parser.add_argument("--steps", type=int, default=50, help="steps a timed chunk of the batched routes")
    parser.add_argument("--chunks", type=int, default=10, help="timed chunks a route and repeat (best kept)")
    parser.add_argument("--wrapper-steps", type=int, default=30, help="timed steps of the wrapper")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many timings a route")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    best: dict[str, tuple[float, float]] = {}
    routes: dict[str, Callable[[], tuple[float, float]]] = {
        "torchrl_env": lambda: bench_torchrl(args.env, args.worlds, args.steps, 20, args.chunks, copy=True),
        "torchrl_env_shared_buffers": lambda: bench_torchrl(
            args.env, args.worlds, args.steps, 20, args.chunks, copy=False
        ),
        "bare_vec_env": lambda: bench_vec(args.env, args.worlds, args.steps, 20, args.chunks),
        "pettingzoo_wrapper": lambda: bench_pettingzoo_wrapper(args.env, args.wrapper_steps, 3),
    }
    for _ in range(max(1, args.repeats)):  # interleaved, so a busy spell hits every route alike
        for name, route in routes.items():
            wall, cpu = route()
            old = best.get(name, (0.0, 0.0))
            best[name] = (max(old[0], wall), max(old[1], cpu))
    import tensordict
    import torchrl

    import ca_env

    modules = ca_env.make_vec(args.env, num_worlds=1).modules
    out: dict[str, object] = {}
    for name, (wall, cpu) in best.items():
        out[name] = round(wall)
        out[f"{name}_per_cpu_s"] = round(cpu)
    out["torchrl_over_bare"] = round(best["torchrl_env"][0] / best["bare_vec_env"][0], 3)
    out["torchrl_over_bare_per_cpu_s"] = round(best["torchrl_env"][1] / best["bare_vec_env"][1], 3)
    out["settings"] = {
        "env": args.env,
        "worlds": args.worlds,
        "modules": modules,
        "steps": args.steps,
        "chunks": args.chunks,
        "wrapper_steps": args.wrapper_steps,
        "repeats": args.repeats,
        "threads": 1,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{args.env}: {args.worlds} worlds x {modules} modules, one thread (agent-steps/s)")
        for name in routes:
            print(f"  {name:28s} {out[name]:>12,}  wall   {out[name + '_per_cpu_s']:>12,}  per CPU s")
        print(
            f"  torchrl_env / bare_vec_env   {out['torchrl_over_bare']:>12}  wall   "
            f"{out['torchrl_over_bare_per_cpu_s']:>12}  per CPU s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
