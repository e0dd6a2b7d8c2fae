"""Modules as separate Ray actors (``ca_env.runtime.ray_actors``): wall seconds, messages and
Ray calls per second of small runs, next to the in-process run of the same config (virtual time,
hop-by-hop flood) for messages per move and velocity.

    OMP_WAIT_POLICY=passive NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/bench_ray_actors.py \
        --shapes 3x2,4x3 --rounds 5 --seeds 3

One Ray instance (``num_cpus=2``) serves every run; each run starts its own actors (one per
module, one for the physics: ``setup_s``) and kills them after. Rows are interleaved by seed.
"""

from __future__ import annotations

import argparse
import json
import os

import ray

from ca_env.runtime.ray_actors import run_on_ray_actors
from ca_env.runtime.runner import RunConfig, run_messages

COLUMNS = (
    "shape",
    "seed",
    "where",
    "completed",
    "rounds",
    "moves",
    "velocity",
    "splits",
    "rejected_moves",
    "messages",
    "messages_per_move",
    "lock_waits_per_move",
    "aborted_turns",
    "wall_seconds",
    "setup_seconds",
    "ray_calls",
    "ray_calls_per_second",
    "hop_latency_ms",
    "physics_call_ms",  # actuation round trips only: sensor reads are a local register
    "hardware_reads",
    "hardware_pushes",
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rules", default="five")
    ap.add_argument("--shapes", default="3x2,4x3")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--time-unit", type=float, default=0.01)
    ap.add_argument("--num-cpus", type=int, default=2)
    ap.add_argument("--out", help="append one JSON object per row to this file")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f}; time unit {args.time_unit} s")
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    ray.init(num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
    rows = []
    try:
        for seed in range(args.seeds):
            for shape in args.shapes.split(","):
                cfg = RunConfig(rules=args.rules, shape=shape, rounds=args.rounds, seed=seed, flood="hops")
                actors = run_on_ray_actors(cfg, time_unit=args.time_unit)
                actors["where"] = f"{len(actors['actors'])}+1 Ray actors"
                local = run_messages(cfg)
                local["where"] = "in-process (virtual time)"
                for out in (actors, local):
                    row = {c: out.get(c, "-") for c in COLUMNS}
                    rows.append(row)
                    print("| " + " | ".join(_fmt(v) for v in row.values()) + " |", flush=True)
    finally:
        ray.shutdown()
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f}")
    if args.out:
        with open(args.out, "a", encoding="utf-8") as f:
            for row in rows:
                f.write(json.dumps({**row, "rules": args.rules, "time_unit": args.time_unit}) + "\n")


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


if __name__ == "__main__":
    main()
