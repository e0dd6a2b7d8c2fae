"""Policies as rules: tabulate a deterministic 3x3 policy and export it in the rule language.

A deterministic policy that reads only the 3x3 Moore neighbourhood has a finite input space:
each of the 8 neighbours is empty, obstacle or a module in one of S states, and the module
itself is in one of S states, so there are ``(2 + S)**8 * S`` inputs (6,561 when S = 1).
Evaluating the policy once on all of them gives a lookup table that runs at rule-set speed,
and merging table entries that differ in one cell gives a rule file people can read, check
with the loader and run in the compiled kernel.
"""

from __future__ import annotations

from pathlib import Path

import numba as nb
import numpy as np

from ca_env.core import kernels as K
from ca_env.core.geometry import DIRECTION_NAMES, EMPTY, MODULE, OBSTACLE
from ca_env.core.local import NEIGHBOURS, neighbourhood_space
from ca_env.policies.base import Decision, Policy

#: rule-language symbol for each set of categories a merged cell may take (stateless sets)
_SYMBOLS = {
    frozenset({EMPTY}): ".",
    frozenset({OBSTACLE}): "O",
    frozenset({MODULE}): "#",
    frozenset({EMPTY, OBSTACLE}): "n",
    frozenset({OBSTACLE, MODULE}): "X",
    frozenset({EMPTY, OBSTACLE, MODULE}): "?",
}


@nb.njit(cache=True)
def _window_legal_masks(windows, out):
    cells = np.empty((1, 1, 3, 3), dtype=np.uint8)
    for m in range(windows.shape[0]):
        cells[0, 0] = windows[m]
        out[m] = K.legal_mask(cells, 0, 0, 1, 1)


def legal_masks_of(windows: np.ndarray) -> np.ndarray:
    """Legal-move masks of the centre module of (M, >=3, >=3) neighbourhoods."""
    r = (windows.shape[1] - 1) // 2
    core = np.ascontiguousarray(windows[:, r - 1 : r + 2, r - 1 : r + 2], dtype=np.uint8)
    out = np.empty(len(core), dtype=np.int64)
    _window_legal_masks(core, out)
    return out


def _codes(windows: np.ndarray) -> np.ndarray:
    """Base-3 index of each 3x3 neighbourhood's 8 outer cells, the order of neighbourhood_space."""
    r = (windows.shape[1] - 1) // 2
    code = np.zeros(len(windows), dtype=np.int64)
    for row, col in NEIGHBOURS:
        code = code * 3 + np.minimum(windows[:, r - 1 + row, r - 1 + col], MODULE)
    return code


class LookupTablePolicy(Policy):
    """A stateless 3x3 policy as a table: one move per neighbourhood."""

    radius = 1
    pure = True

    def __init__(self, moves: np.ndarray, name: str = "table") -> None:
        moves = np.asarray(moves, dtype=np.int64)
        if moves.shape != (3**8,):
            raise ValueError(f"a 3x3 table has {3**8} entries, got shape {moves.shape}")
        self.moves = moves
        self.name = name

    @classmethod
    def from_policy(cls, policy: Policy, name: str | None = None) -> LookupTablePolicy:
        """Tabulate a deterministic policy on every 3x3 neighbourhood (one batched call)."""
        if not policy.deterministic:
            raise ValueError(f"policy {policy.name} is stochastic; tabulate its deterministic mode")
        if policy.num_states != 1:
            raise NotImplementedError("tabulating policies with module states is not supported yet")
        windows = neighbourhood_space()
        if policy.radius > 1:
            raise ValueError(f"policy {policy.name} reads range {policy.radius}; only 3x3 policies tabulate")
        decision = policy.act(windows, legal_masks_of(windows), np.random.default_rng(0))
        return cls(decision.moves, name or f"{policy.name}-table")

    def act(self, neighbourhoods: np.ndarray, legal: np.ndarray, rng: np.random.Generator) -> Decision:
        moves = self.moves[_codes(neighbourhoods)]
        moves = np.where((legal >> moves) & 1, moves, 0)
        return Decision(moves, np.full(len(moves), -1, dtype=np.int64))

    def to_rules(self, name: str | None = None, comment: str = "") -> str:
        """The table as an exclusive rule file: one rule per merged group of neighbourhoods.

        Illegal table entries (never executed) and 'stay' entries become no rule; a table
        with no move left is refused (a rule file holds at least one rule).
        """
        windows = neighbourhood_space()
        legal = legal_masks_of(windows)
        moves = np.where((legal >> self.moves) & 1, self.moves, 0)
        lines = [f"# {line}" for line in (comment or f"{self.name}: a tabulated 3x3 policy").splitlines()]
        lines += [f"name: {name or self.name}", "exclusive: yes", ""]
        serial = 0
        for d in range(1, len(DIRECTION_NAMES)):
            patterns = [tuple(frozenset({int(windows[k, r, c])}) for r, c in NEIGHBOURS)
                        for k in np.flatnonzero(moves == d)]  # fmt: skip
            for pattern in _merge(patterns):
                serial += 1
                cells = dict(zip(NEIGHBOURS, pattern, strict=True))
                lines.append(f"rule T{serial}: move {DIRECTION_NAMES[d]}")
                for row in (2, 1, 0):  # north first
                    symbols = ["@" if (row, col) == (1, 1) else _SYMBOLS[cells[row, col]] for col in range(3)]
                    lines.append("    " + " ".join(symbols))
                lines.append("")
        if serial == 0:
            raise ValueError(f"policy table {self.name} never moves: there is no rule to export")
        return "\n".join(lines)

    def save_rules(self, path: str | Path, **kwargs) -> Path:
        path = Path(path)
        path.write_text(self.to_rules(**kwargs), encoding="utf-8")
        return path


def _merge(patterns: list[tuple[frozenset[int], ...]]) -> list[tuple[frozenset[int], ...]]:
    """Merge patterns that differ in one cell while the union there has a symbol, to a fixpoint.

    Merging only ever joins patterns with the same move that agree everywhere else, so the
    merged set covers exactly the same neighbourhoods and stays disjoint from other moves.
    """
    current = set(patterns)
    changed = True
    while changed:
        changed = False
        for cell in range(8):
            groups: dict[tuple, list[tuple[frozenset[int], ...]]] = {}
            for p in current:
                groups.setdefault(p[:cell] + p[cell + 1 :], []).append(p)
            merged: set[tuple[frozenset[int], ...]] = set()
            for rest, members in groups.items():
                union = frozenset().union(*(m[cell] for m in members))
                if len(members) > 1 and union in _SYMBOLS:
                    merged.add(rest[:cell] + (union,) + rest[cell:])
                    changed = True
                else:
                    merged.update(members)
            current = merged
    return sorted(current, key=lambda p: [sorted(s) for s in p])
