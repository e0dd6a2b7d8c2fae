"""Search for an 8-rule set that both complies with the terrain and never splits over pits.

`ca-env search` with its default weights finds flyers (a split costs 100, a bad final extent
only 5, so the cheapest way off the pit splits is to stop stepping down: docs/search.md). This
driver runs the same hill-climber (``ca_env.search.search``) with the extent check as a hard
constraint: every bump and step course has ``extent=1`` (final box at most W+2 wide and at
least H-1 high, which a robot riding on at the obstacle's height fails), weighted 1000 per
course (``--extent-weight``; with 300 the search gave up compliance on two courses to stop the
splits on five), far above a split (100); a deadlock (150) or a missed goal (100) costs more
than a split, so that standing still is no way out either. Base: rules.md's reconstruction (``eight_rulesmd``), which complies and splits
narrow robots on pits; only cell flips (the eight moves stay), window 4 columns x 3 rows.

    .venv/bin/python rules/tools/eight_search.py --seed 1 --seconds 420 [--freeze R1,R2,R3,R4,R5]
    .venv/bin/python rules/tools/eight_search.py --base BEST.rules --airborne --freeze R1,R2,R3,R4,R5

``--airborne`` tracks every bump and step course round by round and charges worlds that ever end
a round with no module touching the terrain (issue 23's airborne round), and adds pits wider
than the robot.

Prints one JSON line: the best cost, its screen rows, and where it wrote the rule file.
None of these courses is used by tests/test_eight.py (its obstacles start 3 columns east of
the robot; these start 2 east, as in the claim sweep).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ca_env.core.simulator import Simulator
from ca_env.rulelang import RuleSet
from ca_env.search import Course, MutationSpace, VerifyCase, engine, load_genome, search
from ca_env.search.engine import Evaluation, Weights, dumps_log

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compliance import track  # noqa: E402

#: cost of a course whose every world ends some round airborne (a fraction costs its share)
AIRBORNE_WEIGHT = 1000.0
_plain_screen = engine.screen


def compliant_screen(rules: RuleSet, courses, weights: Weights) -> Evaluation:
    """engine.screen, plus: on every bump and step course, the worlds that ever end a round with
    no module touching the terrain (tracked round by round) cost ``AIRBORNE_WEIGHT`` x fraction."""
    ev = _plain_screen(rules, courses, weights)
    for c, row in zip(courses, ev.screen, strict=True):
        if c.terrain.startswith(("bumps", "step")):
            sim = Simulator(rules, shape=c.shape, terrain=c.terrain, batch=c.seeds, seed=c.seed0)
            air = int((track(sim, c.rounds).airborne_rounds > 0).sum())
            row["airborne"] = air
            ev.cost += AIRBORNE_WEIGHT * air / c.seeds
            ev.clean = ev.clean and air == 0
    return ev


PIT_COURSES = [
    "3x2@pits:x=5,d=1,w=2,gap=6,n=1@seeds=16@rounds=300@goal=auto",
    "4x2@pits:x=6,d=1,w=3,gap=6,n=1@seeds=16@rounds=300@goal=auto",
    "3x3@pits:x=5,d=2,w=2,gap=6,n=1@seeds=16@rounds=400@goal=auto",
    "4x3@pits:x=6,d=2,w=3,gap=6,n=1@seeds=16@rounds=400@goal=auto",
    "5x4@pits:x=7,d=3,w=3,gap=6,n=1@seeds=8@rounds=700@goal=auto",
]
WIDE_PIT_COURSES = [  # with --airborne: pits wider than the robot
    "3x2@pits:x=5,d=1,w=4,gap=6,n=1@seeds=16@rounds=300@goal=auto",
    "3x3@pits:x=5,d=2,w=5,gap=6,n=1@seeds=16@rounds=400@goal=auto",
]
COMPLY_COURSES = [
    "3x2@bumps:x=5,h=1,w=1,gap=6,n=1@seeds=8@rounds=300@goal=auto@extent=1",
    "3x3@bumps:x=5,h=2,w=2,gap=6,n=1@seeds=8@rounds=400@goal=auto@extent=1",
    "6x4@bumps:x=8,h=3,w=1,gap=6,n=1@seeds=8@rounds=600@goal=auto@extent=1",
    "4x3@step:x=6,h=2@seeds=8@rounds=400@goal=auto@extent=1",
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", default="eight_rulesmd")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--seconds", type=float, default=420.0)
    parser.add_argument("--budget", type=int, default=2000)
    parser.add_argument("--freeze", default="")
    parser.add_argument("--out", default="eight_search.rules")
    parser.add_argument("--extent-weight", type=float, default=1000.0)
    parser.add_argument("--log", default="", help="write the search's JSON log here")
    parser.add_argument(
        "--airborne", action="store_true", help="also track contact round by round (and add wide pits)"
    )
    args = parser.parse_args()
    extra = WIDE_PIT_COURSES if args.airborne else []
    courses = [Course.parse(c) for c in PIT_COURSES + extra + COMPLY_COURSES]
    if args.airborne:
        engine.screen = compliant_screen  # search() screens through the module's function
    cases = [VerifyCase.parse("3x2@pits:x=4,d=1,w=2,gap=6,n=1")]
    space = MutationSpace(
        symbols=("?", ".", "#", "O", "n", "X"),
        window=(4, 3),
        weights={"flip": 1.0},
        min_rules=8,
        max_rules=8,
        frozen=tuple(f for f in args.freeze.split(",") if f),
    )
    weights = Weights(split=100.0, deadlock=150.0, goal=100.0, extent=args.extent_weight)
    result = search(
        load_genome(args.base),
        courses,
        cases,
        space,
        weights=weights,
        budget=args.budget,
        seconds=args.seconds,
        max_states=500_000,
        seed=args.seed,
    )
    best = result.best.with_name("eight_search")
    with open(args.out, "w", encoding="utf-8") as fh:
        fh.write(best.text())
    if args.log:
        with open(args.log, "w", encoding="utf-8") as fh:
            fh.write(dumps_log(result))
    accepted = sum(1 for e in result.log if e.get("outcome") == "accepted")
    print(
        json.dumps(
            {
                "cost": round(result.evaluation.cost, 4),
                "candidates": len(result.log) - 1,
                "accepted": accepted,
                "screen": result.evaluation.screen,
                "verify": result.evaluation.verify,
                "out": args.out,
            }
        )
    )


if __name__ == "__main__":
    main()
