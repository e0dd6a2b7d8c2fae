"""The longest stretch of rounds without a move while states changed, in runs that moved again.

Why ``kernels.LIVELOCK_ROUNDS`` is 50: a two-state rule set changes states without moving on its
way (activation, inactivation), so a livelock threshold must sit above every such pause of a run
that goes on moving. This prints the longest pause seen per rule set over the suite's tasks and
seeds, beside the number of runs that never moved again after a pause that long (the livelocks).

    .venv/bin/python benchmarks/livelock_gaps.py --rules twentytwo --seeds 3
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from ca_env.bench.suite import get_suite
from ca_env.core import kernels as K
from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules


def gaps(rules: str, shape: str, terrain: str, rounds: int, seeds: int) -> tuple[int, int]:
    """(longest pause of a run that moved again, runs still paused at the end) over the seeds."""
    sim = Simulator(load_rules(rules), shape=shape, terrain=terrain, batch=seeds, seed=0)
    moves = sim.world.stats[:, K.S_MOVES].copy()
    changes = sim.world.stats[:, K.S_STATE_CHANGES].copy()
    pause = np.zeros(seeds, dtype=np.int64)
    longest = np.zeros(seeds, dtype=np.int64)
    for _ in range(rounds):
        sim.run(1)
        moved = sim.world.stats[:, K.S_MOVES] > moves
        changed = sim.world.stats[:, K.S_STATE_CHANGES] > changes
        ended = moved & (pause > 0)
        longest[ended] = np.maximum(longest[ended], pause[ended])
        pause = np.where(moved, 0, np.where(changed | (pause > 0), pause + 1, 0))
        moves = sim.world.stats[:, K.S_MOVES].copy()
        changes = sim.world.stats[:, K.S_STATE_CHANGES].copy()
    return int(longest.max()), int((pause >= K.LIVELOCK_ROUNDS).sum())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rules", action="append", required=True)
    p.add_argument("--suite", default="v2")
    p.add_argument("--seeds", type=int, default=3)
    args = p.parse_args()
    for rules in args.rules:
        worst, worst_task, stuck = 0, None, 0
        for task in get_suite(args.suite).tasks:
            g, s = gaps(rules, task.shape, task.resolved_terrain(), task.rounds, args.seeds)
            stuck += s
            if g > worst:
                worst, worst_task = g, task.name
        print(json.dumps({"rules": rules, "longest_pause_then_moved": worst, "task": worst_task,
                          "runs_paused_at_end": stuck, "threshold": K.LIVELOCK_ROUNDS}))  # fmt: skip


if __name__ == "__main__":
    main()
