"""A rule file as editable text: header lines and rule blocks (name, actions, symbol grid).

The search edits this form and hands the text to :func:`ca_env.rulelang.parse_rules`, which
decides validity (physics, exclusivity): an edit the loader rejects is simply not a candidate.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace

from ca_env.rulelang import RuleFileError, RuleSet, parse_rules

_HEADER = re.compile(r"^rule\s+(?P<name>\S+?)\s*:\s*(?P<actions>[^#]*?)\s*(#\s*(?P<comment>.*))?$")


@dataclass(frozen=True)
class RuleBlock:
    """One rule as written: ``rule NAME: ACTIONS  # comment`` over its pattern rows."""

    name: str
    actions: str  # e.g. "move NE" or "set A" or "move E, when A"
    rows: tuple[tuple[str, ...], ...]  # symbols, row 0 the northmost
    comment: str = ""

    @property
    def move(self) -> str | None:
        for clause in self.actions.split(","):
            words = clause.split()
            if len(words) == 2 and words[0] == "move":
                return words[1]
        return None

    def with_move(self, direction: str) -> RuleBlock:
        clauses = [c.strip() for c in self.actions.split(",") if not c.strip().startswith("move ")]
        return replace(self, actions=", ".join([f"move {direction}", *clauses]))

    def with_cell(self, i: int, j: int, symbol: str) -> RuleBlock:
        rows = [list(r) for r in self.rows]
        rows[i][j] = symbol
        return replace(self, rows=tuple(tuple(r) for r in rows))

    def text(self) -> str:
        head = f"rule {self.name}: {self.actions}"
        if self.comment:
            head += f"  # {self.comment}"
        return "\n".join([head, *("    " + " ".join(r) for r in self.rows)])


@dataclass(frozen=True)
class Genome:
    """A rule set as header lines plus rule blocks; :meth:`text` is a valid rule file or not."""

    header: tuple[str, ...]
    rules: tuple[RuleBlock, ...]

    def text(self) -> str:
        return "\n".join(self.header) + "\n\n" + "\n\n".join(r.text() for r in self.rules) + "\n"

    def with_name(self, name: str) -> Genome:
        header = tuple(f"name: {name}" if h.startswith("name:") else h for h in self.header)
        if not any(h.startswith("name:") for h in header):
            header = (f"name: {name}", *header)
        return replace(self, header=header)

    def compile(self) -> RuleSet | None:
        """The parsed rule set, or None when the loader rejects the text."""
        try:
            return parse_rules(self.text(), source="<candidate>")
        except RuleFileError:
            return None


def parse_genome(text: str) -> Genome:
    """Split rule-file text into header lines (comments kept) and rule blocks."""
    header: list[str] = []
    rules: list[RuleBlock] = []
    current: dict | None = None
    for raw in text.splitlines():
        line = raw.rstrip()
        if not line.strip():
            continue
        if raw[0] in " \t":
            if current is None:
                raise ValueError("pattern row outside a rule")
            current["rows"].append(tuple(line.split()))
            continue
        m = _HEADER.match(line)
        if m:
            if current is not None:
                rules.append(RuleBlock(**current))
            current = {
                "name": m["name"],
                "actions": m["actions"].strip(),
                "rows": [],
                "comment": (m["comment"] or "").strip(),
            }
            continue
        if current is None:
            header.append(line)
        # comment lines between rules are dropped (the search rewrites the file)
    if current is not None:
        rules.append(RuleBlock(**current))
    return Genome(tuple(header), tuple(RuleBlock(r.name, r.actions, tuple(r.rows), r.comment) for r in rules))
