"""Search for rule sets within stated constraints (``ca-env search``, see ``docs/search.md``).

Variants of a base rule file are proposed by edits from a :class:`MutationSpace`, screened in
the compiled simulator on :class:`Course` s (seeds batched), and the clean ones checked by the
exhaustive verifier on :class:`VerifyCase` s; counterexamples become regression cases, courses
and a focus for the next edits. Output: the best rule file and a JSON log.
"""

from __future__ import annotations

import argparse
import importlib.resources
import json
import sys
from pathlib import Path

from ca_env.rulelang import BUILTIN_RULE_SETS, load_rules
from ca_env.search.engine import (
    ALL_MOVES,
    Course,
    Evaluation,
    MutationSpace,
    SearchResult,
    VerifyCase,
    Weights,
    auto_goal,
    mutate,
    necessity,
    screen,
    search,
    verify_cases,
)
from ca_env.search.genome import Genome, RuleBlock, parse_genome

__all__ = [
    "ALL_MOVES",
    "Course",
    "Evaluation",
    "Genome",
    "MutationSpace",
    "RuleBlock",
    "SearchResult",
    "VerifyCase",
    "Weights",
    "add_parser",
    "auto_goal",
    "load_genome",
    "mutate",
    "necessity",
    "parse_genome",
    "screen",
    "search",
    "verify_cases",
]


def load_genome(name_or_path: str) -> Genome:
    """A shipped rule set's name or a path, as an editable :class:`Genome`."""
    load_rules(name_or_path)  # the loader's errors for a bad name or file
    if name_or_path in BUILTIN_RULE_SETS:
        resource = importlib.resources.files("ca_env.rulesets") / f"{name_or_path}.rules"
        return parse_genome(resource.read_text(encoding="utf-8"))
    return parse_genome(Path(name_or_path).read_text(encoding="utf-8"))


def courses_of_tasks(names: str, seeds: int = 8, allow_test: bool = False) -> list[Course]:
    """Screening courses from suite v2 tasks: ``train`` (its train split) or task names; each
    task's robot, terrain and rounds, its obstacle's ``pass_x`` as the goal. A task of the test
    split (the board's held-out headline) is refused unless ``allow_test``."""
    from ca_env.bench.suite import get_suite

    suite = get_suite("v2")
    chosen = suite.split("train") if names == "train" else tuple(suite.task(n) for n in _split(names))
    held = [t.name for t in chosen if t.split == "test"]
    if held and not allow_test:
        raise ValueError(
            f"--tasks: {', '.join(held)} belong to suite v2's test split (held out for the board's "
            "headline); search on the train split (--tasks train) or pass --allow-test-tasks"
        )
    return [
        Course(shape=t.shape, terrain=t.resolved_terrain(), rounds=t.rounds, seeds=seeds, goal=t.pass_x)
        for t in chosen
    ]


def held_out_tasks(courses: list[Course]) -> list[str]:
    """The suite v2 test-split tasks (same robot and terrain) among these courses."""
    from ca_env.bench.suite import get_suite

    held = {(t.shape, t.resolved_terrain()): t.name for t in get_suite("v2").split("test")}
    return [held[(c.shape, c.terrain)] for c in courses if (c.shape, c.terrain) in held]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "search",
        help="search for rule-set variants: mutate, screen in the simulator, verify survivors",
        description="Hill-climb from a base rule set (see docs/search.md).",
    )
    p.add_argument("--rules", required=True, help="base rule set: a shipped name or a .rules path")
    p.add_argument(
        "--course",
        action="append",
        default=[],
        help="SHAPE@TERRAIN[@rounds=R][@seeds=S][@scheduler=X][@goal=auto|X][@extent=1][@minvel=V] "
        "(repeatable; default: the tasks of suite v2's train split, see --tasks)",
    )
    p.add_argument(
        "--tasks",
        default=None,
        help="courses from benchmark tasks: 'train' (suite v2's train split, the default when no "
        "--course is given) or task names, comma-separated",
    )
    p.add_argument(
        "--allow-test-tasks",
        action="store_true",
        help="let a course be a task of suite v2's test split (the board's held-out headline)",
    )
    p.add_argument("--verify", action="append", default=[], help="SHAPE@TERRAIN[@SCHEDULER] (repeatable)")
    p.add_argument("--rounds", type=int, default=400, help="default rounds of a course")
    p.add_argument("--seeds", type=int, default=8, help="default seeds of a course")
    p.add_argument("--budget", type=int, default=50, help="candidates to try")
    p.add_argument("--seconds", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--max-states", type=int, default=200_000, help="state bound of each verification")
    p.add_argument("--moves", default=",".join(ALL_MOVES), help="allowed move classes, comma-separated")
    p.add_argument("--symbols", default="?,.,#,O,n,X", help="cell symbols an edit may write")
    p.add_argument("--window", default="3x3", help="largest rule pattern, COLSxROWS")
    p.add_argument("--min-rules", type=int, default=1)
    p.add_argument("--max-rules", type=int, default=64)
    p.add_argument("--pool", help="a .rules file whose rules may be added")
    p.add_argument("--freeze", default="", help="rule names never edited, comma-separated")
    p.add_argument(
        "--edits",
        default="flip=6,move=1,drop=1,add=1,clone=1",
        help="edit kinds and their weights: flip (a cell), move (within --moves), drop, add (from --pool), clone",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", help="name of the output rule set")
    p.add_argument("--out", help="write the best rule file here")
    p.add_argument("--log", help="write the JSON log here")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler=cmd_search)


def _split(text: str) -> tuple[str, ...]:
    return tuple(t for t in (s.strip() for s in text.split(",")) if t)


def cmd_search(args: argparse.Namespace) -> int:
    base = load_genome(args.rules)
    defaults = {"rounds": args.rounds, "seeds": args.seeds}
    courses = [Course.parse(c, **defaults) for c in args.course]
    held = held_out_tasks(courses)
    if held and not args.quiet:
        print(
            f"ca-env search: note: course(s) {', '.join(held)} are tasks of suite v2's test split (the "
            "board's held-out headline): a rule set tuned on them is not scored on held-out tasks",
            file=sys.stderr,
        )
    if args.tasks is not None or not courses:
        courses += courses_of_tasks(args.tasks or "train", seeds=args.seeds, allow_test=args.allow_test_tasks)
    cases = [VerifyCase.parse(v) for v in args.verify]
    cols, _, rows = args.window.partition("x")
    pool: tuple[RuleBlock, ...] = load_genome(args.pool).rules if args.pool else ()
    space = MutationSpace(
        symbols=_split(args.symbols),
        moves=_split(args.moves),
        window=(int(cols), int(rows)),
        min_rules=args.min_rules,
        max_rules=args.max_rules,
        pool=pool,
        frozen=_split(args.freeze),
        weights={k: float(v) for k, _, v in (e.partition("=") for e in _split(args.edits))},
    )

    def show(entry: dict) -> None:
        if not args.quiet:
            print(json.dumps(entry), file=sys.stderr)

    result = search(
        base,
        courses,
        cases,
        space,
        budget=args.budget,
        seconds=args.seconds,
        max_states=args.max_states,
        seed=args.seed,
        progress=show,
    )
    best = result.best.with_name(args.name) if args.name else result.best
    if args.out:
        Path(args.out).write_text(best.text())
    if args.log:
        Path(args.log).write_text(json.dumps(result.as_dict(), indent=1) + "\n")
    ev = result.evaluation
    print(
        json.dumps(
            {
                "best_cost": round(ev.cost, 4),
                "clean": ev.clean,
                "verified": ev.verified,
                "rules": len(best.rules),
                "screen": ev.screen,
                "verify": [{k: v for k, v in row.items() if k != "trace_start"} for row in ev.verify],
                "out": args.out,
            }
        )
    )
    return 0 if ev.clean and not any(v["violated"] for v in ev.verify) else 1
