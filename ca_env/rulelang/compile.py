"""Rules as written -> the bit-board tables the core runs (:class:`ca_env.core.rules.RuleTables`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol

import numpy as np

from ca_env.core.geometry import DIRECTIONS, num_categories
from ca_env.core.rules import RuleTables
from ca_env.rulelang.errors import RuleFileError

MAX_WINDOW_CELLS = 64  # one uint64 bit board per category


class CompilableRule(Protocol):
    """What compilation reads of a parsed rule (:class:`ca_env.rulelang.Rule`)."""

    @property
    def name(self) -> str: ...
    @property
    def line(self) -> int: ...
    @property
    def move(self) -> int: ...
    @property
    def set_state(self) -> int: ...
    @property
    def cells(self) -> Mapping[tuple[int, int], frozenset[int]]: ...


def compile_tables(
    name: str, source: str, rules: Sequence[CompilableRule], num_states: int, initial_state: int
) -> RuleTables:
    """Lay each rule's tests out as one forbidden-cells bit board per category."""
    offsets = [o for r in rules for o in r.cells] + [tuple(DIRECTIONS[r.move]) for r in rules]
    rx = max(1, max(abs(int(o[0])) for o in offsets))
    ry = max(1, max(abs(int(o[1])) for o in offsets))
    width = 2 * rx + 1
    if width * (2 * ry + 1) > MAX_WINDOW_CELLS:
        raise RuleFileError(
            source, rules[0].line, 1, f"patterns span {width}x{2 * ry + 1} cells; at most 64 fit"
        )
    n_cats = num_categories(num_states)
    forbid = np.zeros((len(rules), n_cats), dtype=np.uint64)
    for k, rule in enumerate(rules):
        for (dx, dy), allowed in rule.cells.items():
            bit = np.uint64(1) << np.uint64((dy + ry) * width + (dx + rx))
            for c in range(n_cats):
                if c not in allowed:
                    forbid[k, c] |= bit
    return RuleTables(
        name=name,
        rule_names=tuple(r.name for r in rules),
        num_states=num_states,
        initial_state=initial_state,
        radius_x=rx,
        radius_y=ry,
        forbid=forbid,
        moves=np.array([r.move for r in rules], dtype=np.int64),
        set_states=np.array([r.set_state for r in rules], dtype=np.int64),
    )
