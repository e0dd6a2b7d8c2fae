"""Simulate a rule set over the 8-rule claim's obstacle field; print one markdown row per case.

The claim (Butler et al., section 4): every robot at least 3 wide and 2 high crosses obstacles of
height or depth up to h-1 without a split. Cases: 3x2, 4x2, 5x2, 3x3, 4x3, 5x3, 6x4, 10x5 over
``pits`` 1-3 wide, ``bumps`` 1-2 wide and a ``step``, of every height or depth 1..H-1 (96 cases),
starting two cells east of the robot; ``seeds`` worlds each (batched), 20*W*H + 300 rounds of
random round-robin. A run fails if it splits (ever), deadlocks, or leaves a module short of two
cells past the last change of ground height (``ca_env.search.auto_goal``).

    .venv/bin/python rules/tools/claim_sweep.py --rules eight,eight_rulesmd --seeds 100 [--per-shape]

``--per-shape`` prints one row per rule set and robot (its cases summed) instead of one per case.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator

from ca_env.rulelang import load_rules
from ca_env.search import Course, Weights, screen

SIZES = ((3, 2), (4, 2), (5, 2), (3, 3), (4, 3), (5, 3), (6, 4), (10, 5))


def cases(seeds: int) -> Iterator[Course]:
    for w, h in SIZES:
        x = w + 2
        for d in range(1, h):
            terrains = [f"pits:x={x},d={d},w={pw},gap=8,n=1" for pw in (1, 2, 3)]
            terrains += [f"bumps:x={x},h={d},w={bw},gap=8,n=1" for bw in (1, 2)]
            terrains.append(f"step:x={x},h={d}")
            for terrain in terrains:
                yield Course.parse(f"{w}x{h}@{terrain}@goal=auto", rounds=20 * w * h + 300, seeds=seeds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rules", default="eight", help="comma-separated names or paths")
    parser.add_argument("--seeds", type=int, default=100, help="worlds (seeds 0..S-1) per case")
    parser.add_argument("--per-shape", action="store_true", help="one row per robot, cases summed")
    args = parser.parse_args()
    first = "cases" if args.per_shape else "terrain"
    print(f"| rules | shape | {first} | runs (seeds x cases) | splits | deadlocks | missed goal |")
    print("|---|---|---|---:|---:|---:|---:|")
    totals = {}
    for name in args.rules.split(","):
        rules = load_rules(name)
        groups: dict[tuple[str, str], list[int]] = {}
        for course in cases(args.seeds):
            row = screen(rules, [course], Weights()).screen[0]
            key = (course.shape, "all") if args.per_shape else (course.shape, course.terrain)
            acc = groups.setdefault(key, [0, 0, 0, 0, 0])
            for k, v in enumerate((1, row["seeds"], row["splits"], row["deadlocks"], row["missed_goal"])):
                acc[k] += v
        for (shape, terrain), (n_cases, runs, splits, deadlocks, missed) in groups.items():
            label = f"{n_cases} (pits, bumps, step; 1..H-1)" if args.per_shape else terrain
            print(f"| {rules.name} | {shape} | {label} | {runs} | {splits} | {deadlocks} | {missed} |")
        totals[rules.name] = [sum(g[k] for g in groups.values()) for k in range(1, 5)]
    print()
    for name, (runs, splits, deadlocks, missed) in totals.items():
        print(f"{name}: {runs} runs, {splits} splits, {deadlocks} deadlocks, {missed} missed goals")


if __name__ == "__main__":
    main()
