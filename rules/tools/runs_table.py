"""Print the runs tables of a 22-rule-style set: deadlocks and splits over many seeds on the wall
cases of issue 16, shape regained after walls, steps and plateaus, and flat 10x5 velocity.

    .venv/bin/python rules/tools/runs_table.py --rules twentytwo,twentytwo_without_a5 --seeds 10000 --shape-seeds 100

Every row is one batched ``Simulator`` (worlds 0..S-1 of ``Simulator(..., batch=S, seed=0)``),
round-robin. Shape regained: the final bounding box is at most W+2 wide and at least H-1 high
(the issue's test), measured 20*W*H rounds after the obstacle is passed (the run lasts
20*W*H + 40*h rounds); "two-sided" also asks at least W-2 wide and at most H+2 high (no tower).
"""

from __future__ import annotations

import argparse

import numpy as np

from ca_env.core import kernels as K
from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules
from ca_env.search import auto_goal

WALL_CASES = (("4x3", "wall:x=6,h=6,w=2"), ("3x3", "wall:x=5,h=5,w=1"), ("3x2", "wall:x=5,h=3,w=1"))


def run(rules, shape: str, terrain: str, seeds: int, rounds: int) -> dict:
    sim = Simulator(rules, shape=shape, terrain=terrain, batch=seeds, seed=0)
    sim.run(rounds)
    st = sim.world.stats
    w, h = (int(v) for v in shape.split("x"))
    goal = auto_goal(terrain)
    ext = np.array([sim.extent(b) for b in range(seeds)])
    issue = (ext[:, 0] <= w + 2) & (ext[:, 1] >= h - 1)
    two = issue & (ext[:, 0] >= w - 2) & (ext[:, 1] <= h + 2)
    vel = np.array([s.velocity for s in sim.summaries()])
    return {
        "splits": int((st[:, K.S_SPLIT] >= 0).sum()),
        "deadlocks": int((st[:, K.S_DEADLOCK] >= 0).sum()),
        "missed": int((sim.world.pos[:, :, 0].min(axis=1) < goal).sum()) if goal is not None else 0,
        "issue_ok": int(issue.sum()),
        "two_ok": int(two.sum()),
        "extents": sorted({(int(a), int(b)) for a, b in ext})[:4],
        "vel": float(vel.mean()),
        "ci": float(1.96 * vel.std(ddof=1) / np.sqrt(seeds)) if seeds > 1 else 0.0,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rules", required=True, help="comma-separated names or paths")
    p.add_argument("--seeds", type=int, default=10_000, help="seeds per wall case")
    p.add_argument("--shape-seeds", type=int, default=100, help="seeds per shape-regain case")
    p.add_argument("--flat-seeds", type=int, default=32)
    p.add_argument("--flat-rounds", type=int, default=2000)
    args = p.parse_args()
    for name in args.rules.split(","):
        rules = load_rules(name)
        print(f"\n{rules.name}: wall cases, {args.seeds} seeds each, 20*W*H + 40*h rounds\n")
        print("| robot | terrain | rounds | runs | deadlocks | splits | missed goal |")
        print("|---|---|---:|---:|---:|---:|---:|")
        for shape, terrain in WALL_CASES:
            w, h = (int(v) for v in shape.split("x"))
            height = int(terrain.split("h=")[1].split(",")[0])
            rounds = 20 * w * h + 40 * height
            r = run(rules, shape, terrain, args.seeds, rounds)
            print(
                f"| {shape} | {terrain} | {rounds} | {args.seeds} | {r['deadlocks']} | {r['splits']} "
                f"| {r['missed']} |",
                flush=True,
            )
        print(f"\n{rules.name}: shape regained, {args.shape_seeds} seeds each\n")
        print(
            "| robot | terrain | rounds | deadlocks | splits | missed goal | W+2 wide, H-1 high | also W-2 wide, H+2 high | extents (first 4) |"
        )
        print("|---|---|---:|---:|---:|---:|---:|---:|---|")
        for w, h in ((3, 2), (4, 3), (6, 3), (10, 5)):
            terrains = [
                (f"step:x={w + 2},h={h - 1}", h - 1),
                (f"wall:x={w + 2},h={h},w=2", h),
                (f"wall:x={w + 2},h={2 * h},w=2", 2 * h),
                (f"step:x={w + 2},h={h}", h),
                (f"step:x={w + 2},h={2 * h}", 2 * h),
                (f"wall:x={w + 2},h={h},w={2 * w}", h),
            ]
            for terrain, height in terrains:
                rounds = 20 * w * h + 40 * height
                r = run(rules, f"{w}x{h}", terrain, args.shape_seeds, rounds)
                n = args.shape_seeds
                print(
                    f"| {w}x{h} | {terrain} | {rounds} | {r['deadlocks']} | {r['splits']} | {r['missed']} "
                    f"| {r['issue_ok']}/{n} | {r['two_ok']}/{n} | {r['extents']} |",
                    flush=True,
                )
        r = run(rules, "10x5", "flat", args.flat_seeds, args.flat_rounds)
        print(
            f"\n{rules.name}: flat 10x5, {args.flat_seeds} seeds x {args.flat_rounds} rounds: velocity "
            f"{r['vel']:.4f} +- {r['ci']:.4f} (95 % interval of the mean), {r['deadlocks']} deadlocks, "
            f"{r['splits']} splits"
        )


if __name__ == "__main__":
    main()
