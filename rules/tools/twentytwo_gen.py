"""Write rules/twentytwo.rules (18 rules) or, for the record, the 17-rule set it grew from
(rules/twentytwo_without_a5.rules: no activation rule A5) from a compact table.

.venv/bin/python rules/tools/twentytwo_gen.py                  # rules/twentytwo.rules
.venv/bin/python rules/tools/twentytwo_gen.py --without-a5     # rules/twentytwo_without_a5.rules
.venv/bin/python rules/tools/twentytwo_gen.py --eighteen       # rules/eighteen.rules (same 18 rules)

``eighteen`` is the same set under a name that says what it is (issue 27: the paper's 22-rule
claims are not all met, and it has 18 rules); ``twentytwo`` stays, byte for byte the same rules,
because ``make run``, the leaderboard and the benchmark rows know the set by that name.
"""

from __future__ import annotations

import sys
from pathlib import Path

HEADER = """\
# twentytwo.rules: the role of the paper's 22-rule set (Tomita's), designed anew; 18 rules.
# 3x3 Moore neighbourhood only, one state bit: inactive modules (I) are the structure and never
# move; active modules (A) are in transit and walk clockwise round the inactive structure, always
# sliding along or pivoting round INACTIVE modules. Invariant (tests/test_twentytwo.py checks it
# rule by rule): the inactive modules stay one face-connected piece and every active module
# touches an inactive one by a face, so the robot cannot split under any sequential scheduler.
# 18 rules, not the paper's 22: 5 activation, 8 moving, 5 inactivation; every one is necessary
# (tests/test_twentytwo.py), and rules/README.md gives the search's evidence of what 5/12/5 would
# cost. A5 (a cap held only from the west wakes up) was read off the end state of the deadlock of
#   ca-env simulate --rules twentytwo_without_a5 --shape 4x3 --terrain wall:x=6,h=6,w=2 --rounds 400 --seed 716
# No two rules can match one neighbourhood (exclusive, checked by the loader), so the order of
# the rules does not matter. Not met (issue 27, docs/search.md): after a wall it stays a tower,
# after a step a low strip, and flat 10x5 runs at 0.074 cells/round (0.09 asked). The same rules
# ship as rules/eighteen.rules, the honest name. Generated: .venv/bin/python rules/tools/twentytwo_gen.py
name: twentytwo
states: inactive=I active=A
initial: inactive
exclusive: yes
"""

OFFS = {
    "NW": (-1, 1),
    "N": (0, 1),
    "NE": (1, 1),
    "W": (-1, 0),
    "E": (1, 0),
    "SW": (-1, -1),
    "S": (0, -1),
    "SE": (1, -1),
}


def pattern(cells: dict[str, str], default: str) -> str:
    rows = []
    for dy in (1, 0, -1):
        row = []
        for dx in (-1, 0, 1):
            if (dx, dy) == (0, 0):
                row.append("@")
                continue
            name = next(k for k, v in OFFS.items() if v == (dx, dy))
            row.append(cells.get(name, default))
        rows.append("    " + " ".join(row))
    return "\n".join(rows)


def render(groups: list[tuple[str, list[tuple[str, str, dict[str, str], str, str]]]]) -> str:
    out = [HEADER]
    for title, rules in groups:
        out.append(f"# ---- {title} " + "-" * max(0, 88 - len(title)))
        for name, actions, cells, default, comment in rules:
            out.append(f"rule {name}: {actions}".ljust(44) + f"# {comment}")
            out.append(pattern(cells, default))
            out.append("")
    return "\n".join(out)


ACT = "when active"
INACT = "when inactive"
GROUPS = [
    (
        "activation (4): an inactive module at the rear whose removal keeps the structure whole",
        [
            (
                "A1",
                f"{INACT}, set active",
                {"W": "n", "N": ".", "E": "I", "S": "I", "SE": "I"},
                "a",
                "top of the rear column (free west and north) wakes up",
            ),
            (
                "A2",
                f"{INACT}, set active",
                {"W": "n", "N": ".", "E": "I", "S": "n"},
                "a",
                "a rear end held only from the east wakes up",
            ),
            (
                "A3",
                f"{INACT}, set active",
                {"W": ".", "N": "I", "E": "n", "S": "n", "NW": "."},
                "a",
                "the foot of a column held only from above wakes up (leaves north-west)",
            ),
            (
                "A4",
                f"{INACT}, set active",
                {"W": "n", "N": ".", "E": "n", "S": "I"},
                "a",
                "the top of a lone column wakes up (leaves down its east side)",
            ),
        ],
    ),
    (
        "moves (8): walk clockwise round the inactive structure",
        [
            (
                "M1",
                f"{ACT}, move E",
                {"W": "i", "E": ".", "S": "I", "SE": "I"},
                "?",
                "ride east along the top",
            ),
            (
                "M2",
                f"{ACT}, move SE",
                {"W": "i", "E": ".", "S": "I", "SE": "."},
                "?",
                "round a north-east corner",
            ),
            ("M3", f"{ACT}, move S", {"S": ".", "W": "I", "SW": "I"}, "?", "slide down an east face"),
            (
                "M4",
                f"{ACT}, move SW",
                {"S": ".", "W": "I", "SW": "."},
                "?",
                "round a south-east corner (tuck under)",
            ),
            ("M5", f"{ACT}, move N", {"W": "i", "N": ".", "E": "I", "NE": "I"}, "?", "climb a west face"),
            (
                "M6",
                f"{ACT}, move NE",
                {"W": "i", "N": ".", "E": "I", "NE": "."},
                "?",
                "round a north-west corner onto the top",
            ),
            (
                "M7",
                f"{ACT}, move W",
                {"S": "i", "W": ".", "N": "I", "NW": "I"},
                "?",
                "slide west along an underside",
            ),
            (
                "M8",
                f"{ACT}, move NW",
                {"S": "i", "W": ".", "N": "I", "NW": "."},
                "?",
                "round a south-west corner",
            ),
        ],
    ),
    (
        "inactivation (5): come to rest",
        [
            ("R1", f"{ACT}, set inactive", {"W": "I", "S": "X"}, "?", "rest at the foot of an east face"),
            (
                "R2",
                f"{ACT}, set inactive",
                {"W": "i", "S": "I", "E": "O"},
                "?",
                "blocked by an obstacle ahead: build the tower",
            ),
            (
                "R3",
                f"{ACT}, set inactive",
                {"W": "i", "S": "I", "E": ".", "SE": "O"},
                "?",
                "level with an obstacle top: the tower is tall enough",
            ),
            (
                "R4",
                f"{ACT}, set inactive",
                {"W": "I", "S": ".", "SW": "O"},
                "?",
                "past an obstacle's east edge: hang there",
            ),
            (
                "R5",
                f"{ACT}, set inactive",
                {"N": "I", "W": "O", "S": "i"},
                "?",
                "under a hanging module against an obstacle",
            ),
        ],
    ),
]


WITHOUT_A5_HEADER = """\
# twentytwo_without_a5.rules: rules/twentytwo.rules without its activation rule A5: the 17-rule
# set (4 activation / 8 moving / 5 inactivation) shipped as `twentytwo` until A5 was found. Kept
# for the record: it deadlocks in 6 of the 20 verified wall/step cases (rules/README.md), e.g.
#   ca-env simulate --rules twentytwo_without_a5 --shape 4x3 --terrain wall:x=6,h=6,w=2 --rounds 400 --seed 716
# stops at round 76. Generated: .venv/bin/python rules/tools/twentytwo_gen.py --without-a5
name: twentytwo_without_a5
states: inactive=I active=A
initial: inactive
exclusive: yes
"""

A5 = (
    "A5",
    f"{INACT}, set active",
    {"W": "I", "N": ".", "E": "n", "S": "n"},
    "a",
    "a cap held only from the west wakes up",
)


def a5_groups() -> list[tuple[str, list[tuple[str, str, dict[str, str], str, str]]]]:
    """GROUPS with A5 appended to the activation rules."""
    (act_title, act), *rest = GROUPS
    title = act_title.replace("activation (4)", "activation (5)")
    return [(title, [*act, A5]), *rest]


EIGHTEEN_FIRST_LINE = (
    "# eighteen.rules: the two-state set in the role of the paper's 22-rule set (Tomita's), designed\n"
    "# anew; 18 rules (5 activation / 8 moving / 5 inactivation), shipped also as twentytwo.rules.\n"
)


def main(argv: list[str]) -> None:
    without = "--without-a5" in argv
    eighteen = "--eighteen" in argv
    paths = [a for a in argv if a not in ("--without-a5", "--eighteen")]
    default = "rules/eighteen.rules" if eighteen else "rules/twentytwo.rules"
    path = paths[0] if paths else ("rules/twentytwo_without_a5.rules" if without else default)
    text = render(GROUPS) if without else render(a5_groups())
    if without:
        text = WITHOUT_A5_HEADER + text[len(HEADER) :]
    elif eighteen:
        body = HEADER.split("\n", 1)[1].replace(
            "twentytwo_gen.py\nname: twentytwo\n", "twentytwo_gen.py --eighteen\nname: eighteen\n"
        )
        body = body.replace(
            "The same rules\n# ship as rules/eighteen.rules, the honest name.",
            "The same rules\n# ship as rules/twentytwo.rules for the names that use it.",
        )
        text = EIGHTEEN_FIRST_LINE + body + text[len(HEADER) :]
    Path(path).write_text(text, encoding="utf-8")


if __name__ == "__main__":
    main(sys.argv[1:])
