"""The rule language: plain-text rule sets that read like the paper's figures.

A file holds a few header lines, then rules. A rule is a header line and an ASCII pattern
centred on ``@`` (the current module); rows run north (top) to south, columns west to east::

    # five.rules: comments are unindented lines that start with '#'
    name: five
    exclusive: yes              # no two rules may match one neighbourhood (checked)

    rule R1: move N             # the west column climbs
        ? . # #
        . @ # ?
        ? ? ? ?

Symbols: ``@`` current module, ``#`` module, ``.`` empty, ``O`` obstacle (floor too),
``n`` no module (empty or obstacle), ``X`` module or obstacle, ``?`` don't care.

Module states (one state bit for the 22-rule set) are declared with
``states: inactive=I active=A``: the first state is the initial one unless ``initial:`` says
otherwise. Each state's letter tests "a module in that state" and its lower-case letter
"anything but a module in that state" (``a``: empty, obstacle or an inactive module).
A rule's actions are comma-separated: ``when STATE`` (the current module's state),
``move DIR`` (N, NE, E, SE, S, SW, W, NW) and ``set STATE``::

    rule A1: when inactive, set active     # wake up at the north-west corner

The loader checks every rule against the physics of ``core.geometry`` (a move must go to a
cell tested empty, slide along tested modules, or turn round a tested pivot module with the
way past the corner tested empty) and, in a set declared exclusive, that no two rules can
match one neighbourhood. Every error names the file, line and column.
"""

from __future__ import annotations

import functools
import importlib.resources
import operator
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ca_env.core.geometry import (
    DIRECTION_INDEX,
    DIRECTION_NAMES,
    DIRECTIONS,
    EMPTY,
    MAX_STATES,
    MODULE,
    OBSTACLE,
    num_categories,
)
from ca_env.core.rules import RuleTables
from ca_env.rulelang.compile import compile_tables
from ca_env.rulelang.errors import RuleFileError

#: Names of the rule sets shipped in ``rules/``.
BUILTIN_RULE_SETS = ("five", "eight", "twentytwo", "eight_rulesmd", "twentytwo_without_a5", "eighteen")
_RESERVED = set("?.O#nX@")


@dataclass(frozen=True)
class Rule:
    """One production: tests on cells around the current module, then actions."""

    name: str
    cells: dict[tuple[int, int], frozenset[int]]  # (dx, dy) -> allowed categories; '?' omitted
    move: int  # direction index, 0 = no move
    set_state: int  # -1 = keep the state
    comment: str
    line: int
    symbols: dict[tuple[int, int], str] = field(repr=False)  # (dx, dy) -> symbol as written
    places: dict[tuple[int, int], tuple[int, int]] = field(repr=False)  # (dx, dy) -> (line, col)

    def place(self, offset: tuple[int, int]) -> tuple[int, int]:
        """Where a cell was written (the rule header for cells outside the pattern)."""
        return self.places.get(offset, (self.line, 1))

    def allowed(self, offset: tuple[int, int], num_cats: int) -> frozenset[int]:
        return self.cells.get(offset, frozenset(range(num_cats)))

    def matches(self, category_at) -> bool:
        """Whether the rule fires, given ``category_at(dx, dy) -> category``."""
        return all(category_at(dx, dy) in ok for (dx, dy), ok in self.cells.items())


@dataclass(frozen=True, eq=False)
class RuleSet:
    """A validated rule set: the rules as written, and the tables the core runs (``tables``).

    ``forbid``, ``moves``, ``set_states`` and the window radii are those of
    :class:`ca_env.core.rules.RuleTables` (see there for the bit layout).
    """

    name: str
    source: str
    rules: tuple[Rule, ...]
    states: tuple[str, ...]
    state_symbols: tuple[str, ...]
    initial_state: int
    exclusive: bool
    tables: RuleTables

    @property
    def radius_x(self) -> int:
        return self.tables.radius_x

    @property
    def radius_y(self) -> int:
        return self.tables.radius_y

    @property
    def forbid(self) -> np.ndarray:
        return self.tables.forbid

    @property
    def moves(self) -> np.ndarray:
        return self.tables.moves

    @property
    def set_states(self) -> np.ndarray:
        return self.tables.set_states

    @property
    def num_states(self) -> int:
        return len(self.states)

    @property
    def num_categories(self) -> int:
        return num_categories(self.num_states)

    @property
    def rule_names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.rules)

    def first_match(self, category_at) -> int:
        """Index of the first rule that fires (-1 if none); slow, for reference code."""
        for k, rule in enumerate(self.rules):
            if rule.matches(category_at):
                return k
        return -1


def _symbol_table(state_symbols: tuple[str, ...]) -> dict[str, frozenset[int]]:
    n_states = len(state_symbols)
    modules = frozenset(MODULE + s for s in range(n_states))
    every = frozenset(range(num_categories(n_states)))
    table = {
        "?": every,
        ".": frozenset({EMPTY}),
        "O": frozenset({OBSTACLE}),
        "#": modules,
        "n": frozenset({EMPTY, OBSTACLE}),
        "X": modules | {OBSTACLE},
        "@": modules,
    }
    if n_states > 1:
        for s, letter in enumerate(state_symbols):
            table[letter] = frozenset({MODULE + s})
            table[letter.lower()] = every - {MODULE + s}
    return table


_RULE_HEADER = re.compile(
    r"^rule\s+(?P<name>[A-Za-z_][\w-]*)\s*:\s*(?P<actions>[^#]*)(#\s*(?P<comment>.*))?$"
)
_KEY_LINE = re.compile(r"^(?P<key>[a-z_]+)\s*:\s*(?P<value>[^#]*?)\s*(#.*)?$")


def load_rules(name_or_path: str | Path | RuleSet) -> RuleSet:
    """Load a shipped rule set by name (``five``, ``eight``, ``twentytwo``; for the record
    ``eight_rulesmd`` and ``twentytwo_without_a5``) or a file path (a RuleSet passes through, so
    callers may take either)."""
    if isinstance(name_or_path, RuleSet):
        return name_or_path
    text_name = str(name_or_path)
    if text_name in BUILTIN_RULE_SETS:
        resource = importlib.resources.files("ca_env.rulesets") / f"{text_name}.rules"
        return parse_rules(resource.read_text(encoding="utf-8"), source=f"{text_name}.rules")
    path = Path(name_or_path)
    if not path.is_file():
        known = ", ".join(BUILTIN_RULE_SETS)
        raise RuleFileError(text_name, 0, 0, f"no such rule file (built-in sets: {known})")
    return parse_rules(_read_text(path, text_name), source=text_name)


#: largest rule file read (the shipped ones are a few KiB; a 2,000-rule set is under 1 MiB)
MAX_RULE_FILE_BYTES = 64 * 1024**2


def _read_text(path: Path, source: str) -> str:
    """The file as UTF-8 text, size-checked before reading; a bad byte is reported at its
    line:col (the column counts characters, as the parser's do)."""
    try:
        if path.stat().st_size > MAX_RULE_FILE_BYTES:
            raise RuleFileError(
                source,
                0,
                0,
                f"too large for a rule file ({path.stat().st_size} bytes, at most {MAX_RULE_FILE_BYTES})",
            )
        data = path.read_bytes()
    except OSError as exc:
        raise RuleFileError(source, 0, 0, f"cannot read ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line_start = data.rfind(b"\n", 0, exc.start) + 1
        line = data.count(b"\n", 0, exc.start) + 1
        col = len(data[line_start : exc.start].decode("utf-8")) + 1
        raise RuleFileError(
            source, line, col, f"not UTF-8 text (byte 0x{data[exc.start]:02x}: {exc.reason})"
        ) from None


def parse_rules(text: str, source: str = "<string>") -> RuleSet:
    """Parse, validate and compile rule-file text."""
    header: dict[str, tuple[str, int, int]] = {}
    blocks: list[dict] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.rstrip()
        if not line.strip():
            continue
        if raw[0] in " \t":
            if not blocks:
                raise RuleFileError(source, lineno, 1, "pattern row outside a rule")
            blocks[-1]["rows"].append((lineno, raw))
            continue
        if line.startswith("#"):
            continue
        match = _RULE_HEADER.match(line)
        if match:
            blocks.append({"line": lineno, "header": match, "rows": []})
            continue
        if line.startswith("rule"):
            raise RuleFileError(source, lineno, 1, "rule header must read 'rule NAME: ACTIONS'")
        key = _KEY_LINE.match(line)
        if not key or key["key"] not in ("name", "states", "initial", "exclusive", "description"):
            raise RuleFileError(
                source,
                lineno,
                1,
                f"unrecognised line {line.strip()!r} (expected a header key "
                "name/states/initial/exclusive/description, or 'rule NAME: ACTIONS')",
            )
        if blocks:
            raise RuleFileError(source, lineno, 1, f"header key {key['key']!r} after the first rule")
        header[key["key"]] = (key["value"], lineno, key.start("value") + 1)

    states, symbols, initial = _parse_states(header, source)
    exclusive = True
    if "exclusive" in header:
        value, ln, col = header["exclusive"]
        if value not in ("yes", "no"):
            raise RuleFileError(source, ln, col, f"exclusive must be yes or no, got {value!r}")
        exclusive = value == "yes"
    if not blocks:
        raise RuleFileError(source, 1, 1, "no rules in file")
    table = _symbol_table(symbols)
    rules: list[Rule] = []
    seen: dict[str, int] = {}
    for block in blocks:
        rule = _parse_rule(block, table, states, source)
        if rule.name in seen:
            raise RuleFileError(
                source,
                rule.line,
                6,
                f"duplicate rule name {rule.name!r} (first on line {seen[rule.name]})",
            )
        seen[rule.name] = rule.line
        _check_physics(rule, source)
        rules.append(rule)
    n_cats = num_categories(len(states))
    if exclusive:
        _check_exclusive(rules, n_cats, source)
    name = header.get("name", (Path(source).stem, 0, 0))[0]
    tables = compile_tables(name, source, rules, len(states), initial)
    return RuleSet(name, source, tuple(rules), states, symbols, initial, exclusive, tables)


def _parse_states(header, source) -> tuple[tuple[str, ...], tuple[str, ...], int]:
    if "states" not in header:
        if "initial" in header:
            _, ln, col = header["initial"]
            raise RuleFileError(source, ln, col, "'initial' needs a 'states' line")
        return ("plain",), ("#",), 0
    value, ln, col = header["states"]
    names, letters = [], []
    for token in value.split():
        m = re.fullmatch(r"([a-z][\w-]*)=([A-Z])", token)
        if not m:
            raise RuleFileError(source, ln, col, f"state {token!r} must read name=LETTER, e.g. active=A")
        if m[2] in _RESERVED or m[2].lower() in _RESERVED:
            raise RuleFileError(source, ln, col, f"state letter {m[2]!r} clashes with a built-in symbol")
        names.append(m[1])
        letters.append(m[2])
    if (
        not 2 <= len(names) <= MAX_STATES
        or len(set(names)) != len(names)
        or len(set(letters)) != len(letters)
    ):
        raise RuleFileError(source, ln, col, f"need 2 to {MAX_STATES} distinct states, got {value!r}")
    initial = 0
    if "initial" in header:
        ivalue, iln, icol = header["initial"]
        if ivalue not in names:
            raise RuleFileError(
                source, iln, icol, f"unknown initial state {ivalue!r} (states: {', '.join(names)})"
            )
        initial = names.index(ivalue)
    return tuple(names), tuple(letters), initial


def _parse_rule(block, table, states, source) -> Rule:
    header, lineno = block["header"], block["line"]
    name = header["name"]
    move, set_state, when = 0, -1, None
    actions_col = header.start("actions") + 1
    clauses = [c.strip() for c in header["actions"].split(",")]
    if clauses == [""]:
        raise RuleFileError(source, lineno, actions_col, f"rule {name} has no action (move DIR / set STATE)")
    for clause in clauses:
        words = clause.split()
        col = actions_col + header["actions"].find(clause)
        if len(words) != 2 or words[0] not in ("move", "set", "when"):
            raise RuleFileError(
                source, lineno, col, f"unknown action {clause!r} (move DIR, set STATE, when STATE)"
            )
        verb, arg = words
        if verb == "move":
            if arg not in DIRECTION_INDEX or arg == "stay":
                raise RuleFileError(
                    source,
                    lineno,
                    col,
                    f"unknown direction {arg!r} (one of {' '.join(DIRECTION_NAMES[1:])})",
                )
            move = DIRECTION_INDEX[arg]
        else:
            if len(states) < 2:
                raise RuleFileError(source, lineno, col, f"'{verb} {arg}' needs a 'states:' header line")
            if arg not in states:
                raise RuleFileError(
                    source, lineno, col, f"unknown state {arg!r} (states: {', '.join(states)})"
                )
            if verb == "set":
                set_state = states.index(arg)
            else:
                when = states.index(arg)
    if move == 0 and set_state < 0:
        raise RuleFileError(source, lineno, actions_col, f"rule {name} neither moves nor sets a state")

    rows = block["rows"]
    if not rows:
        raise RuleFileError(source, lineno, 1, f"rule {name} has no pattern rows")
    grid: list[list[tuple[str, int]]] = []
    for row_line, raw in rows:
        tokens = [(m.group(), m.start() + 1) for m in re.finditer(r"\S+", raw)]
        for tok, col in tokens:
            if len(tok) != 1:
                raise RuleFileError(
                    source,
                    row_line,
                    col,
                    f"pattern symbols are single characters, got {tok!r} (separate them with spaces)",
                )
            if tok not in table:
                raise RuleFileError(
                    source,
                    row_line,
                    col,
                    f"unknown symbol {tok!r} (known: {' '.join(sorted(table))})",
                )
        if grid and len(tokens) != len(grid[0]):
            col = tokens[-1][1] if tokens else 1
            raise RuleFileError(
                source,
                row_line,
                col,
                f"pattern row has {len(tokens)} cells, the rows above have {len(grid[0])}",
            )
        grid.append(tokens)
    centres = [(i, j) for i, row in enumerate(grid) for j, (tok, _) in enumerate(row) if tok == "@"]
    if not centres:
        raise RuleFileError(source, rows[0][0], 1, f"rule {name} has no '@' (the current module)")
    if len(centres) > 1:
        i, j = centres[1]
        raise RuleFileError(source, rows[i][0], grid[i][j][1], f"rule {name} has more than one '@'")
    ci, cj = centres[0]
    cells: dict[tuple[int, int], frozenset[int]] = {}
    symbols: dict[tuple[int, int], str] = {}
    places: dict[tuple[int, int], tuple[int, int]] = {}
    n_cats = num_categories(len(states))
    for i, row in enumerate(grid):
        for j, (tok, _) in enumerate(row):
            offset = (j - cj, ci - i)
            allowed = table[tok]
            if offset == (0, 0) and when is not None:
                allowed = frozenset({MODULE + when})
            symbols[offset] = tok
            places[offset] = (rows[i][0], grid[i][j][1])
            if len(allowed) < n_cats:
                cells[offset] = allowed
    comment = (header["comment"] or "").strip()
    return Rule(name, cells, move, set_state, comment, lineno, symbols, places)


def _is_module(allowed: frozenset[int] | None) -> bool:
    return allowed is not None and len(allowed) > 0 and min(allowed) >= MODULE


def _check_physics(rule: Rule, source: str) -> None:
    """A rule may only propose moves that are legal in every neighbourhood it matches."""
    if rule.move == 0:
        return
    dx, dy = (int(v) for v in DIRECTIONS[rule.move])
    dname = DIRECTION_NAMES[rule.move]
    tested = rule.cells.get
    where = f"rule {rule.name} (move {dname})"
    if tested((dx, dy)) != frozenset({EMPTY}):
        raise RuleFileError(
            source,
            *rule.place((dx, dy)),
            f"{where}: destination ({dx:+d},{dy:+d}) is not tested empty '.'",
        )
    if dx == 0 or dy == 0:
        normals = [(1, 0), (-1, 0)] if dx == 0 else [(0, 1), (0, -1)]
        if not any(
            _is_module(tested((nx, ny))) and _is_module(tested((dx + nx, dy + ny))) for nx, ny in normals
        ):
            raise RuleFileError(
                source,
                rule.line,
                1,
                f"{where} proposes an illegal move: a slide needs modules tested on one side of both "
                f"the start and the destination",
            )
        return
    corners = [((dx, 0), (0, dy)), ((0, dy), (dx, 0))]  # (pivot a, way past b)
    if not any(tested(b) == frozenset({EMPTY}) for _, b in corners):
        raise RuleFileError(
            source,
            rule.line,
            1,
            f"{where}: diagonal move without a free way past the corner: test ({dx:+d},0) or (0,{dy:+d}) empty",
        )
    if not any(tested(b) == frozenset({EMPTY}) and _is_module(tested(a)) for a, b in corners):
        raise RuleFileError(
            source,
            rule.line,
            1,
            f"{where} proposes an illegal move: a corner turn needs a pivot module beside the free way past the corner",
        )


def _check_exclusive(rules: list[Rule], n_cats: int, source: str) -> None:
    """No two rules may match one neighbourhood: two rules overlap when, at every cell either
    tests, their allowed categories intersect. Bit boards keep this near-linear: for each cell and
    category, the set of rules allowing it is one integer with a bit per rule; the rules that
    overlap rule i are the AND over i's tested cells of the OR of those sets over i's categories
    there. The first overlapping pair (i, j), i < j, in file order is reported, as a pairwise
    scan would."""
    offsets = sorted({o for rule in rules for o in rule.cells})
    everyone = (1 << len(rules)) - 1
    # allows[o][c]: bit j set when rule j allows category c at offset o (untested: all)
    allows = {o: [0] * n_cats for o in offsets}
    for j, rule in enumerate(rules):
        bit = 1 << j
        for o in offsets:
            boards = allows[o]
            for c in rule.allowed(o, n_cats):
                if 0 <= c < n_cats:
                    boards[c] |= bit
    # a rule allowing nothing at some cell never matches, so overlaps nothing there
    some = {o: functools.reduce(operator.or_, allows[o], 0) for o in offsets}
    for i, first in enumerate(rules):
        later = everyone & ~((1 << (i + 1)) - 1)
        for o in offsets:
            if not later:
                break
            if o in first.cells:
                boards = allows[o]
                later &= functools.reduce(
                    operator.or_, (boards[c] for c in first.cells[o] if 0 <= c < n_cats), 0
                )
            else:
                later &= some[o]
        if later:
            second = rules[(later & -later).bit_length() - 1]
            raise RuleFileError(
                source,
                second.line,
                1,
                f"rules {first.name} (line {first.line}) and {second.name} can match the same "
                "neighbourhood, but the set is declared exclusive",
            )
