"""Run a rule set over robot sizes x obstacle heights x seeds; report success, rounds, splits, deadlocks.

Success: every module stands at x >= ``goal`` (the first column east of the obstacle: x + w for a
wall, the step's x for a step, the course's end for a mixed course) within the round budget.
A world that split (ever, even if it later re-joined) never counts as a success.

    .venv/bin/python rules/tools/eval_rules.py --rules twentytwo --sizes 4x3,6x3,8x4,10x5,12x6 \
        --obstacle wall --heights 1,2,h,2h --seeds 64
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass

import numpy as np

from ca_env.core import kernels as K
from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules


@dataclass
class CellResult:
    rules: str
    shape: str
    terrain: str
    goal: int
    worlds: int
    success: int
    splits: int
    deadlocks: int
    rounds_median: float | None
    rounds_max: int | None

    def row(self) -> str:
        med = "-" if self.rounds_median is None else f"{self.rounds_median:.0f}"
        mx = "-" if self.rounds_max is None else str(self.rounds_max)
        return (
            f"| {self.shape} | {self.terrain} | {self.success}/{self.worlds} | {med} | {mx} "
            f"| {self.splits} | {self.deadlocks} |"
        )


def goal_of(terrain: str, shape: str) -> int:
    """First column east of the obstacle that every module must reach."""
    kind, _, rest = terrain.partition(":")
    kv = dict(re.findall(r"(\w+)=(-?\d+)", rest))
    x = int(kv.get("x", 20))
    if kind == "wall":
        return x + int(kv.get("w", 1))
    if kind == "step":
        return x
    if kind == "goal":
        raise ValueError("goal")
    return x + int(kv.get("length", 0)) if kind == "random" else x + 30


def run_cell(
    rules: str,
    shape: str,
    terrain: str,
    goal: int,
    seeds: int,
    budget: int,
    scheduler: str = "round-robin",
    seed: int = 0,
    chunk: int = 5,
) -> CellResult:
    """One (rules, shape, terrain) cell of the table, ``seeds`` worlds run as one batch."""
    sim = Simulator(
        load_rules(rules), shape=shape, terrain=terrain, batch=seeds, scheduler=scheduler, seed=seed
    )
    w = sim.world
    done_round = np.full(seeds, -1, dtype=np.int64)
    split = np.zeros(seeds, dtype=bool)
    while sim.rounds < budget:
        sim.run(min(chunk, budget - sim.rounds))
        split |= w.stats[:, K.S_SPLIT] >= 0
        reached = (w.pos[:, :, 0].min(axis=1) >= goal) & (done_round < 0) & ~split
        done_round[reached] = sim.rounds
        if (done_round >= 0).all() or ((done_round >= 0) | split).all():
            break
    ok = done_round >= 0
    dead = (w.stats[:, K.S_DEADLOCK] >= 0) & ~ok
    return CellResult(
        rules=str(rules),
        shape=shape,
        terrain=terrain,
        goal=goal,
        worlds=seeds,
        success=int(ok.sum()),
        splits=int(split.sum()),
        deadlocks=int(dead.sum()),
        rounds_median=float(np.median(done_round[ok])) if ok.any() else None,
        rounds_max=int(done_round[ok].max()) if ok.any() else None,
    )


def heights_for(spec: str, h: int) -> list[int]:
    out = []
    for tok in spec.split(","):
        tok = tok.strip()
        if tok.endswith("h"):
            out.append(int(tok[:-1] or 1) * h)
        else:
            out.append(int(tok))
    return sorted(set(v for v in out if v >= 1))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rules", default="twentytwo")
    p.add_argument("--sizes", default="4x3,6x3,8x4,10x5,12x6")
    p.add_argument("--obstacle", default="wall", help="wall (w=--width) or step")
    p.add_argument("--width", type=int, default=2)
    p.add_argument("--x", type=int, default=None, help="obstacle x (default: robot width + 4)")
    p.add_argument("--heights", default="1,h-1,h,h+1,2h")
    p.add_argument("--terrain", default=None, help="one explicit terrain spec instead of --obstacle")
    p.add_argument("--goal", type=int, default=None)
    p.add_argument("--seeds", type=int, default=64)
    p.add_argument("--budget", type=int, default=3000)
    p.add_argument("--scheduler", default="round-robin")
    args = p.parse_args()
    print("| robot | terrain | success | median rounds | max rounds | splits | deadlocks |")
    print("|---|---|---|---|---|---|---|")
    for shape in args.sizes.split(","):
        wdt, h = (int(v) for v in shape.split("x")[:2])
        x = args.x if args.x is not None else wdt + 4
        if args.terrain:
            cells = [(args.terrain, args.goal if args.goal is not None else goal_of(args.terrain, shape))]
        else:
            hs = heights_for(args.heights.replace("h-1", str(h - 1)).replace("h+1", str(h + 1)), h)
            cells = []
            for hh in hs:
                t = f"wall:x={x},h={hh},w={args.width}" if args.obstacle == "wall" else f"step:x={x},h={hh}"
                cells.append((t, goal_of(t, shape)))
        for terrain, goal in cells:
            r = run_cell(args.rules, shape, terrain, goal, args.seeds, args.budget, args.scheduler)
            print(r.row(), flush=True)


if __name__ == "__main__":
    main()
