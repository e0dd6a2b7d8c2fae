"""Compiled rule tables: the data form in which the core runs a rule set.

The core never parses rule files (that is :mod:`ca_env.rulelang`'s job); it runs whatever
:class:`RuleTables` it is handed. A rule fires when, for every cell category ``c``, the window
cells holding ``c`` are outside ``forbid[k, c]`` (window laid out as bits
``(dy + radius_y) * (2 * radius_x + 1) + (dx + radius_x)``); the first rule that fires gives
the move ``moves[k]`` and the new state ``set_states[k]`` (-1 keeps the state).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np

from ca_env.core.geometry import MAX_STATES, MODULE, NUM_ACTIONS

#: columns of :attr:`MatchPlan.kill`: every category a grid cell can hold (MODULE + MAX_STATES),
#: rounded up to a power of two so a kernel can index by ``category & 7``
PLAN_CATEGORIES = 8
assert MODULE + MAX_STATES <= PLAN_CATEGORIES
#: a plan keeps the surviving rules in one uint64, so larger rule sets use the plain matcher
PLAN_MAX_RULES = 64


@dataclass(frozen=True, eq=False)
class MatchPlan:
    """The rule tests transposed to "which rules does this cell rule out", cells in reading order.

    ``kill[j, c]`` has bit k set when rule k forbids category ``c`` at offset ``offsets[j]``.
    A matcher ANDs the complement into the set of surviving rules cell by cell and stops as
    soon as none survives; the first surviving rule after every cell is the first match, so
    the order of the cells changes the speed only. Cells no rule tests are left out. The order
    is greedy for a robot's interior (every cell a module): a module boxed in on the cells
    its rules need free is rejected after reading those few cells (the 5-rule set: N, E, S).
    """

    offsets: np.ndarray  # (P, 2) int64 (dx, dy) of each tested cell, in reading order
    kill: np.ndarray  # (P, PLAN_CATEGORIES) uint64 rules ruled out by each category there
    all_rules: int  # bit mask of every rule
    usable: bool  # False when the rule set has more rules than a uint64 has bits


@dataclass(frozen=True, eq=False)
class RuleTables:
    """A rule set as arrays: what the kernels need, nothing about how it was written."""

    name: str
    rule_names: tuple[str, ...]
    num_states: int
    initial_state: int
    radius_x: int
    radius_y: int
    forbid: np.ndarray  # (K, C) uint64
    moves: np.ndarray  # (K,) int64 direction index
    set_states: np.ndarray  # (K,) int64, -1 keeps the state

    def __post_init__(self) -> None:
        k = len(self.rule_names)
        if self.forbid.dtype != np.uint64 or self.forbid.ndim != 2 or self.forbid.shape[0] != k:
            raise ValueError(f"rule tables {self.name}: forbid must be ({k}, C) uint64")
        if self.moves.shape != (k,) or self.set_states.shape != (k,):
            raise ValueError(f"rule tables {self.name}: moves and set_states must have {k} entries")
        if k and not ((self.moves >= 0) & (self.moves < NUM_ACTIONS)).all():
            raise ValueError(f"rule tables {self.name}: a move index is outside 0..{NUM_ACTIONS - 1}")
        if not 1 <= self.num_states <= MAX_STATES or not 0 <= self.initial_state < self.num_states:
            raise ValueError(f"rule tables {self.name}: bad state count or initial state")

    @cached_property
    def plan(self) -> MatchPlan:
        """The cell-by-cell form of :attr:`forbid` the simulator's kernel reads (derived once)."""
        return make_plan(self.forbid, self.radius_x, self.radius_y)


def make_plan(forbid: np.ndarray, rx: int, ry: int) -> MatchPlan:
    """Transpose ``forbid`` (K, C) into a :class:`MatchPlan`, reading order chosen greedily."""
    k_rules, n_cats = forbid.shape
    width = 2 * rx + 1
    cells = width * (2 * ry + 1)
    if k_rules > PLAN_MAX_RULES or k_rules == 0:
        return MatchPlan(np.zeros((0, 2), np.int64), np.zeros((0, PLAN_CATEGORIES), np.uint64), 0, False)
    kill = np.zeros((cells, PLAN_CATEGORIES), dtype=np.uint64)
    for k in range(k_rules):
        for c in range(n_cats):
            board = int(forbid[k, c])
            for p in range(cells):
                if board >> p & 1:
                    kill[p, c] |= np.uint64(1 << k)
    tested = [p for p in range(cells) if kill[p].any()]
    centre = ry * width + rx

    def expected_kills(p: int) -> float:
        """Rules ruled out at p if it is empty 40%, an obstacle 10%, a module (any state) 50%."""
        weights = [0.4, 0.1] if p != centre else [0.0, 0.0]
        modules = n_cats - MODULE
        weights += [(0.5 if p != centre else 1.0) / modules] * modules
        return sum(w * bin(int(kill[p, c])).count("1") for c, w in enumerate(weights))

    def ruled_out_by_every_module(p: int) -> int:
        """Rules ruled out at p whatever module (any state) sits there."""
        out = int(kill[p, MODULE])
        for c in range(MODULE + 1, n_cats):
            out &= int(kill[p, c])
        return out

    def distance(p: int) -> int:
        return max(abs(p % width - rx), abs(p // width - ry))

    order: list[int] = []
    alive = (1 << k_rules) - 1
    rest = list(tested)
    while rest and alive:  # cover the rules as fast as a boxed-in module would
        best = max(rest, key=lambda p: (bin(ruled_out_by_every_module(p) & alive).count("1"), -distance(p)))
        gain = ruled_out_by_every_module(best) & alive
        if not gain:
            break
        order.append(best)
        rest.remove(best)
        alive &= ~gain
    # then by the rules a cell is expected to rule out (the centre always holds a module)
    rest.sort(key=lambda p: (-expected_kills(p), distance(p), p))
    order += rest
    offsets = np.array([(p % width - rx, p // width - ry) for p in order], dtype=np.int64).reshape(-1, 2)
    return MatchPlan(offsets, np.ascontiguousarray(kill[order]), (1 << k_rules) - 1, True)


class HasRuleTables(Protocol):
    """Anything that carries compiled tables (a parsed :class:`ca_env.rulelang.RuleSet`)."""

    @property
    def tables(self) -> RuleTables: ...


def as_tables(rules: RuleTables | HasRuleTables) -> RuleTables:
    """The tables of ``rules``; a clear error for a rule-set *name*, which the core cannot load."""
    if isinstance(rules, RuleTables):
        return rules
    tables = getattr(rules, "tables", None)
    if isinstance(tables, RuleTables):
        return tables
    raise TypeError(
        f"expected compiled rules (RuleTables or a RuleSet), got {type(rules).__name__} {rules!r}; "
        "load a rule set first, e.g. ca_env.rulelang.load_rules('five')"
    )
