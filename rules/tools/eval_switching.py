"""Compare the 8-rule set, the 22-rule set and SwitchingPolicy (all on PolicyRunner, random round-robin).

Courses, per robot shape (h = its height): ``mixed`` (flat, bumps of height h-1, a wall of height
h+1; goal x >= 26), the 8-rule set's own terrains, where it is competitive (bumps h-1, stairs,
a pit), and ``--layers`` stacked copies of the robot over the bumps (layers touch only through
overlapping cells: layers that move at different speeds drift apart and split the robot). A
world succeeds when every module stands at x >= goal within the budget; a world that split
(ever, also after the goal on the layered run, which plays the whole budget) never succeeds.
Then flat-ground velocity. "8-rule share": executed switcher decisions that were 8-rule moves.

    .venv/bin/python rules/tools/eval_switching.py --shapes 6x3 --seeds 16 --rounds 1000
"""

from __future__ import annotations

import argparse
import os
import tempfile
from dataclasses import dataclass

import numpy as np

from ca_env.core import kernels as K
from ca_env.core.world import parse_shape
from ca_env.policies import Policy, RulePolicy
from ca_env.policies.runner import PolicyRunner
from ca_env.policies.switching import SwitchingPolicy


def mixed_course(h: int) -> tuple[str, int]:
    """Flat, then bumps of height h-1 at x=10, 13, 16, then a wall of height h+1 at x=24..25 (a map)."""
    cols = 40
    heights = [0] * cols
    for x in (10, 13, 16):
        heights[x] = max(1, h - 1)
    heights[24] = heights[25] = h + 1
    top = max(heights)
    rows = ["".join("O" if heights[x] > y else "." for x in range(cols)) for y in range(top - 1, -1, -1)]
    return "\n".join(rows), 26


def mixed_terrain(h: int, directory: str) -> tuple[str, int]:
    """The mixed course written to a map file: (terrain spec, goal)."""
    text, goal = mixed_course(h)
    path = os.path.join(directory, f"mixed_h{h}.map")
    with open(path, "w") as f:
        f.write(text + "\n")
    return f"map:{path}", goal


def eight_courses(h: int) -> list[tuple[str, int]]:
    """Terrains the 8-rule set crosses (heights below the robot's): (spec, goal)."""
    b = max(1, h - 1)
    return [
        (f"bumps:x=10,h={b},w=1,gap=3,n=3", 24),
        ("stairs:x=10,h=1,w=3,n=3", 24),
        ("pits:x=10,d=1,w=2,gap=6,n=1", 20),
    ]


def policies() -> list[tuple[str, Policy]]:
    return [
        ("eight", RulePolicy("eight")),
        ("twentytwo", RulePolicy("twentytwo")),
        ("switch", SwitchingPolicy()),
    ]


@dataclass
class Result:
    success: int
    worlds: int
    median: float | None
    worst: int | None
    splits: int
    deadlocks: int
    share8: float | None  # fraction of executed decisions that were 8-rule moves (switcher only)


def eight_share(runner: PolicyRunner) -> float | None:
    names = runner.rule_names
    if not any(n.startswith("8:") for n in names):
        return None
    counts = runner.rule_counts.sum(axis=0)
    total = counts.sum()
    eight = sum(int(c) for n, c in zip(names, counts, strict=True) if n.startswith("8:"))
    return eight / total if total else 0.0


def run_course(
    policy: Policy,
    shape: str,
    terrain: str,
    goal: int,
    seeds: int,
    rounds: int,
    chunk: int = 5,
    full_budget: bool = False,
) -> Result:
    """Success / rounds / splits over ``seeds`` worlds (checked every ``chunk`` rounds). Stops
    once every world is done, unless ``full_budget`` (a split after the goal still counts)."""
    runner = PolicyRunner(policy, shape=shape, terrain=terrain, batch=seeds, seed=0)
    w = runner.world
    done = np.full(seeds, -1)
    split = np.zeros(seeds, dtype=bool)
    while runner.rounds < rounds and (full_budget or ((done < 0) & ~split).any()):
        runner.run(chunk)
        split |= w.stats[:, K.S_SPLIT] >= 0
        hit = (w.pos[:, :, 0].min(axis=1) >= goal) & (done < 0) & ~split
        done[hit] = runner.rounds
    ok = (done >= 0) & ~split
    stuck = (w.stats[:, K.S_DEADLOCK] >= 0) & ~ok
    return Result(
        success=int(ok.sum()),
        worlds=seeds,
        median=float(np.median(done[ok])) if ok.any() else None,
        worst=int(done[ok].max()) if ok.any() else None,
        splits=int(split.sum()),
        deadlocks=int(stuck.sum()),
        share8=eight_share(runner),
    )


def flat_velocity(
    policy: Policy, shape: str, seeds: int, rounds: int
) -> tuple[float, float, int, float | None]:
    """(mean velocity, min velocity, splits, 8-rule share) on flat ground."""
    runner = PolicyRunner(policy, shape=shape, terrain="flat", batch=seeds, seed=0)
    runner.run(rounds)
    v = np.array([s.velocity for s in runner.summaries()])
    splits = int((runner.world.stats[:, K.S_SPLIT] >= 0).sum())
    return float(v.mean()), float(v.min()), splits, eight_share(runner)


def _fmt(x: float | None, spec: str = ".0f") -> str:
    return "-" if x is None else format(x, spec)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shapes", default="6x3", help="robot shapes, comma-separated (default 6x3)")
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--rounds", type=int, default=1000, help="round budget per course")
    p.add_argument("--no-eight-courses", action="store_true", help="only the mixed course")
    p.add_argument("--layers", type=int, default=3, help="layers of the stacked run over bumps (0: skip)")
    p.add_argument("--flat-shape", default="10x5", help="shape for the flat velocity ('' to skip)")
    p.add_argument("--flat-rounds", type=int, default=600)
    p.add_argument("--flat-seeds", type=int, default=8)
    a = p.parse_args()
    shapes = [s for s in a.shapes.split(",") if s]
    for s in shapes:
        parse_shape(s)  # clear error on a bad shape before anything runs
    with tempfile.TemporaryDirectory() as tmp:
        print(
            "| robot | course | policy | success | median rounds | max rounds | splits | deadlocks | 8-rule share |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        for shape in shapes:
            h = parse_shape(shape).height
            courses = [(f"mixed (flat, bumps h={max(1, h - 1)}, wall h={h + 1})", *mixed_terrain(h, tmp))]
            if not a.no_eight_courses:
                courses += [(spec, spec, goal) for spec, goal in eight_courses(h)]
            runs = [(shape, label, terrain, goal, False) for label, terrain, goal in courses]
            if a.layers > 0:  # the whole budget: layers that drift apart split after the goal
                spec, goal = eight_courses(h)[0]
                runs.append(
                    (f"{shape}x{a.layers}", f"{spec}, {a.layers} layers, whole budget", spec, goal, True)
                )
            for robot, label, terrain, goal, full in runs:
                for name, pol in policies():
                    r = run_course(pol, robot, terrain, goal, a.seeds, a.rounds, full_budget=full)
                    print(
                        f"| {robot} | {label} (goal x>={goal}) | {name} | {r.success}/{r.worlds} | {_fmt(r.median)} "
                        f"| {_fmt(r.worst)} | {r.splits} | {r.deadlocks} | {_fmt(r.share8, '.2f')} |",
                        flush=True,
                    )
    if a.flat_shape:
        print(f"\nflat {a.flat_shape}, {a.flat_seeds} seeds x {a.flat_rounds} rounds:")
        print("| policy | mean velocity | min velocity | splits | 8-rule share |\n|---|---|---|---|---|")
        for name, pol in policies():
            v, vmin, sp, share = flat_velocity(pol, a.flat_shape, a.flat_seeds, a.flat_rounds)
            print(f"| {name} | {v:.4f} | {vmin:.4f} | {sp} | {_fmt(share, '.2f')} |", flush=True)


if __name__ == "__main__":
    main()
