"""Compiled rule tables: the data form in which the core runs a rule set.

The core never parses rule files (that is :mod:`ca_env.rulelang`'s job); it runs whatever
:class:`RuleTables` it is handed. A rule fires when, for every cell category ``c``, the window
cells holding ``c`` are outside ``forbid[k, c]`` (window laid out as bits
``(dy + radius_y) * (2 * radius_x + 1) + (dx + radius_x)``); the first rule that fires gives
the move ``moves[k]`` and the new state ``set_states[k]`` (-1 keeps the state).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ca_env.core.geometry import MAX_STATES, NUM_ACTIONS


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
