"""Terrain compliance of an 8-rule set on held-out obstacle fields: one markdown row per robot.

Courses (none used by a search; obstacles start 3 columns east of the robot): bumps 1 and 3 wide
of height 1 and h-1 (two, 9 apart), a step and stairs up to h-1, and random fields up to h-1 of
seeds 21-30 (15 long). ``--seeds`` worlds each (seeds 0..S-1 of one batched Simulator, ``--seed``),
40WH + 400 rounds of random round-robin, tracked round by round (rules/tools/compliance.py).
Columns: runs that ever ended a round airborne, the worst floor lag (rounds from the first module
east of an obstacle to a module there on the ground; "never" if some run never landed), splits,
deadlocks, runs not across (a module at x <= obstacles' start + 16), and the R6/R7/R8 moves.

    .venv/bin/python rules/tools/eight_claims.py --rules eight,tests/data/adversarial/flyer.rules --seeds 16
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compliance import track  # noqa: E402

from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules

SIZES = ((3, 2), (4, 2), (4, 3), (5, 3), (6, 4), (8, 4), (10, 5))


def courses(width: int, height: int) -> list[tuple[str, list[int]]]:
    x, top = width + 3, height - 1
    out = [(f"step:x={x},h={top}", []), (f"stairs:x={x},h=1,w=3,n={top}", [])]
    for h in sorted({1, top}):
        out.append((f"bumps:x={x},h={h},w=1,gap=9,n=2", [x, x + 10]))
        out.append((f"bumps:x={x},h={h},w=3,gap=9,n=2", [x + 2, x + 14]))
    out += [(f"random:h={top},seed={s},x={x},length=15", [x + 14]) for s in range(21, 31)]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rules", default="eight")
    parser.add_argument("--seeds", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(
        "| rules | robot | courses | runs | airborne runs | worst floor lag (bound 6h) | splits | deadlocks "
        "| not across | R6 / R7 / R8 moves |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---|")
    for name in args.rules.split(","):
        rules = load_rules(name)
        for w, h in SIZES:
            runs = air = splits = dead = missed = 0
            worst, landed = 0, True
            fired = [0, 0, 0]
            for terrain, ends in courses(w, h):
                sim = Simulator(rules, shape=f"{w}x{h}", terrain=terrain, batch=args.seeds, seed=args.seed)
                t = track(sim, 40 * w * h + 400, ends)
                summaries = sim.summaries()
                runs += args.seeds
                air += int((t.airborne_rounds > 0).sum())
                lag = t.worst_floor_lag()
                landed &= lag >= 0
                worst = max(worst, lag)
                splits += sum(s.disconnected_round is not None for s in summaries)
                dead += sum(s.deadlock_round is not None for s in summaries)
                missed += int((sim.world.pos[:, :, 0].min(axis=1) <= w + 3 + 16).sum())
                for k, r in enumerate(("R6", "R7", "R8")):
                    fired[k] += sum(s.moves_per_rule.get(r, 0) for s in summaries)
            lag_text = str(worst) if landed else "never"
            print(
                f"| {rules.name} | {w}x{h} | {len(courses(w, h))} | {runs} | {air} | {lag_text} | {splits} | "
                f"{dead} | {missed} | {' / '.join(map(str, fired))} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
