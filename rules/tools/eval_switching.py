"""Compare the 8-rule set, the 22-rule set and SwitchingPolicy on one mixed course (PolicyRunner).

.venv/bin/python rules/tools/eval_switching.py --shape 6x3 --seeds 16 --rounds 1500
"""

from __future__ import annotations

import argparse

import numpy as np

from ca_env.core import kernels as K
from ca_env.executor import PolicyRunner
from ca_env.policies import RulePolicy
from ca_env.switching import SwitchingPolicy


def mixed_course(h: int) -> tuple[str, int]:
    """Flat, then bumps of height h-1 at x=10..16, then a wall of height h+1 at x=24..25 (a map)."""
    cols = 40
    heights = [0] * cols
    for x in (10, 13, 16):
        heights[x] = max(1, h - 1)
    heights[24] = heights[25] = h + 1
    top = max(heights)
    rows = ["".join("O" if heights[x] > y else "." for x in range(cols)) for y in range(top - 1, -1, -1)]
    return "\n".join(rows), 26


def run(policy, shape: str, terrain: str, goal: int, seeds: int, rounds: int, chunk: int = 10):
    runner = PolicyRunner(policy, shape=shape, terrain=terrain, batch=seeds, seed=0)
    w = runner.world
    done = np.full(seeds, -1)
    split = np.zeros(seeds, dtype=bool)
    while runner.rounds < rounds and (done < 0).any():
        runner.run(chunk)
        split |= w.stats[:, K.S_SPLIT] >= 0
        hit = (w.pos[:, :, 0].min(axis=1) >= goal) & (done < 0) & ~split
        done[hit] = runner.rounds
    ok = done >= 0
    return int(ok.sum()), (float(np.median(done[ok])) if ok.any() else None), int(split.sum())


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--shape", default="6x3")
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--rounds", type=int, default=1500)
    p.add_argument("--map", default="/tmp/mixed_course.txt")
    a = p.parse_args()
    h = int(a.shape.split("x")[1])
    text, goal = mixed_course(h)
    with open(a.map, "w") as f:
        f.write(text + "\n")
    terrain = f"map:{a.map}"
    print(f"course (goal x >= {goal}):\n{text}")
    print("| policy | success | median rounds | splits |\n|---|---|---|---|")
    for name, pol in (
        ("eight", RulePolicy("eight")),
        ("twentytwo", RulePolicy("twentytwo")),
        ("switch", SwitchingPolicy()),
    ):
        ok, med, sp = run(pol, a.shape, terrain, goal, a.seeds, a.rounds)
        print(f"| {name} | {ok}/{a.seeds} | {med if med is None else f'{med:.0f}'} | {sp} |", flush=True)


if __name__ == "__main__":
    main()
