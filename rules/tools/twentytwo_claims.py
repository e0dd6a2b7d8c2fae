"""The two-state set's claims over many seeds: walls and steps of height h, 2h and 3h.

For each robot and obstacle, ``--seeds`` worlds (one batched Simulator, seeds 0..S-1 of
``--seed``), random round-robin, ``--rounds`` rounds (default 40WH + 60 x height), tracked round by
round (rules/tools/compliance.py). Columns: worlds that split, deadlocked, livelocked (no move
for 50 rounds while states change: the simulator's ``livelock_round``), did not get across (every module east of the obstacle),
and, of those across, how many regained the shape (W-2..W+2 wide, H-1..H+1 high) within
``--shape-rounds`` rounds of being wholly past the obstacle, with the median width x height of
the box at the end.

    .venv/bin/python rules/tools/twentytwo_claims.py --rules twentytwo --seeds 32
    .venv/bin/python rules/tools/twentytwo_claims.py --rules twentytwo --seeds 10000 --sizes 4x3,6x3 --multiples 3

The full count is 10,000 seeds per case (issue 27's bar where the verifier cannot decide);
tests/test_twentytwo.py runs the same cases with fewer seeds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compliance import track  # noqa: E402

from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules

SIZES = ((4, 3), (6, 3), (6, 4), (10, 5))


def cases(sizes=SIZES, multiples=(1, 2, 3)):
    for w, h in sizes:
        x = w + 3
        for k in multiples:
            yield w, h, f"wall:x={x},h={k * h},w=2", x + 1
            yield w, h, f"step:x={x},h={k * h}", None


def run_case(rules, w, h, terrain, east, seeds, seed, rounds, shape_rounds, chunk=2048):
    """Counts over ``seeds`` worlds of one case, in batches of at most ``chunk`` worlds."""
    totals = dict(worlds=0, split=0, deadlock=0, livelock=0, missed=0, in_shape=0, final=[])
    done = 0
    while done < seeds:
        n = min(chunk, seeds - done)
        sim = Simulator(rules, shape=f"{w}x{h}", terrain=terrain, batch=n, seed=seed + done)
        t = track(sim, rounds)
        goal = east if east is not None else w + 3
        across = sim.world.pos[:, :, 0].min(axis=1) > goal
        summaries = sim.summaries()
        totals["worlds"] += n
        totals["split"] += sum(s.disconnected_round is not None for s in summaries)
        totals["deadlock"] += sum(s.deadlock_round is not None for s in summaries)
        livelocked = np.array([s.livelock_round is not None for s in summaries])
        totals["livelock"] += int(livelocked.sum())
        totals["missed"] += int((~across).sum())
        lag = t.shape_lag(w, h, goal)
        totals["in_shape"] += int(((lag >= 0) & (lag <= shape_rounds)).sum())
        totals["final"].extend(map(tuple, t.extents[:, -1]))
        done += n
    return totals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rules", default="twentytwo")
    parser.add_argument("--seeds", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sizes", default=",".join(f"{w}x{h}" for w, h in SIZES))
    parser.add_argument("--multiples", default="1,2,3", help="obstacle heights as multiples of h")
    parser.add_argument("--rounds", type=int, default=0, help="0: 40WH + 60 x obstacle height")
    parser.add_argument("--shape-rounds", type=int, default=200)
    args = parser.parse_args()
    rules = load_rules(args.rules)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    print(
        f"| rules | robot | terrain | worlds | splits | deadlocks | livelocks | not across | in shape <= {args.shape_rounds} rounds | median end box |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---|")
    multiples = tuple(int(v) for v in args.multiples.split(","))
    for w, h, terrain, east in cases(sizes, multiples):
        height = int(terrain.split("h=")[1].split(",")[0])
        rounds = args.rounds or 40 * w * h + 60 * height
        r = run_case(rules, w, h, terrain, east, args.seeds, args.seed, rounds, args.shape_rounds)
        box = np.median(np.array(r["final"]), axis=0).astype(int)
        print(
            f"| {rules.name} | {w}x{h} | {terrain} | {r['worlds']} | {r['split']} | {r['deadlock']} | "
            f"{r['livelock']} | {r['missed']} | {r['in_shape']} | {box[0]}x{box[1]} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
