"""Policies as rules: tabulate a deterministic 3x3 policy and export it in the rule language.

A deterministic policy that reads only the 3x3 Moore neighbourhood has a finite input space:
each of the 8 neighbours is empty, obstacle or a module in one of S states, and the module
itself is in one of S states, so there are ``(2 + S)**8 * S`` inputs (6,561 when S = 1).
Evaluating the policy once on all of them gives a lookup table that runs at rule-set speed,
and merging table entries that differ in one cell gives a rule file people can read, check
with the loader and run in the compiled kernel.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numba as nb
import numpy as np

from ca_env.core import kernels as K
from ca_env.core.geometry import DIRECTION_NAMES, EMPTY, MODULE, OBSTACLE
from ca_env.core.local import NEIGHBOURS, neighbourhood_codes, neighbourhood_space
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


def _merge(
    patterns: list[tuple[frozenset[int], ...]], symbols: dict[frozenset[int], str] = _SYMBOLS
) -> list[tuple[frozenset[int], ...]]:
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
                if len(members) > 1 and union in symbols:
                    merged.add(rest[:cell] + (union,) + rest[cell:])
                    changed = True
                else:
                    merged.update(members)
            current = merged
    return sorted(current, key=lambda p: [sorted(s) for s in p])


def state_symbols(letters: tuple[str, ...]) -> dict[frozenset[int], str]:
    """Rule-language symbol for each set of categories a merged cell may take, with module states
    written by ``letters`` (the loader's symbols: ``.``, ``O``, ``#``, ``n``, ``X``, ``?``, each
    state's letter and its lower case, the complement)."""
    n = len(letters)
    modules = frozenset(range(MODULE, MODULE + n))
    every = frozenset({EMPTY, OBSTACLE}) | modules
    out = {
        frozenset({EMPTY}): ".",
        frozenset({OBSTACLE}): "O",
        modules: "#",
        frozenset({EMPTY, OBSTACLE}): "n",
        modules | {OBSTACLE}: "X",
        every: "?",
    }
    if n > 1:
        for s, letter in enumerate(letters):
            out[frozenset({MODULE + s})] = letter
            out[every - {MODULE + s}] = letter.lower()
    return out


class StateTable:
    """A 3x3 controller with module states as a sparse table: (own state, 8 cells) -> (move, state).

    A key is a :func:`ca_env.core.local.neighbourhood_codes` index (the centre's state, then the
    8 cells as empty, obstacle or a module in state s); its value is (move, new state). Keys not in
    the table stay (and keep their state), so only the neighbourhoods a controller has met need an
    entry: with one state bit the space holds 2 * 4**8 = 131,072 of them. ``to_rules`` writes the
    table as an exclusive rule file (``when``, ``move``, ``set``), which the loader checks.
    """

    def __init__(
        self,
        entries: dict[int, tuple[int, int]],
        states: tuple[str, ...] = ("inactive", "active"),
        letters: tuple[str, ...] = ("I", "A"),
        initial: int = 0,
        name: str = "state-table",
    ) -> None:
        if len(states) != len(letters) or not 2 <= len(states):
            raise ValueError("a state table needs two or more states, each with a letter")
        size = len(states) * (MODULE + len(states)) ** 8
        for code, (move, new) in entries.items():
            if not 0 <= code < size or not 0 <= move < len(DIRECTION_NAMES) or not 0 <= new < len(states):
                raise ValueError(f"bad table entry {code}: ({move}, {new})")
        self.entries = dict(entries)
        self.states, self.letters, self.initial, self.name = tuple(states), tuple(letters), initial, name

    @property
    def num_states(self) -> int:
        return len(self.states)

    @classmethod
    def from_rules(cls, rules, codes: np.ndarray | None = None, name: str | None = None) -> StateTable:
        """Tabulate a 3x3 rule set (a :class:`ca_env.rulelang.RuleSet` with states) at ``codes``
        (every neighbourhood when None); a stateless set is read as a two-state one whose rules
        fire in both states."""
        from ca_env.policies.rulesets import RulePolicy

        if max(rules.radius_x, rules.radius_y) > 1:
            raise ValueError(f"rule set {rules.name} reads beyond 3x3; only 3x3 sets tabulate")
        n_states = max(2, rules.num_states)
        states = rules.states if rules.num_states > 1 else ("inactive", "active")
        letters = rules.state_symbols if rules.num_states > 1 else ("I", "A")
        windows = neighbourhood_space(n_states)
        if codes is not None:
            windows = windows[np.asarray(codes, dtype=np.int64)]
        own = windows[:, 1, 1].astype(np.int64) - MODULE
        seen = windows if rules.num_states > 1 else np.minimum(windows, MODULE)
        policy, legal = RulePolicy(rules), legal_masks_of(windows)
        chunk = max(1, 2**22 // max(1, len(rules.rules)))  # RulePolicy.act holds (M, rules, C) words: 128 MiB
        moves = np.zeros(len(windows), dtype=np.int64)
        set_states = np.zeros(len(windows), dtype=np.int64)
        for lo in range(0, len(windows), chunk):
            part = policy.act(seen[lo : lo + chunk], legal[lo : lo + chunk], np.random.default_rng(0))
            moves[lo : lo + chunk], set_states[lo : lo + chunk] = part.moves, part.new_states
        new = np.where(set_states >= 0, set_states, own)
        keys = neighbourhood_codes(windows, n_states)
        act = (moves != 0) | (new != own)
        entries = {int(k): (int(m), int(s)) for k, m, s in zip(keys[act], moves[act], new[act], strict=True)}
        initial = rules.initial_state if rules.num_states > 1 else 0
        return cls(entries, states, letters, initial, name or f"{rules.name}-table")

    def lookup(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(moves, new states) at ``codes``: stay and keep the state where there is no entry."""
        codes = np.asarray(codes, dtype=np.int64)
        own = codes // (MODULE + self.num_states) ** 8
        found = [self.entries.get(c, (0, o)) for c, o in zip(codes.tolist(), own.tolist(), strict=True)]
        moves = np.array([m for m, _ in found], dtype=np.int64).reshape(-1)
        return moves, np.array([s for _, s in found], dtype=np.int64).reshape(-1)

    def to_rules(self, name: str | None = None, comment: str = "") -> str:
        """The table as an exclusive rule file: one rule per merged group of neighbourhoods with the
        same own state, move and new state. Illegal moves (never executed) become stay; entries
        that neither move nor change state become no rule; a table left with no rule is refused."""
        n = self.num_states
        size = (MODULE + n) ** 8
        codes = np.array(sorted(self.entries), dtype=np.int64)
        lines = [
            f"# {line}"
            for line in (comment or f"{self.name}: a tabulated 3x3 policy with states").splitlines()
        ]
        lines += [
            f"name: {name or self.name}",
            "states: " + " ".join(f"{s}={c}" for s, c in zip(self.states, self.letters, strict=True)),
            f"initial: {self.states[self.initial]}",
            "exclusive: yes",
            "",
        ]
        groups: dict[tuple[int, int, int], list[int]] = {}
        if len(codes):
            windows = _windows_of(codes, n)
            legal = legal_masks_of(windows)
            for code, mask in zip(codes.tolist(), legal.tolist(), strict=True):
                move, new = self.entries[code]
                own = code // size
                move = move if (mask >> move) & 1 else 0
                if move != 0 or new != own:
                    groups.setdefault((own, move, new), []).append(code)
        symbols = state_symbols(self.letters)
        serial = 0
        for (own, move, new), members in sorted(groups.items()):
            for pattern in _merged_group(tuple(members), n, self.letters):
                serial += 1
                actions = [f"when {self.states[own]}"]
                if move:
                    actions.append(f"move {DIRECTION_NAMES[move]}")
                if new != own:
                    actions.append(f"set {self.states[new]}")
                cells = dict(zip(NEIGHBOURS, pattern, strict=True))
                lines.append(f"rule T{serial}: {', '.join(actions)}")
                for row in (2, 1, 0):  # north first
                    row_symbols = [
                        "@" if (row, col) == (1, 1) else symbols[cells[row, col]] for col in range(3)
                    ]
                    lines.append("    " + " ".join(row_symbols))
                lines.append("")
        if serial == 0:
            raise ValueError(
                f"state table {self.name} never moves or changes state: there is no rule to export"
            )
        return "\n".join(lines)


@functools.lru_cache(maxsize=512)
def _merged_group(
    codes: tuple[int, ...], num_states: int, letters: tuple[str, ...]
) -> list[tuple[frozenset[int], ...]]:
    """The merged patterns of one group of table entries (same own state, move and new state).

    Cached: a search changes a few entries a candidate, so most groups recur unchanged and only
    the changed ones are merged again (a 20,000-entry table merges in about a second).
    """
    windows = _windows_of(np.array(codes, dtype=np.int64), num_states)
    patterns = [tuple(frozenset({int(w[r, c])}) for r, c in NEIGHBOURS) for w in windows]
    return _merge(patterns, state_symbols(letters))


def _windows_of(codes: np.ndarray, num_states: int) -> np.ndarray:
    """The (M, 3, 3) neighbourhoods of ``codes`` (the inverse of neighbourhood_codes)."""
    base = MODULE + num_states
    out = np.empty((len(codes), 3, 3), dtype=np.uint8)
    rest = np.asarray(codes, dtype=np.int64).copy()
    for r, c in reversed(NEIGHBOURS):
        out[:, r, c] = rest % base
        rest //= base
    out[:, 1, 1] = MODULE + rest
    return out
