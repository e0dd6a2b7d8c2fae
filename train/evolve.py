"""Evolutionary search over 3x3 lookup-table controllers, scored in the compiled rule kernel.

A stateless 3x3 controller is one move per neighbourhood: a table of 3**8 = 6,561 entries
(:class:`ca_env.policies.table.LookupTablePolicy`). Each entry may only take a move that is legal
for its neighbourhood and, with ``--shield`` (default), also passes the local-connectivity test
(:func:`ca_env.core.local.local_safety_table`): under the paper's round-robin each move then
keeps the robot connected, so no candidate can ever split.

Every candidate is turned into a rule file (``LookupTablePolicy.to_rules``), parsed and
physics-checked by the loader (:func:`ca_env.rulelang.parse_rules`) and run by the compiled
:class:`ca_env.core.simulator.Simulator` (random round-robin) on flat robots of several sizes.
Fitness is the minimum over shapes and worlds of velocity / the 5-rule set's velocity on that
shape (same rounds, same seeds), and 0 for any split; ties break on the mean ratio.

The search is a (mu + lambda) evolution strategy: each offspring copies a parent chosen among
the mu best and re-draws a few table entries (among those with a choice of move) at random,
the result is a rule file by construction. The initial population holds the 3x3 crop of the
5-rule set (its cells at dx=+2 dropped), shielded, and random tables. Example::

    .venv/bin/python train/evolve.py --generations 200 --seed 0 --out runs/evolve/evolved.rules

``--states 2`` searches two-state controllers instead (one state bit, as the 22-rule set has): a
:class:`ca_env.policies.table.StateTable`, sparse over the 2 * 4**8 neighbourhoods of a module
(its own state, and each of the 8 cells empty, obstacle or a module in state 0 or 1), each
entry a move and a new state; neighbourhoods without an entry stay. The shield holds as before:
a state changes nothing physical, so a move is allowed where the stateless window (modules of
either state as modules) passes the local-connectivity test. A seed rule set (``--init``, the
crops; a stateless one acts alike in both states) is tabulated on every neighbourhood and
shielded, only its acting entries stored; mutations re-draw the move and the new state of
entries, mostly at neighbourhoods the robots were seen in (``--looks``), and each candidate is
written with ``when`` / ``move`` / ``set`` rules and checked by the loader. Needs ``--tasks``
(the board's cell score is the fitness). Example::

    .venv/bin/python train/evolve.py --states 2 --tasks flat-10x5,bumps-h2 --init rules/twentytwo.rules \\
        --init-eight --generations 50 --seed 1 --out runs/evolve/twostate.rules
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np

try:
    from train import common
except ImportError:  # run as a script: python train/evolve.py
    import common  # type: ignore[no-redef]

#: the 5-rule set cut to its 3x3 window (the column at dx=+2 dropped): the search's seed
FIVE_3X3 = """\
name: five-3x3
exclusive: yes

rule R1: move N
    ? . #
    . @ #
    ? ? ?

rule R2: move NE
    ? . .
    . @ #
    ? ? ?

rule R3: move E
    ? ? ?
    n @ .
    ? # #

rule R4: move SE
    ? ? ?
    n @ .
    ? # .

rule R5: move S
    ? ? ?
    # @ ?
    # . ?
"""


#: the 8-rule set cut to its 3x3 window (its cells beyond dx=+-1 dropped, so the first match
#: wins): a seed that knows the climb over bumps (R6-R8); cropped it can split, the shield then
#: keeps only its safe moves
EIGHT_3X3 = """\
name: eight-3x3
exclusive: no

rule R1: move N
    . . #
    ? @ #
    ? ? ?

rule R2: move NE
    ? . .
    . @ #
    ? ? ?

rule R3: move E
    n . ?
    n @ .
    ? # #

rule R4: move SE
    ? . n
    n @ .
    ? # .

rule R5: move S
    ? ? n
    # @ n
    # . ?

rule R6: move NW
    . # ?
    . @ n
    ? n X

rule R7: move SW
    # O #
    # @ ?
    . . ?

rule R8: move SW
    n O O
    # @ ?
    . . n
"""


@dataclass
class Config:
    """(mu + lambda) search over 3x3 lookup tables, fitness from the compiled kernel."""

    shapes: str = "3x2,6x3,10x5,20x10"
    """flat robot shapes the fitness takes the minimum over, comma separated"""
    rounds: int = 600
    """rounds per evaluation run"""
    worlds: int = 2
    """seeds (worlds) per shape in an evaluation"""
    mu: int = 4
    """parents kept each generation"""
    lam: int = 12
    """offspring per generation"""
    generations: int = 100
    """generations (the search also stops at --time-budget-s)"""
    time_budget_s: float = 0.0
    """stop after this many seconds (0: no limit)"""
    mutations: int = 3
    """mean number of table entries re-drawn per offspring (Poisson, at least 1)"""
    shield: bool = True
    """restrict every entry to split-safe moves (local_safety_table): no candidate can split"""
    steady: bool = False
    """measure velocity over the second half of each run only (a robot that only stretches east
    slows down once it is a line; a gait keeps its speed)"""
    select: Literal["min", "capped-mean"] = "min"
    """rank candidates by (min ratio, mean ratio), or by the mean over shapes of min(ratio, 1)
    first (rewards progress on any shape while the slowest is still at 0)"""
    looks: int = 8
    """times per run the modules' windows are recorded (mutations go mostly to visited entries)"""
    visited_share: float = 0.9
    """share of mutations drawn among the parent's visited table entries with a choice"""
    init: str = "baselines/learned/mppo-spaced-shield-r1.rules"
    """rule files (3x3, stateless) tabulated into the initial population, comma separated"""
    init_random: int = 4
    """random tables in the initial population (beside the 5-rule set's 3x3 crop)"""
    init_eight: bool = False
    """also seed the population with the 8-rule set's 3x3 crop (EIGHT_3X3), shielded"""
    tasks: str = ""
    """benchmark task names of --suite, comma separated (``train`` for every task of suite v2's
    train split): when given, the fitness is the board's own run score under the suite's law (v2:
    a run that splits or leaves the ground fails) on these tasks over --task-seeds, ranked by its
    mean, then its minimum (--shapes, --rounds, --steady and --select then do not apply)"""
    suite: str = "v2"
    """the benchmark suite of --tasks: v2 (its train split only, unless --allow-test-tasks) or v1
    (the suite the shipped evolved-twostate-s1 was evolved on, with v1's score)"""
    allow_test_tasks: bool = False
    """let --tasks name tasks of suite v2's test split (the board's headline is computed on them:
    a table tuned on them is not scored on held-out tasks any more)"""
    task_seeds: str = "100,101"
    """seeds of the --tasks evaluations (the board plays seeds 0-9: these are others)"""
    states: int = 1
    """module states of the controller: 1 (a 3**8 lookup table) or 2 (one state bit: a sparse
    table over the 2 * 4**8 neighbourhoods with module states, written with when/move/set rules;
    needs --tasks)"""
    seed: int = 0
    """seed of the search and of the evaluation worlds"""
    out: str = "runs/evolve/evolved.rules"
    """where the best table goes as a rule file (its log as .json beside it)"""


def allowed_moves(shield: bool) -> list[np.ndarray]:
    """Per table entry, the moves it may take (stay always among them)."""
    from ca_env.core.local import local_safety_table, neighbourhood_space
    from ca_env.policies.table import legal_masks_of

    masks = legal_masks_of(neighbourhood_space())
    if shield:
        masks = masks & local_safety_table()
    masks = masks | 1
    return [np.flatnonzero((int(m) >> np.arange(9)) & 1) for m in masks]


def five_crop_table(allowed: list[np.ndarray]) -> np.ndarray:
    """The 5-rule set's 3x3 crop tabulated, every move outside ``allowed`` replaced by stay."""
    return crop_table(FIVE_3X3, allowed)


def crop_table(text: str, allowed: list[np.ndarray]) -> np.ndarray:
    """A 3x3 rule set's table, every move outside ``allowed`` replaced by stay."""
    from ca_env.policies.rulesets import RulePolicy
    from ca_env.policies.table import LookupTablePolicy
    from ca_env.rulelang import parse_rules

    policy = RulePolicy(parse_rules(text, "<crop>"))
    moves = LookupTablePolicy.from_policy(policy).moves.copy()
    ok = np.array([m in a for m, a in zip(moves, allowed, strict=True)])
    moves[~ok] = 0
    return moves


def rules_of(genome, name: str, comment: str = ""):
    """(rule text, parsed RuleSet) of a table (stateless moves, or a StateTable); None when it
    never moves (nor changes state)."""
    from ca_env.policies.table import LookupTablePolicy
    from ca_env.rulelang import parse_rules

    try:
        if isinstance(genome, np.ndarray):
            text = LookupTablePolicy(genome, name=name).to_rules(comment=comment)
        else:
            text = genome.to_rules(name=name, comment=comment)
    except ValueError:
        return None
    return text, parse_rules(text, f"<{name}>")


def window_codes(world, num_states: int = 1) -> np.ndarray:
    """Table indices of every module's 3x3 window now: neighbourhood_space order (states
    ignored) with one state, ca_env.core.local.neighbourhood_codes order with more."""
    from ca_env.core.geometry import MODULE
    from ca_env.core.local import NEIGHBOURS, neighbourhood_codes, neighbourhoods

    b_idx = np.repeat(np.arange(world.batch), world.modules)
    i_idx = np.tile(np.arange(world.modules), world.batch)
    cats = neighbourhoods(world, b_idx, i_idx, 1)
    if num_states > 1:
        return neighbourhood_codes(cats, num_states)
    code = np.zeros(len(cats), dtype=np.int64)
    for row, col in NEIGHBOURS:
        code = code * 3 + np.minimum(cats[:, row, col], MODULE)
    return code


def velocities(
    rules, shape: str, rounds: int, worlds: int, seed: int, looks: int = 0, steady: bool = False,
    terrain: str = "flat", num_states: int = 1,
) -> tuple[np.ndarray, int, np.ndarray]:  # fmt: skip
    """Per-world velocity of a rule set (on flat ground unless ``terrain``), the number of worlds
    that split, and the table entries seen at ``looks`` evenly spaced rounds."""
    from ca_env.core.simulator import Simulator

    sim = Simulator(rules, shape=shape, terrain=terrain, batch=worlds, seed=seed)
    seen = []
    half = None
    chunks = max(looks, 2 if steady else 1)
    for k in range(chunks):
        sim.run(rounds * (k + 1) // chunks - sim.rounds)
        if looks:
            seen.append(window_codes(sim.world, num_states))
        if half is None and sim.rounds >= rounds // 2:
            half = (sim.rounds, sim.world.centroid_x().copy())
    summ = sim.summaries()
    codes = np.unique(np.concatenate(seen)) if seen else np.zeros(0, dtype=np.int64)
    velocity = np.array([s.velocity for s in summ])
    if steady and half is not None and sim.rounds > half[0]:
        velocity = (sim.world.centroid_x() - half[1]) / (sim.rounds - half[0])
    return velocity, sum(s.splits > 0 or s.components > 1 for s in summ), codes


class BoardFitness:
    """The board's run score of a candidate on tasks of ``--suite`` (``--tasks``), over seeds the
    board does not play; the windows visited come from a quarter-length run of each task."""

    def __init__(self, cfg: Config) -> None:
        from ca_env.bench.suite import get_suite

        self.cfg = cfg
        suite = get_suite(cfg.suite)
        names = [t.strip() for t in cfg.tasks.split(",") if t.strip()]
        if names == ["train"]:
            names = [t.name for t in suite.split("train")]
        by_name = {t.name: t for t in suite.tasks}
        unknown = [n for n in names if n not in by_name]
        if unknown:
            raise ValueError(f"--tasks: not suite-{cfg.suite} tasks: {', '.join(unknown)}")
        held_out = [n for n in names if by_name[n].split == "test"]
        if held_out and not cfg.allow_test_tasks:
            raise ValueError(
                f"--tasks: {', '.join(held_out)} belong to suite {cfg.suite}'s test split, which the board's "
                "headline is computed on; tune on the train split (--tasks train) or pass --allow-test-tasks"
            )
        self.tasks = [by_name[n] for n in names]
        self.seeds = [int(x) for x in cfg.task_seeds.split(",") if x.strip()]
        self.shapes = names
        self.ref = {t.name: t.v_ref for t in self.tasks}
        self.evaluations = 0
        self.module_updates = 0
        self.sim_seconds = 0.0

    def __call__(self, genome) -> tuple[float, float, dict[str, float], np.ndarray]:
        """(min cell score, mean cell score, mean score per task, table entries visited) of a
        stateless table (moves) or a two-state :class:`~ca_env.policies.table.StateTable`."""
        from ca_env.bench.protocol import evaluate_seeds
        from ca_env.bench.scoring import run_score
        from ca_env.policies.rulesets import RulePolicy

        self.evaluations += 1
        built = rules_of(genome, "candidate")
        if built is None:
            return -1000.0, -1000.0, {}, np.zeros(0, dtype=np.int64)
        rules = built[1]
        policy = RulePolicy(rules)
        start = time.perf_counter()
        cells, per_task, visited = [], {}, []
        for task in self.tasks:
            evs = evaluate_seeds(policy, task, self.seeds)
            scores = [run_score(e.metrics.as_dict(), task) for e in evs]
            cells += scores
            per_task[task.name] = float(np.mean(scores))
            self.module_updates += evs[0].metrics.modules * task.rounds * len(self.seeds)
            looked = velocities(rules, task.shape, max(1, task.rounds // 4), 1, self.seeds[0],
                                self.cfg.looks, terrain=task.resolved_terrain(),
                                num_states=self.cfg.states)  # fmt: skip
            visited.append(looked[2])
        self.sim_seconds += time.perf_counter() - start
        return float(min(cells)), float(np.mean(cells)), per_task, np.unique(np.concatenate(visited))


class Fitness:
    def __init__(self, cfg: Config) -> None:
        from ca_env.rulelang import load_rules

        self.cfg = cfg
        self.shapes = [s.strip() for s in cfg.shapes.split(",") if s.strip()]
        five = load_rules("five")
        self.ref = {
            s: float(velocities(five, s, cfg.rounds, cfg.worlds, cfg.seed, steady=cfg.steady)[0].mean())
            for s in self.shapes
        }
        self.evaluations = 0
        self.module_updates = 0
        self.sim_seconds = 0.0

    def __call__(self, moves: np.ndarray) -> tuple[float, float, dict[str, float], np.ndarray]:
        """(min ratio, mean ratio, ratio per shape, table entries the robots visited)."""
        cfg = self.cfg
        built = rules_of(moves, "candidate")
        self.evaluations += 1
        if built is None:
            return 0.0, 0.0, {}, np.zeros(0, dtype=np.int64)
        _, rules = built
        ratios: dict[str, float] = {}
        start = time.perf_counter()
        worst = np.inf
        visited = []
        for s in self.shapes:
            v, split, codes = velocities(rules, s, cfg.rounds, cfg.worlds, cfg.seed, cfg.looks, cfg.steady)
            visited.append(codes)
            w, h = (int(x) for x in s.split("x")[:2])
            self.module_updates += w * h * cfg.rounds * cfg.worlds
            ratios[s] = float(v.min() / self.ref[s])
            if split:
                ratios[s] = 0.0
            worst = min(worst, ratios[s])
        self.sim_seconds += time.perf_counter() - start
        return float(worst), float(np.mean(list(ratios.values()))), ratios, np.unique(np.concatenate(visited))


class TwoState:
    """The two-state genome (``--states 2``): allowed actions, seeds, mutation.

    A genome is a :class:`ca_env.policies.table.StateTable` over neighbourhood codes; an entry
    (move, new state) may only move where the move is legal and, with the shield, passes the
    local-connectivity test of the window read without states (modules of either state are
    modules: states change nothing physical, so the shield's argument holds unchanged).
    """

    STATES = 2

    def __init__(self, cfg: Config, tasks: list, rng: np.random.Generator) -> None:
        from ca_env.core.local import neighbourhood_space, safe_move_masks
        from ca_env.policies.table import legal_masks_of

        space = neighbourhood_space(self.STATES)
        masks = legal_masks_of(space)
        if cfg.shield:
            masks = masks & safe_move_masks(space)
        self.masks = masks | 1  # (2 * 4**8,) 9-bit masks, stay always allowed
        self.size = len(space)
        self.block = len(space) // self.STATES  # codes per own state
        self.cfg, self.tasks, self.rng = cfg, tasks, rng

    def shielded(self, table):
        """``table`` with every move outside the allowed masks replaced by stay (its state kept)."""
        from ca_env.policies.table import StateTable

        entries = {}
        for code, (move, new) in table.entries.items():
            if not (int(self.masks[code]) >> move) & 1:
                move = 0
            if move or new != code // self.block:
                entries[code] = (move, new)
        return StateTable(entries, table.states, table.letters, table.initial, table.name)

    def seed(self, rules):
        """A rule set (3x3, stateless or two-state) tabulated on every neighbourhood, shielded;
        only its acting entries are stored. (Keeping only the neighbourhoods met at round ends
        breaks a seed: under round-robin each module decides on the world as the modules before
        it in the round left it, which no snapshot between rounds shows.)"""
        from ca_env.policies.table import StateTable

        return self.shielded(StateTable.from_rules(rules, name=rules.name))

    def draw(self, code: int) -> tuple[int, int]:
        """A random allowed action (move, new state) at ``code``."""
        mask = int(self.masks[code])
        moves = [d for d in range(9) if (mask >> d) & 1]
        return int(self.rng.choice(moves)), int(self.rng.integers(self.STATES))

    def random(self, codes: np.ndarray, size: int = 256):
        """A table that acts at random at ``size`` of ``codes`` (a random table merges into about
        one rule an entry, and a rule file of thousands of rules is slow to check and to run)."""
        from ca_env.policies.table import StateTable

        picked = self.rng.choice(codes, size=min(size, len(codes)), replace=False) if len(codes) else codes
        entries = {int(k): self.draw(int(k)) for k in picked}
        return StateTable({k: v for k, v in entries.items() if v[0] or v[1] != k // self.block})

    def mutate(self, table, visited: np.ndarray):
        """Re-draw the action of a few entries: visited neighbourhoods (``--visited-share``), else
        the table's own entries; each draw differs from the entry's current action."""
        from ca_env.policies.table import StateTable

        entries = dict(table.entries)
        own_codes = np.array(sorted(entries), dtype=np.int64)
        for _ in range(max(1, self.rng.poisson(self.cfg.mutations))):
            use_visited = len(visited) and (self.rng.random() < self.cfg.visited_share or not len(own_codes))
            pool = visited if use_visited else own_codes
            if not len(pool):
                pool = np.arange(self.size)
            k = int(self.rng.choice(pool))
            own = k // self.block
            current = entries.get(k, (0, own))
            for _ in range(8):
                action = self.draw(k)
                if action != current:
                    break
            if action[0] == 0 and action[1] == own:
                entries.pop(k, None)
            else:
                entries[k] = action
        return StateTable(entries, table.states, table.letters, table.initial, table.name)


def main(cfg: Config) -> dict:
    rng = np.random.default_rng(cfg.seed)
    allowed = allowed_moves(cfg.shield)
    choice = np.array([len(a) > 1 for a in allowed])
    choice_idx = np.flatnonzero(choice)
    fitness: Fitness | BoardFitness = BoardFitness(cfg) if cfg.tasks else Fitness(cfg)
    what = "reference velocity per task" if cfg.tasks else "5-rule velocity per shape"
    space = f"{len(choice_idx)} table entries with a choice" if cfg.states == 1 else "two-state tables"
    print(f"{what}: {fitness.ref}; {space}", flush=True)

    def random_table() -> np.ndarray:
        moves = np.zeros(3**8, dtype=np.int64)
        for k in choice_idx:
            if rng.random() < 0.5:
                moves[k] = rng.choice(allowed[k])
        return moves

    def mutate(moves: np.ndarray, visited: np.ndarray) -> np.ndarray:
        child = moves.copy()
        live = visited[choice[visited]] if len(visited) else choice_idx
        for _ in range(max(1, rng.poisson(cfg.mutations))):
            pool = live if len(live) and rng.random() < cfg.visited_share else choice_idx
            k = rng.choice(pool)
            child[k] = rng.choice(allowed[k])
        return child

    def tabulated(path: str) -> np.ndarray:
        from ca_env.policies.rulesets import RulePolicy
        from ca_env.policies.table import LookupTablePolicy

        moves = LookupTablePolicy.from_policy(RulePolicy(path)).moves.copy()
        moves[[m not in a for m, a in zip(moves, allowed, strict=True)]] = 0
        return moves

    two: TwoState | None = None
    if cfg.states not in (1, 2):
        raise ValueError(f"--states must be 1 or 2, got {cfg.states}")
    if cfg.states == 2:
        if not isinstance(fitness, BoardFitness):
            raise ValueError("--states 2 needs --tasks (the board's cell score is its fitness)")
        two = TwoState(cfg, fitness.tasks, rng)

    def key(item) -> tuple[float, ...]:
        worst, mean, ratios = item[0][0], item[0][1], item[0][2]
        if cfg.tasks:
            return mean, worst
        if cfg.select == "min":
            return worst, mean
        capped = float(np.mean([min(r, 1.0) for r in ratios.values()])) if ratios else 0.0
        return capped, worst, mean

    start = time.perf_counter()
    if two is None:
        pop: list = [five_crop_table(allowed)] + [tabulated(p) for p in cfg.init.split(",") if p.strip()]
        if cfg.init_eight:
            pop.append(crop_table(EIGHT_3X3, allowed))
        pop += [random_table() for _ in range(cfg.init_random)]
    else:
        from ca_env.rulelang import load_rules, parse_rules

        seeds = [parse_rules(FIVE_3X3, "<five-3x3>")] + [
            load_rules(p) for p in cfg.init.split(",") if p.strip()
        ]
        if cfg.init_eight:
            seeds.append(parse_rules(EIGHT_3X3, "<eight-3x3>"))
        pop = [two.seed(r) for r in seeds]
        met = np.array(sorted(set().union(*(t.entries for t in pop))), dtype=np.int64)
        pop += [two.random(met) for _ in range(cfg.init_random)]
        print(f"seed tables (acting entries): "
              f"{ {r.name: len(t.entries) for r, t in zip(seeds, pop, strict=False)} } entries", flush=True)  # fmt: skip
    scored = [(fitness(m), m) for m in pop]
    initial = [{"best_min": f[0], "best_mean": f[1], "per_task": f[2]} for f, _ in scored]
    curve = []
    gen = 0
    best_seen: tuple[float, ...] = (-1.0,)
    for gen in range(cfg.generations):
        if cfg.time_budget_s and time.perf_counter() - start > cfg.time_budget_s:
            break
        scored.sort(key=key, reverse=True)
        parents = scored[: cfg.mu]
        picks = [parents[rng.integers(len(parents))] for _ in range(cfg.lam)]
        kids = [mutate(p[1], p[0][3]) if two is None else two.mutate(p[1], p[0][3]) for p in picks]
        scored = parents + [(fitness(m), m) for m in kids]
        best = max(scored, key=key)
        if key(best) > best_seen:  # keep the best so far on disk (a long search may be cut short)
            best_seen = key(best)
            built = rules_of(
                best[1], Path(cfg.out).stem, f"best so far: generation {gen}, fitness {best[0][0]:.3f}"
            )
            if built is not None:
                Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
                Path(cfg.out).with_suffix(".partial.rules").write_text(built[0], encoding="utf-8")
        curve.append(
            {"generation": gen, "evaluations": fitness.evaluations, "best_min": best[0][0], "best_mean": best[0][1],
             "wall_s": round(time.perf_counter() - start, 1)}
        )  # fmt: skip
        if gen % 5 == 0:
            print(f"gen {gen} evals {fitness.evaluations} best min {best[0][0]:.3f} mean {best[0][1]:.3f} "
                  f"{ {k: round(v, 3) for k, v in best[0][2].items()} }", flush=True)  # fmt: skip
    wall = time.perf_counter() - start
    (best_min, best_mean, ratios, _), moves = max(scored, key=key)
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if cfg.tasks:
        what = f"fitness: mean board cell score on {cfg.tasks} (seeds {cfg.task_seeds}) = {best_mean:.1f}"
    else:
        what = f"fitness: min over {cfg.shapes} of velocity / 5-rule velocity = {best_min:.3f}"
    kind = "a 3x3 lookup table" if two is None else "a two-state 3x3 table (one state bit)"
    comment = (
        f"{out.name}: {kind} found by train/evolve.py ((mu+lambda) search, compiled kernel)\n"
        f"{what}\ncommand: {' '.join(sys.argv)}"
    )
    built = rules_of(moves, out.stem, comment)
    report = {
        "config": asdict(cfg),
        "five_velocity": fitness.ref,
        "best_min_ratio": best_min,
        "best_mean_ratio": best_mean,
        "best_ratios": ratios,
        "generations": gen + 1,
        "evaluations": fitness.evaluations,
        "module_updates": fitness.module_updates,
        "module_updates_per_sim_s": round(fitness.module_updates / max(fitness.sim_seconds, 1e-9)),
        "wall_s": round(wall, 1),
        "commit": common.git_commit(),
        "command": " ".join(sys.argv),
        "curve": curve,
    }
    if two is not None:
        report["table_entries"] = len(moves.entries)
        report["initial_population"] = [
            dict(seed=name, **row)
            for name, row in zip([r.name for r in seeds] + ["random"] * cfg.init_random, initial, strict=True)
        ]
    if built is not None:
        out.write_text(built[0], encoding="utf-8")
        report["rules"] = str(out)
        report["rule_count"] = len(built[1].rules)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(json.dumps({k: v for k, v in report.items() if k != "curve"}, indent=2))
    return report


if __name__ == "__main__":
    main(common.parse_config(Config))
