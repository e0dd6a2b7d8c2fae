"""Print a markdown table of exhaustive verifications of rule sets over a family of obstacles.

    .venv/bin/python rules/tools/verify_sweep.py --rules eight,eight_rulesmd --family low
    .venv/bin/python rules/tools/verify_sweep.py --rules twentytwo,twentytwo_without_a5 --family high --shapes 3x2,4x2,3x3

``low``: 3x2, 4x2, 3x3, 4x3 over pits 1-3 wide, bumps 1-2 wide and steps, of every height or
depth 1..H-1 (the 8-rule set's claim). ``high``: 3x2, 4x2, 3x3 and 4x3 over walls 1 wide and
steps of height H..2H (the 22-rule set's). ``--shapes`` keeps only the robots named. Round-robin; every row is one ``ca-env verify`` command.
"""

from __future__ import annotations

import argparse

from ca_env.verify import verify

#: the sweep's bound per case (``ca-env verify`` takes the same as ``--max-states``)
DEFAULT_MAX_STATES = 5_000_000
#: the robots small enough for a full (unreduced) search of every case in a test
SMALL_SHAPES = ("3x2", "4x2", "3x3")
#: the rule sets each family's claim is about (the default of ``--rules``)
FAMILY_RULES = {"low": ("eight", "eight_rulesmd"), "high": ("twentytwo", "twentytwo_without_a5")}


def cases(family: str):
    if family == "low":
        for shape, w, h in (("3x2", 3, 2), ("4x2", 4, 2), ("3x3", 3, 3), ("4x3", 4, 3)):
            for d in range(1, h):
                for pw in (1, 2, 3):
                    yield shape, f"pits:x={w + 1},d={d},w={pw},gap=6,n=1"
                for bw in (1, 2):
                    yield shape, f"bumps:x={w + 1},h={d},w={bw},gap=6,n=1"
                yield shape, f"step:x={w + 1},h={d}"
    else:
        for shape, w, h in (("3x2", 3, 2), ("4x2", 4, 2), ("3x3", 3, 3), ("4x3", 4, 3)):
            for kind in ("wall", "step"):
                for height in range(h, 2 * h + 1):
                    yield (
                        shape,
                        (
                            f"wall:x={w + 1},h={height},w=1"
                            if kind == "wall"
                            else f"step:x={w + 1},h={height}"
                        ),
                    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rules", default=None, help="comma-separated names or paths (default: the family's)")
    p.add_argument("--family", choices=("low", "high"), required=True)
    p.add_argument("--max-states", type=int, default=DEFAULT_MAX_STATES)
    p.add_argument("--shapes", default=None, help="comma-separated robots to keep, e.g. 3x2,4x2,3x3")
    p.add_argument("--no-reduction", action="store_true", help="explore every interleaving")
    args = p.parse_args()
    names = args.rules.split(",") if args.rules else list(FAMILY_RULES[args.family])
    reduce = not args.no_reduction
    print(
        "| rules | shape | terrain | states | complete | safety | deadlock-free | progress | grounded "
        "| livelock-free | command |"
    )
    print("|---|---|---|---:|---|---|---|---|---|---|---|")
    for name in names:
        for shape, terrain in cases(args.family):
            if args.shapes is not None and shape not in args.shapes.split(","):
                continue
            r = verify(name, shape, terrain, "round-robin", max_states=args.max_states, reduce=reduce)
            v = r.verdicts
            command = f"ca-env verify --rules {name} --shape {shape} --terrain {terrain} --max-states {args.max_states}"
            command += " --no-reduction" if not reduce else ""
            print(
                f"| {r.rules} | {shape} | {terrain} | {r.states} | {'yes' if r.complete else 'no'} "
                f"| {v['safety']} | {v['deadlock_free']} | {v['progress']} | {v['grounded']} "
                f"| {v['livelock_free']} | `{command}` |",
                flush=True,
            )


if __name__ == "__main__":
    main()
