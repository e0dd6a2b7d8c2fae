"""Search for rule sets: mutate, screen in the compiled simulator, verify the survivors.

One loop (:func:`search`): take the best rule set so far, apply one or two edits from a
:class:`MutationSpace` (flip a cell symbol, change a move within the allowed classes, drop a
rule, add one from a pool), let the loader judge the text (physics, exclusivity), screen the
candidate on every :class:`Course` (all seeds of a course in one batched
:class:`~ca_env.core.simulator.Simulator`), and, when the screen is clean and no worse than
the best, run the exhaustive verifier on each :class:`VerifyCase`. A violated case feeds back:
it moves to the front of the verification list (a regression case every later survivor must
pass first), becomes a screening course under the failing scheduler, and the rules that fire
in its shortest counterexample become the likeliest to be edited next.
"""

from __future__ import annotations

import hashlib
import json
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ca_env.core.simulator import Simulator
from ca_env.core.terrain import parse_terrain
from ca_env.core.world import parse_shape
from ca_env.rulelang import RuleSet
from ca_env.search.genome import Genome, RuleBlock, parse_genome
from ca_env.verify.report import VIOLATED, verify

ALL_MOVES = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")


@dataclass(frozen=True)
class Course:
    """A screening course: ``seeds`` worlds of ``shape`` on ``terrain`` for ``rounds`` rounds.

    Success means: one piece, never airborne (a round ending with no module touching the terrain
    fails like a split), no deadlock, and (when ``goal`` is set) every module at
    ``x >= goal`` at the end; with ``extent`` the final bounding box must also be at most
    ``W + 2`` wide and at least ``H - 1`` high (the robot regained its shape); with ``minvel``
    the mean velocity of its worlds must be at least that (a speed requirement)."""

    shape: str
    terrain: str = "flat"
    rounds: int = 400
    seeds: int = 8
    scheduler: str = "round-robin"
    goal: int | None = None
    extent: bool = False
    seed0: int = 0
    minvel: float | None = None

    @classmethod
    def parse(cls, text: str, **defaults) -> Course:
        """``SHAPE@TERRAIN[@key=value...]``, keys rounds, seeds, scheduler, goal (``auto``: two
        cells past the last change of ground height), extent (0/1), seed0, minvel."""
        parts = text.split("@")
        fields: dict = dict(defaults)
        fields["shape"] = parts[0]
        fields["terrain"] = parts[1] if len(parts) > 1 else "flat"
        for extra in parts[2:]:
            key, _, value = extra.partition("=")
            if key in ("rounds", "seeds", "seed0"):
                fields[key] = int(value)
            elif key == "scheduler":
                fields[key] = value
            elif key == "goal":
                fields[key] = auto_goal(fields["terrain"]) if value == "auto" else int(value)
            elif key == "extent":
                fields[key] = value not in ("0", "no", "")
            elif key == "minvel":
                fields[key] = float(value)
            else:
                raise ValueError(f"unknown course key {key!r} in {text!r}")
        if fields.get("goal") == "auto":
            fields["goal"] = auto_goal(fields["terrain"])
        return cls(**fields)


def auto_goal(terrain: str) -> int | None:
    """Two cells past the easternmost change of ground height (None on flat ground)."""
    ter = parse_terrain(terrain)
    solid = np.asarray(ter.solid, dtype=bool)  # (height, width), row 0 the lowest
    rows = np.arange(solid.shape[0])[:, None]
    # the surface of each column: one above its highest obstacle (pits included)
    tops = np.where(solid.any(axis=0), (np.where(solid, rows, -1)).max(axis=0) + 1, 0)
    changes = np.nonzero(tops[1:] != tops[:-1])[0]
    if len(changes) == 0:
        return None
    return int(ter.x_min + changes[-1] + 1) + 2


@dataclass(frozen=True)
class VerifyCase:
    shape: str
    terrain: str = "flat"
    scheduler: str = "round-robin"

    @classmethod
    def parse(cls, text: str) -> VerifyCase:
        """``SHAPE@TERRAIN[@SCHEDULER]``."""
        parts = text.split("@")
        return cls(
            parts[0], parts[1] if len(parts) > 1 else "flat", parts[2] if len(parts) > 2 else "round-robin"
        )


@dataclass(frozen=True)
class MutationSpace:
    """What an edit may do. ``window`` bounds a rule's pattern (cols, rows); ``moves`` the
    move classes; ``symbols`` the cell tests; ``pool`` rules that may be added."""

    symbols: tuple[str, ...] = ("?", ".", "#", "O", "n", "X")
    moves: tuple[str, ...] = ALL_MOVES
    window: tuple[int, int] = (3, 3)
    min_rules: int = 1
    max_rules: int = 64
    pool: tuple[RuleBlock, ...] = ()
    frozen: tuple[str, ...] = ()  # rule names never edited or dropped
    weights: dict[str, float] = field(
        default_factory=lambda: {"flip": 6, "move": 1, "drop": 1, "add": 1, "clone": 1}
    )


@dataclass
class Weights:
    """Cost = sum over courses of these weights times the failing fraction, minus mean velocity."""

    split: float = 100.0
    deadlock: float = 50.0
    goal: float = 20.0
    extent: float = 5.0
    slow: float = 5.0  # a course whose mean velocity is below its ``minvel``
    violated: float = 200.0
    velocity: float = 1.0


@dataclass
class Evaluation:
    cost: float
    screen: list[dict]
    verify: list[dict] = field(default_factory=list)
    clean: bool = False  # no split, deadlock or missed goal on any course

    @property
    def verified(self) -> bool:
        return self.clean and bool(self.verify) and not any(v["violated"] for v in self.verify)


def screen(rules: RuleSet, courses: Sequence[Course], weights: Weights) -> Evaluation:
    """Run every course (its seeds batched) and score it."""
    cost = 0.0
    rows = []
    velocities = []
    clean = True
    for c in courses:
        sim = Simulator(
            rules, shape=c.shape, terrain=c.terrain, batch=c.seeds, scheduler=c.scheduler, seed=c.seed0
        )
        sim.run(c.rounds)
        shp = parse_shape(c.shape)
        splits = deadlocks = missed = bad_extent = airborne = 0
        vel = 0.0
        for b in range(c.seeds):
            s = sim.summary(b)
            # a round ended with no module touching the terrain fails like a split (the v2 score)
            air = s.airborne_rounds > 0
            airborne += air
            split = s.disconnected_round is not None or air
            dead = s.deadlock_round is not None
            splits += split
            deadlocks += dead
            if c.goal is not None and int(sim.world.pos[b, :, 0].min()) < c.goal:
                missed += 1
            if c.extent:
                w, h = sim.extent(b)
                bad_extent += not (w <= shp.width + 2 and h >= shp.height - 1)
            vel += s.velocity
        n = c.seeds
        vel /= n
        velocities.append(vel)
        cost += (
            weights.split * splits / n
            + weights.deadlock * deadlocks / n
            + weights.goal * missed / n
            + weights.extent * bad_extent / n
            + (weights.slow if c.minvel is not None and vel < c.minvel else 0.0)
        )
        clean &= splits == deadlocks == missed == 0
        rows.append(
            {
                "course": _course_name(c),
                "seeds": n,
                "splits": splits,
                "airborne": airborne,
                "deadlocks": deadlocks,
                "missed_goal": missed,
                "bad_extent": bad_extent,
                "velocity": round(vel, 4),
                "slow": c.minvel is not None and vel < c.minvel,
            }
        )
    cost -= weights.velocity * (float(np.mean(velocities)) if velocities else 0.0)
    return Evaluation(cost, rows, clean=clean)


def _course_name(c: Course) -> str:
    extra = f"@goal={c.goal}" if c.goal is not None else ""
    extra += "@extent=1" if c.extent else ""
    extra += f"@minvel={c.minvel}" if c.minvel is not None else ""
    return f"{c.shape}@{c.terrain}@{c.scheduler}@rounds={c.rounds}{extra}"


def verify_cases(
    rules: RuleSet, cases: Sequence[VerifyCase], max_states: int, stop_early: bool = True
) -> list[dict]:
    """Verify each case with a state bound; a violated case carries its counterexample."""
    out = []
    for case in cases:
        res = verify(rules, case.shape, case.terrain, case.scheduler, max_states=max_states)
        violated = [p for p, v in res.verdicts.items() if v == VIOLATED]
        row: dict = {
            "case": f"{case.shape}@{case.terrain}@{case.scheduler}",
            "states": res.states,
            "complete": res.complete,
            "verdicts": dict(res.verdicts),
            "violated": violated,
        }
        if violated:
            trace = res.traces[violated[0]]
            row["trace_rules"] = sorted({s.rule for s in trace.steps if s.rule != "-"})
            row["trace_length"] = len(trace.steps)
            row["trace_start"] = trace.start_positions.tolist()
            if "deadlock_free" in violated:
                dead = res.traces["deadlock_free"]
                row["repair_rules"] = [r.text() for r in repair_rules(rules, dead, case.terrain)]
        out.append(row)
        if violated and stop_early:
            break
    return out


def repair_rules(rules: RuleSet, trace, terrain: str, window: tuple[int, int] = (3, 3)) -> list[RuleBlock]:
    """Rules that would fire in a deadlock trace's last state, one per module and action.

    Each is the module's exact window in that state (``.``, ``O``, the state letter or ``#``),
    with an action of an existing rule for a module in that state; the loader later decides
    whether it is legal and exclusive, and ``flip`` edits may generalise it.
    """
    ter = parse_terrain(terrain)
    positions = trace.steps[-1].positions if trace.steps else trace.start_positions
    states = trace.steps[-1].states if trace.steps else trace.start_states
    occupied = {(int(x), int(y)): int(st) for (x, y), st in zip(positions, states, strict=True)}
    letters = rules.state_symbols if rules.num_states > 1 else ("#",)
    actions_by_state: dict[int, set[str]] = {}
    for r in rules.rules:
        at_centre = r.cells.get((0, 0))
        for st in range(rules.num_states):
            if at_centre is None or 2 + st in at_centre:
                actions_by_state.setdefault(st, set()).add(_actions_text(rules, r))
    cols, rows_n = window
    rx, ry = cols // 2, rows_n // 2
    out = []
    for k, ((x, y), st) in enumerate(sorted(occupied.items())):
        grid = []
        for dy in range(ry, -ry - 1, -1):
            row = []
            for dx in range(-rx, rx + 1):
                p = (x + dx, y + dy)
                if (dx, dy) == (0, 0):
                    row.append("@")
                elif p in occupied:
                    row.append(letters[occupied[p]])
                elif ter.is_obstacle(*p):
                    row.append("O")
                else:
                    row.append(".")
            grid.append(tuple(row))
        for j, actions in enumerate(sorted(actions_by_state.get(st, ()))):
            out.append(RuleBlock(f"F{k}x{j}", actions, tuple(grid), "from a deadlock counterexample"))
    return out


def _actions_text(rules: RuleSet, rule) -> str:
    from ca_env.core.geometry import DIRECTION_NAMES

    parts = []
    if rule.move:
        parts.append(f"move {DIRECTION_NAMES[rule.move]}")
    if rules.num_states > 1:
        centre = rule.cells.get((0, 0))
        if centre is not None and len(centre) == 1:
            parts.append(f"when {rules.states[min(centre) - 2]}")
        if rule.set_state >= 0:
            parts.append(f"set {rules.states[rule.set_state]}")
    return ", ".join(parts)


def mutate(genome: Genome, space: MutationSpace, rng: random.Random, focus: dict[str, float]) -> Genome:
    """One edit drawn from ``space``; rules named in ``focus`` are picked more often."""
    kinds = [k for k, w in space.weights.items() if w > 0]
    kind = rng.choices(kinds, [space.weights[k] for k in kinds])[0]
    editable = [i for i, r in enumerate(genome.rules) if r.name not in space.frozen]
    rules = list(genome.rules)
    if kind == "add":
        pool = [r for r in space.pool if _fits(r, space) and r.name not in {x.name for x in rules}]
        if not pool or len(rules) >= space.max_rules:
            kind = "flip"
        else:
            rules.insert(rng.randrange(len(rules) + 1), rng.choice(pool))
            return replace(genome, rules=tuple(rules))
    if kind == "clone":
        # a copy of a rule with one to three cells changed, named after it: a new rule of the
        # same class (an exact copy would overlap its original, which exclusivity rejects)
        if len(rules) >= space.max_rules or not editable:
            kind = "flip"
        else:
            k = rng.choice(editable)
            names = {r.name for r in rules}
            copy = rules[k]
            n = 2
            while f"{copy.name}_{n}" in names:
                n += 1
            copy = replace(copy, name=f"{copy.name}_{n}", comment=f"found by search from {copy.name}")
            for _ in range(rng.randint(1, 3)):
                copy = _flip(copy, space, rng)
            rules.insert(k + 1, copy)
            return replace(genome, rules=tuple(rules))
    if kind == "drop":
        if len(rules) <= space.min_rules or not editable:
            kind = "flip"
        else:
            del rules[rng.choice(editable)]
            return replace(genome, rules=tuple(rules))
    if not editable:
        return genome
    weights = [1.0 + focus.get(genome.rules[i].name, 0.0) for i in editable]
    k = rng.choices(editable, weights)[0]
    rule = rules[k]
    if kind == "move" and rule.move is not None:
        rules[k] = rule.with_move(rng.choice([m for m in space.moves if m != rule.move] or [rule.move]))
    else:
        rules[k] = _flip(rule, space, rng)
    return replace(genome, rules=tuple(rules))


def _flip(rule: RuleBlock, space: MutationSpace, rng: random.Random) -> RuleBlock:
    cells = [(i, j) for i, row in enumerate(rule.rows) for j, s in enumerate(row) if s != "@"]
    i, j = rng.choice(cells)
    return rule.with_cell(i, j, rng.choice([s for s in space.symbols if s != rule.rows[i][j]] or ["?"]))


def _fits(rule: RuleBlock, space: MutationSpace) -> bool:
    cols, rows = space.window
    return (
        len(rule.rows) <= rows
        and all(len(r) <= cols for r in rule.rows)
        and (rule.move is None or rule.move in space.moves)
    )


def evaluate(
    genome: Genome,
    courses: Sequence[Course],
    cases: Sequence[VerifyCase],
    weights: Weights,
    max_states: int,
    always_verify: bool = False,
) -> Evaluation | None:
    rules = genome.compile()
    if rules is None:
        return None
    ev = screen(rules, courses, weights)
    if (ev.clean or always_verify) and cases:
        ev.verify = verify_cases(rules, cases, max_states)
        ev.cost += weights.violated * sum(bool(v["violated"]) for v in ev.verify)
    return ev


@dataclass
class SearchResult:
    best: Genome
    evaluation: Evaluation
    log: list[dict]
    courses: list[Course]
    cases: list[VerifyCase]

    def as_dict(self) -> dict:
        return {
            "best_cost": self.evaluation.cost,
            "best_verified": self.evaluation.verified,
            "best_screen": self.evaluation.screen,
            "best_verify": self.evaluation.verify,
            "rules": [r.name for r in self.best.rules],
            "courses": [asdict(c) for c in self.courses],
            "verify_cases": [asdict(c) for c in self.cases],
            "log": self.log,
        }


def search(
    base: Genome,
    courses: Sequence[Course],
    cases: Sequence[VerifyCase] = (),
    space: MutationSpace | None = None,
    weights: Weights | None = None,
    budget: int = 50,
    seconds: float | None = None,
    max_states: int = 200_000,
    seed: int = 0,
    feedback_seeds: int = 16,
    progress: Callable[[dict], None] | None = None,
) -> SearchResult:
    """Hill-climb from ``base`` for ``budget`` candidates (or ``seconds``); see the module doc."""
    space = space or MutationSpace()
    weights = weights or Weights()
    rng = random.Random(seed)
    courses = list(courses)
    cases = list(cases)
    focus: dict[str, float] = {}
    pool: list[RuleBlock] = list(space.pool)  # grows by the rules repairing deadlocks found
    log: list[dict] = []
    seen: set[str] = set()
    best = base
    # the base is verified even when its screen fails: its counterexamples seed the search
    best_ev = evaluate(base, courses, cases, weights, max_states, always_verify=True)
    if best_ev is None:
        raise ValueError("the base rule set does not load")
    best_screen = best_ev.cost - weights.violated * _violations(best_ev)
    began = time.perf_counter()
    log.append(_entry(0, "base", best, best_ev, True))
    _feedback(best_ev, courses, cases, focus, feedback_seeds, pool)
    for step in range(1, budget + 1):
        if seconds is not None and time.perf_counter() - began > seconds:
            break
        now = replace(space, pool=tuple(pool))
        child = mutate(best, now, rng, focus)
        if rng.random() < 0.3:
            child = mutate(child, now, rng, focus)
        key = hashlib.sha1(child.text().encode()).hexdigest()
        if key in seen:
            continue
        seen.add(key)
        rules = child.compile()
        if rules is None:
            log.append({"step": step, "outcome": "rejected by the loader"})
            continue
        ev = screen(rules, courses, weights)
        if cases:
            # verify when the screen is clean or better than the best's; otherwise assume the
            # best's verification failures (only a verification can lower that part)
            if ev.clean or ev.cost < best_screen:
                ev.verify = verify_cases(rules, cases, max_states)
                ev.cost += weights.violated * sum(bool(v["violated"]) for v in ev.verify)
            else:
                ev.cost += weights.violated * _violations(best_ev)
        screen_cost = ev.cost - weights.violated * _violations(ev)
        accepted = ev.cost <= best_ev.cost
        log.append(_entry(step, "accepted" if accepted else "worse", child, ev, accepted))
        if progress is not None:
            progress(log[-1])
        if _feedback(ev, courses, cases, focus, feedback_seeds, pool):
            # the courses changed: the best so far is scored again on them
            re = evaluate(best, courses, cases, weights, max_states, always_verify=True)
            assert re is not None
            best_ev = re
            best_screen = re.cost - weights.violated * _violations(re)
            accepted = ev.cost <= best_ev.cost
        if accepted:
            best, best_ev, best_screen = child, ev, screen_cost
    return SearchResult(best, best_ev, log, courses, cases)


def _violations(ev: Evaluation) -> int:
    return sum(bool(v["violated"]) for v in ev.verify) if ev.verify else 0


def _feedback(
    ev: Evaluation,
    courses: list[Course],
    cases: list[VerifyCase],
    focus: dict[str, float],
    seeds: int,
    pool: list[RuleBlock] | None = None,
) -> bool:
    """Turn a counterexample into a regression case, a course and a focus on its rules."""
    changed = False
    for row in ev.verify:
        if not row["violated"]:
            continue
        shape, terrain, scheduler = row["case"].split("@")
        case = VerifyCase(shape, terrain, scheduler)
        if cases and cases[0] != case:
            cases.remove(case)
            cases.insert(0, case)
        for name in row.get("trace_rules", []):
            focus[name] = focus.get(name, 0.0) + 2.0
        if pool is not None:
            for text in row.get("repair_rules", []):
                for block in parse_genome("name: x\n" + text).rules:
                    if all((b.actions, b.rows) != (block.actions, block.rows) for b in pool):
                        pool.append(replace(block, name=f"F{len(pool) + 1}"))
        course = Course(
            shape, terrain, rounds=max(50, 4 * row.get("trace_length", 10)), seeds=seeds, scheduler=scheduler
        )
        if not any((c.shape, c.terrain, c.scheduler) == (shape, terrain, scheduler) for c in courses):
            courses.append(course)
            changed = True
    return changed


def _entry(step: int, outcome: str, genome: Genome, ev: Evaluation, accepted: bool) -> dict:
    return {
        "step": step,
        "outcome": outcome,
        "cost": round(ev.cost, 4),
        "clean": ev.clean,
        "rules": len(genome.rules),
        "screen_failures": {
            r["course"]: r["splits"] + r["deadlocks"] + r["missed_goal"]
            for r in ev.screen
            if r["splits"] + r["deadlocks"] + r["missed_goal"]
        },
        "violated": [v["case"] for v in ev.verify if v["violated"]],
    }


def necessity(
    genome: Genome, courses: Sequence[Course], cases: Sequence[VerifyCase], max_states: int = 200_000
) -> dict[str, str]:
    """For each rule: what fails without it (``"loader"``, a course, a verify case), or ``""``.

    A course fails on a split, a deadlock or a missed goal, and also on a bad final extent
    (``extent``) or a mean velocity below ``minvel``, when the course asks for them."""
    out = {}
    for k, rule in enumerate(genome.rules):
        smaller = replace(genome, rules=genome.rules[:k] + genome.rules[k + 1 :])
        rules = smaller.compile()
        if rules is None:
            out[rule.name] = "loader"
            continue
        ev = screen(rules, courses, Weights())
        bad = [
            r["course"]
            for r in ev.screen
            if r["splits"] + r["deadlocks"] + r["missed_goal"] + r["bad_extent"] or r["slow"]
        ]
        if not bad and cases:
            bad = [v["case"] for v in verify_cases(rules, cases, max_states) if v["violated"]]
        out[rule.name] = bad[0] if bad else ""
    return out


def dumps_log(result: SearchResult) -> str:
    return json.dumps(result.as_dict(), indent=1)
