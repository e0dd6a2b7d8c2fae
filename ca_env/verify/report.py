"""Verdicts and counterexample traces from an exploration."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ca_env.core.geometry import DIRECTION_NAMES, DIRECTIONS
from ca_env.core.render import frame_ranges, render_ascii, render_rgb, save_gif
from ca_env.core.terrain import Terrain, parse_terrain
from ca_env.core.world import Shape, parse_shape
from ca_env.rulelang import RuleSet, load_rules
from ca_env.verify.compiled import bfs_depths
from ca_env.verify.explore import IDLE, Exploration, Explorer, VerifyError, default_max_states
from ca_env.verify.graph import (
    find_livelock_cycle,
    find_livelock_cycle_csr,
    find_non_progress_cycle,
    find_non_progress_cycle_csr,
)

HOLDS = "holds"
VIOLATED = "violated"
UNKNOWN_BOUND = "unknown (bound reached)"
UNKNOWN_INEXACT = "unknown (counterexample passes an over-approximated step)"
UNKNOWN_CEILING = "unknown (the robot rises out of the frame)"
#: What ``verify`` decides: one piece; some rule fires each round; every cycle moves east; some
#: module touches the terrain in every state; no cycle in which nothing moves (a livelock, also
#: a progress violation, named apart as issue 23's term).
PROPERTIES = ("safety", "deadlock_free", "progress", "grounded", "livelock_free")


@dataclass
class Step:
    """One transition of a trace, in world coordinates, with the module's id."""

    module: int
    rule: str  # rule name, or "-" for a round-robin turn where no rule fires
    move: str  # direction name ("stay" for a state change or an idle turn)
    at: tuple[int, int]
    round_end: bool  # this turn completed a round-robin round
    positions: np.ndarray  # (N, 2) after the step, indexed by module id
    states: np.ndarray  # (N,) after the step


@dataclass
class Trace:
    """Shortest path from the start to a bad state, or to a bad cycle (then ``cycle_start``)."""

    property: str
    description: str
    start_positions: np.ndarray
    start_states: np.ndarray
    steps: list[Step]
    cycle_start: int | None = None  # steps[cycle_start:] is the cycle

    def as_dict(self) -> dict:
        return {
            "property": self.property,
            "description": self.description,
            "cycle_start": self.cycle_start,
            "steps": [
                {
                    "module": s.module,
                    "rule": s.rule,
                    "move": s.move,
                    "at": list(s.at),
                    "round_end": s.round_end,
                }
                for s in self.steps
            ],
        }


@dataclass
class VerifyResult:
    rules: str
    shape: str
    terrain: str
    scheduler: str
    states: int
    transitions: int
    complete: bool
    exact: bool  # no over-approximated step was needed (see Explorer.successors)
    verdicts: dict[str, str]
    seconds: float  # the search and the cycle analysis, wall clock
    states_per_second: float  # states over the search's seconds alone (Exploration.seconds)
    bytes_per_state: float
    traces: dict[str, Trace] = field(default_factory=dict)
    terrain_obj: Terrain | None = field(default=None, repr=False)

    @property
    def all_hold(self) -> bool:
        return all(v == HOLDS for v in self.verdicts.values())

    @property
    def any_violated(self) -> bool:
        return any(v == VIOLATED for v in self.verdicts.values())

    def as_dict(self) -> dict:
        return {
            "rules": self.rules,
            "shape": self.shape,
            "terrain": self.terrain,
            "scheduler": self.scheduler,
            "states": self.states,
            "transitions": self.transitions,
            "complete": self.complete,
            "exact": self.exact,
            **self.verdicts,
            "seconds": round(self.seconds, 3),
            "states_per_second": round(self.states_per_second),
            "bytes_per_state": round(self.bytes_per_state, 1),
            "counterexamples": {k: t.as_dict() for k, t in self.traces.items()},
        }


def verify(
    rules: RuleSet | str | Path,
    shape: str | Shape,
    terrain: str | Terrain = "flat",
    scheduler: str = "round-robin",
    max_states: int | None = None,
    reference: bool = False,
    progress: Callable[[dict], None] | None = None,
    reduce: bool = True,
    properties: Sequence[str] | None = None,
) -> VerifyResult:
    """Explore every schedule and judge each of ``properties`` (default: all of
    :data:`PROPERTIES`) separately.

    ``max_states=None`` means :func:`default_max_states` (a bound from ``CA_ENV_MAX_BYTES``), so a
    too-large robot ends with ``unknown (bound reached)`` rather than a MemoryError.
    ``reference`` runs the slow Python search instead of the compiled one (same results).
    ``reduce`` (round-robin) applies the partial-order reduction (same verdicts, fewer states;
    ``False`` explores every interleaving). ``properties`` names the verdicts wanted, e.g.
    ``("safety", "grounded")`` for a search constraint; the others are not reported.
    """
    wanted = tuple(PROPERTIES if properties is None else properties)
    unknown = [p for p in wanted if p not in PROPERTIES]
    if unknown:
        raise VerifyError(f"unknown property {unknown[0]!r} (one of {', '.join(PROPERTIES)})")
    rule_set = rules if isinstance(rules, RuleSet) else load_rules(rules)
    shp = parse_shape(shape) if not isinstance(shape, Shape) else shape
    ter = parse_terrain(terrain) if isinstance(terrain, str) else terrain
    explorer = Explorer(rule_set, shp, ter, scheduler, reduce=reduce)
    if max_states is None:
        max_states = default_max_states()
    t0 = time.perf_counter()
    ex = explorer.explore(max_states, reference=reference, progress=progress)
    depth = _depths(ex)
    cycle = livelock = None
    if ex.edge_indptr is not None and ex.edge_weight is not None:  # the compiled search's CSR
        weights, shift = ex.edge_weight
        indptr, targets = np.asarray(ex.edge_indptr), np.asarray(ex.edge_dst)
        if "progress" in wanted:
            cycle = find_non_progress_cycle_csr(ex.num_states, indptr, targets, weights, shift, depth)
        if "livelock_free" in wanted:
            livelock = find_livelock_cycle_csr(ex.num_states, indptr, targets, weights, 1, depth)
    else:
        src, dst = np.asarray(ex.edge_src), np.asarray(ex.edge_dst)
        if "progress" in wanted:
            cycle = find_non_progress_cycle(ex.num_states, src, dst, np.asarray(ex.edge_dx), depth)
        if "livelock_free" in wanted:
            livelock = find_livelock_cycle(ex.num_states, src, dst, np.asarray(ex.edge_moved), depth)
    seconds = time.perf_counter() - t0
    undecided = UNKNOWN_BOUND if not ex.complete else None
    exact_tree = np.asarray(ex.via_exact, np.int8)
    all_exact = ex.all_exact if ex.all_exact is not None else bool(np.asarray(ex.edge_exact, np.int8).all())
    inexact: set[str] = set()
    traces: dict[str, Trace] = {}
    verdicts: dict[str, str] = {}
    if len(ex.split_states) and "safety" in wanted:
        bad = _nearest(ex.split_states, depth)
        traces["safety"] = _trace(explorer, ex, ex.path_to(bad), [], "safety", "the robot splits")
        if not exact_tree[ex.path_to(bad)].all():
            inexact.add("safety")
    if len(ex.deadlock_states) and "deadlock_free" in wanted:
        bad = _nearest(ex.deadlock_states, depth)
        what = "a whole round in which no rule fires" if explorer.round_robin else "no rule applies anywhere"
        traces["deadlock_free"] = _trace(explorer, ex, ex.path_to(bad), [], "deadlock_free", what)
        if not exact_tree[ex.path_to(bad)].all():
            inexact.add("deadlock_free")
    airborne = np.concatenate(
        [np.asarray(ex.airborne_states, np.int64), np.asarray(ex.ceiling_states, np.int64)]
    )
    if len(airborne) and "grounded" in wanted:
        bad = _nearest(airborne, depth)
        traces["grounded"] = _trace(
            explorer, ex, ex.path_to(bad), [], "grounded", "no module touches the terrain (airborne)"
        )
        if not exact_tree[ex.path_to(bad)].all():
            inexact.add("grounded")
    for prop, cyc in (("progress", cycle), ("livelock_free", livelock)):
        if cyc is None:
            continue
        total = sum(int(ex.edge_dx[e]) for e in cyc)
        head = int(ex.edge_src[cyc[0]])
        if not (exact_tree[ex.path_to(head)].all() and all(int(ex.edge_exact[e]) for e in cyc)):
            inexact.add(prop)
        moves = sum(int(ex.edge_moved[e]) for e in cyc)
        kind = "a livelock: states change, no module moves" if moves == 0 else f"{moves} moves"
        traces[prop] = _trace(
            explorer,
            ex,
            ex.path_to(head),
            cyc,
            prop,
            f"a cycle ({kind}) whose total x displacement is {total} (<= 0)",
        )
    # Above the ceiling the search stops (the frame ends): what holds below it is not proved.
    if undecided is None and len(ex.ceiling_states):
        undecided = UNKNOWN_CEILING
    for prop in wanted:
        if prop in traces:
            verdicts[prop] = UNKNOWN_INEXACT if prop in inexact else VIOLATED
        else:
            verdicts[prop] = undecided or HOLDS
    return VerifyResult(
        rules=rule_set.name,
        shape=str(shp),
        terrain=ter.spec,
        scheduler=scheduler,
        states=ex.num_states,
        transitions=ex.num_transitions,
        complete=ex.complete,
        exact=all_exact,
        verdicts=verdicts,
        seconds=seconds,
        states_per_second=ex.num_states / max(ex.seconds, 1e-9),
        bytes_per_state=ex.bytes_per_state,
        traces=traces,
        terrain_obj=ter,
    )


def _depths(ex: Exploration) -> np.ndarray:
    """BFS depth of every state (parents come before children in BFS order)."""
    return bfs_depths(np.asarray(ex.parent))


def _nearest(candidates, depth: np.ndarray) -> int:
    """The first (in BFS order) of the candidate states nearest the start."""
    cand = np.asarray(candidates, np.int64)
    return int(cand[np.argmin(depth[cand])])


def _transition(explorer: Explorer, key_from: int, key_to: int) -> tuple[int, int]:
    """(acting frame bit, rule) of one transition, re-derived from the successor function."""
    for succ, _dx, p, k, _split, _exact in explorer.successors(key_from):
        if succ == key_to:
            return p, k
    raise AssertionError("edge not produced by the successor function")  # pragma: no cover


def _trace(
    explorer: Explorer, ex: Exploration, path: list[int], cycle_edges: list[int], prop: str, what: str
) -> Trace:
    """Replay a path (and a cycle) in world coordinates, keeping module ids."""
    shape = explorer.shape
    n = shape.modules
    pos = np.array([(i % shape.width, i // shape.width) for i in range(n)], np.int64)
    states = np.full(n, explorer.rules.initial_state, np.uint8)
    start_pos, start_states = pos.copy(), states.copy()
    pairs = [(path[i], path[i + 1]) for i in range(len(path) - 1)]
    pairs += [(int(ex.edge_src[e]), int(ex.edge_dst[e])) for e in cycle_edges]
    steps: list[Step] = []
    cycle_start = None
    for n_pair, (u, v) in enumerate(pairs):
        if cycle_edges and n_pair == len(pairs) - len(cycle_edges):
            cycle_start = len(steps)
        p, k = _transition(explorer, ex.keys[u], ex.keys[v])
        fx0 = int(pos[:, 0].min()) - explorer.pad
        xr, y = explorer.cell_of(p)
        at = (fx0 + xr, y)
        hit = np.nonzero((pos[:, 0] == at[0]) & (pos[:, 1] == at[1]))[0]
        assert len(hit) == 1, f"no module at {at} in the replay"
        module = int(hit[0])
        if k == IDLE:
            # An idle step of the reduced search processes several modules at once (every one
            # that idles whatever the order): one line each, in cell order.
            boards_u, proc_u, _ = explorer.unpack(ex.keys[u])
            _, proc_v, _ = explorer.unpack(ex.keys[v])
            occ = 0
            for b in boards_u:
                occ |= b
            newly = (occ & ~proc_u) if proc_v == 0 and explorer.round_robin else (proc_v & ~proc_u)
            newly = newly or (1 << p)
            while newly:
                low = newly & -newly
                newly ^= low
                xr_i, y_i = explorer.cell_of(low.bit_length() - 1)
                at_i = (fx0 + xr_i, y_i)
                idx = np.nonzero((pos[:, 0] == at_i[0]) & (pos[:, 1] == at_i[1]))[0]
                assert len(idx) == 1, f"no module at {at_i} in the replay"
                end = explorer.round_robin and proc_v == 0 and not newly
                steps.append(Step(int(idx[0]), "-", "stay", at_i, end, pos.copy(), states.copy()))
            continue
        rule = explorer.rules.rules[k]
        rule_name, move = rule.name, DIRECTION_NAMES[rule.move]
        pos[module] += DIRECTIONS[rule.move]
        if rule.set_state >= 0:
            states[module] = rule.set_state
        _, proc, _ = explorer.unpack(ex.keys[v])
        round_end = explorer.round_robin and proc == 0
        steps.append(Step(module, rule_name, move, at, round_end, pos.copy(), states.copy()))
    return Trace(prop, what, start_pos, start_states, steps, cycle_start)


def format_trace(trace: Trace, terrain: Terrain, idle_lines: bool = True) -> str:
    """ASCII frames: the start, then one frame per move, each headed by module and rule."""
    ranges = frame_ranges([trace.start_positions, *[s.positions for s in trace.steps]], terrain)
    lines = [f"counterexample to {trace.property}: {trace.description}", "start:"]
    lines.append(render_ascii(trace.start_positions, trace.start_states, terrain, *ranges))
    rnd = 1
    round_robin = any(s.round_end or s.rule == "-" for s in trace.steps)
    for i, s in enumerate(trace.steps):
        when = f"round {rnd}, step {i + 1}" if round_robin else f"step {i + 1}"
        if trace.cycle_start is not None and i == trace.cycle_start:
            lines.append("== the cycle starts here (it returns to this state, up to translation) ==")
        if s.rule == "-":
            if idle_lines:
                lines.append(f"{when}: module {s.module} at {s.at} acts, no rule applies")
        else:
            lines.append(f"{when}: module {s.module} at {s.at} fires {s.rule} (move {s.move})")
            lines.append(render_ascii(s.positions, s.states, terrain, *ranges))
        if s.round_end:
            rnd += 1
            lines.append(f"-- end of round {rnd - 1} --")
    return "\n".join(lines)


def save_trace_gif(trace: Trace, terrain: Terrain, path: str | Path) -> None:
    frames_src = [(trace.start_positions, trace.start_states)]
    frames_src += [(s.positions, s.states) for s in trace.steps if s.rule != "-"]
    xr, yr = frame_ranges([p for p, _ in frames_src], terrain)
    frames = [render_rgb(p, s, terrain, cell_px=12, x_range=xr, y_range=yr) for p, s in frames_src]
    save_gif(frames, path, fps=4)
