"""Agent-steps per second of training, learning included: bare env, SB3 MaskablePPO, torch_ppo.

    .venv/bin/python benchmarks/bench_train.py [--cycles 2] [--threads 1] [--json]

One config for all three: 10x5 robot on flat ground, 64 worlds (3,200 module slots), r=1
observations, the local shield, team reward, rollouts of 32 steps (102,400 agent-steps), 4
epochs of 8 minibatches, a [64, 64] tanh MLP for policy and value (``train/common.py``'s
defaults). Each learner runs one warm-up rollout/update cycle, then ``--cycles`` timed ones.

* ``bare_env``: ``LatticeBatch.step`` with random legal actions, no learner (the ceiling).
* ``sb3_maskable_ppo``: ``MaskablePPO.learn`` over the SB3 VecEnv (``train/maskable_ppo.py``'s path).
* ``torch_ppo``: ``train/torch_ppo.py``'s ``Trainer.cycle`` (rollout + update) over the
  LatticeBatch arrays: the rollout samples from per-window tables of logits (no torch per step),
  the update runs the networks on the rollout's distinct windows with losses summed per group; ``torch_ppo_all_rows`` the same with ``--no-drop-forced`` (the update
  also runs over agent-steps that have a single legal action).

torch runs on ``--threads`` intra-op threads (``torch.set_num_threads``); numba on the calling
thread. Each figure is given per wall-clock second and per CPU second of this process (on a
loaded, shared machine the CPU figure is the one that says what the code costs); the load
average is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "passive")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from train import common, torch_ppo  # noqa: E402

WORLDS = 64
SHAPE = "10x5"


def _cfg(**kw) -> torch_ppo.Config:
    return torch_ppo.Config(
        shape=SHAPE, num_worlds=WORLDS, obs_range=1, net_arch="64,64", n_steps=32, n_epochs=4,
        log_every=0, progress_bar=False, eval_rounds=0, **kw,
    )  # fmt: skip


def bench_bare(seconds: float) -> float:
    cfg = _cfg()
    lat, _ = torch_ppo.make_lattice(cfg)
    rng = np.random.default_rng(0)
    _, mask, legal = lat.observe()

    def step() -> int:
        nonlocal mask, legal
        scores = rng.random(mask.shape, dtype=np.float32) * mask
        scores[:, :, 0] += 1e-6
        _, mask, legal, _, _, _ = lat.step(scores.argmax(axis=2), legal)
        return lat.batch * lat.shape.modules

    for _ in range(10):
        step()
    total, start, cpu = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        total += step()
    return total / (time.perf_counter() - start), total / (time.process_time() - cpu)


def bench_sb3(cycles: int) -> float:
    from sb3_contrib import MaskablePPO

    cfg = _cfg()
    env = common.make_env(cfg)
    kwargs = {**common.ppo_kwargs(cfg, env.num_envs), "verbose": 0}
    model = MaskablePPO("MlpPolicy", env, **kwargs)
    per = cfg.n_steps * env.num_envs
    model.learn(per)  # warm-up cycle (compiles, allocates)
    start, cpu = time.perf_counter(), time.process_time()
    model.learn(per * cycles, reset_num_timesteps=False)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    env.close()
    return per * cycles / wall, per * cycles / cpu


def bench_torch(cycles: int, drop_forced: bool) -> tuple[float, float, float]:
    trainer = torch_ppo.Trainer(_cfg(drop_forced=drop_forced))
    trainer.cycle()
    start, cpu = time.perf_counter(), time.process_time()
    collect = 0.0
    for _ in range(cycles):
        t0 = time.perf_counter()
        trainer.collect()
        collect += time.perf_counter() - t0
        trainer.update()
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    steps = cycles * trainer.cfg.n_steps * trainer.M
    return steps / wall, steps / cpu, collect / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=2, help="timed rollout/update cycles per learner")
    ap.add_argument("--seconds", type=float, default=3.0, help="seconds of the bare env run")
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (1, the trainers' default: the update's tensors are a few hundred rows, too small to split)",
    )
    ap.add_argument("--skip-sb3", action="store_true", help="leave out SB3 (slowest)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    out: dict = {
        "config": f"{SHAPE}, {WORLDS} worlds, r=1, [64, 64], shield local, 32 steps x 4 epochs x 8 minibatches",
        "torch_threads": args.threads,
        "cpu": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_average_before": os.getloadavg(),
    }
    out["bare_env"], out["bare_env_per_cpu_s"] = bench_bare(args.seconds)
    out["torch_ppo"], out["torch_ppo_per_cpu_s"], out["torch_ppo_collect_share"] = bench_torch(
        args.cycles, True
    )
    out["torch_ppo_all_rows"], out["torch_ppo_all_rows_per_cpu_s"], _ = bench_torch(args.cycles, False)
    if not args.skip_sb3:
        out["sb3_maskable_ppo"], out["sb3_maskable_ppo_per_cpu_s"] = bench_sb3(args.cycles)
    out["load_average_after"] = os.getloadavg()
    for k in ("torch_ppo", "torch_ppo_all_rows", "sb3_maskable_ppo"):
        if k in out:
            out[f"{k}_vs_bare"] = out[k] / out["bare_env"]
            out[f"{k}_vs_bare_per_cpu_s"] = out[f"{k}_per_cpu_s"] / out["bare_env_per_cpu_s"]
    out["target_500k"] = out["torch_ppo"] >= 500_000
    out["target_500k_per_cpu_s"] = out["torch_ppo_per_cpu_s"] >= 500_000
    out["target_0.25x_bare"] = out["torch_ppo_vs_bare"] >= 0.25
    out["target_0.25x_bare_per_cpu_s"] = out["torch_ppo_vs_bare_per_cpu_s"] >= 0.25
    if args.json:
        print(json.dumps(out, indent=2))
        return
    for k, v in out.items():
        if isinstance(v, float) and "vs_bare" not in k and "share" not in k:
            print(f"{k:28s} agent-steps/s {v:>12,.0f}")
        else:
            print(f"{k:28s} {v}")


if __name__ == "__main__":
    main()
