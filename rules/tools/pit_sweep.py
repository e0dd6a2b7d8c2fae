"""Which robots cross floor pits up to h-1 deep without a split: one row per robot width.

Robots W x H for W in ``--widths`` and H in ``--heights``, over ``pits:x=W+3,d=D,w=P,gap=5,n=2``
for every depth D in 1..H-1 and pit width P in 1..4; ``--seeds`` worlds each (seeds 0..S-1 of one
batched Simulator, ``--seed``), 40WH + 400 rounds of random round-robin. A run fails if it splits,
deadlocks or leaves a module short of two cells past the last pit.

    .venv/bin/python rules/tools/pit_sweep.py --rules eight --seeds 64
"""

from __future__ import annotations

import argparse

from ca_env.rulelang import load_rules
from ca_env.search import Course, Weights, screen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rules", default="eight")
    parser.add_argument("--widths", default="3,4,5,6,7,8")
    parser.add_argument("--heights", default="2,3,4,5")
    parser.add_argument("--seeds", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rules = load_rules(args.rules)
    print("| rules | width | robots | cases | runs | splits | deadlocks | missed goal | cases with a split |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---|")
    for w in (int(v) for v in args.widths.split(",")):
        cases = runs = splits = deadlocks = missed = 0
        bad: list[str] = []
        heights = [int(v) for v in args.heights.split(",")]
        for h in heights:
            for d in range(1, h):
                for p in (1, 2, 3, 4):
                    terrain = f"pits:x={w + 3},d={d},w={p},gap=5,n=2"
                    course = Course.parse(
                        f"{w}x{h}@{terrain}@goal=auto",
                        rounds=40 * w * h + 400,
                        seeds=args.seeds,
                        seed0=args.seed,
                    )
                    row = screen(rules, [course], Weights()).screen[0]
                    cases += 1
                    runs += row["seeds"]
                    splits += row["splits"]
                    deadlocks += row["deadlocks"]
                    missed += row["missed_goal"]
                    if row["splits"]:
                        bad.append(f"{w}x{h} d={d},w={p} ({row['splits']})")
        robots = ", ".join(f"{w}x{h}" for h in heights)
        print(
            f"| {rules.name} | {w} | {robots} | {cases} | {runs} | {splits} | {deadlocks} | {missed} | "
            f"{'; '.join(bad) or '-'} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
