"""The rule language: every loader error names file:line:col, and the compiled matcher agrees
with ``Rule.matches`` (the slow, literal reading of a rule) on random neighbourhoods."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from reference_sim import available_rule_sets

from ca_env.core import kernels as K
from ca_env.core.geometry import EMPTY, MODULE, OBSTACLE
from ca_env.rulelang import RuleFileError, load_rules, parse_rules

GOOD = """\
name: t
exclusive: yes

rule R1: move E             # ride east
    ? ? ? ?
    n @ . .
    ? # # ?
"""


def load_text(tmp_path: Path, text: str) -> object:
    path = tmp_path / "bad.rules"
    path.write_text(text, encoding="utf-8")
    return load_rules(path), path


def error_of(tmp_path: Path, text: str) -> tuple[RuleFileError, Path]:
    path = tmp_path / "bad.rules"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(RuleFileError) as info:
        load_rules(path)
    return info.value, path


def assert_error(tmp_path: Path, text: str, line: int, col: int, fragment: str) -> None:
    err, path = error_of(tmp_path, text)
    message = str(err)
    assert message.startswith(f"{path}:{line}:{col}: "), message
    assert fragment in message, message
    assert "\n" not in message
    assert (err.line, err.col) == (line, col)


def test_good_file_loads(tmp_path: Path) -> None:
    rules, _ = load_text(tmp_path, GOOD)
    (rule,) = rules.rules
    assert rules.name == "t" and rule.name == "R1" and rule.move == 3 and rule.set_state == -1
    assert rule.comment == "ride east"
    assert rule.cells[(1, 0)] == frozenset({EMPTY}) and rule.cells[(0, -1)] == frozenset({MODULE})
    assert rule.cells[(-1, 0)] == frozenset({EMPTY, OBSTACLE})
    assert (2, 1) not in rule.cells  # '?' is no test
    assert (rules.radius_x, rules.radius_y) == (2, 1)


CASES = [
    # (description, text, line, col, message fragment)
    ("unknown symbol", GOOD.replace("n @ . .", "n @ Z ."), 6, 9, "unknown symbol 'Z'"),
    ("multi-char symbol", GOOD.replace("n @ . .", "n @ .. ."), 6, 9, "single characters"),
    ("no @", GOOD.replace("n @ . .", "n # . ."), 5, 1, "has no '@'"),
    ("two @", GOOD.replace("? # # ?", "? # @ ?"), 7, 9, "more than one '@'"),
    ("unequal rows", GOOD.replace("    ? ? ? ?\n", "    ? ? ?\n"), 6, 11, "pattern row has 4 cells"),
    ("destination not empty", GOOD.replace("n @ . .", "n @ ? ."), 6, 9, "not tested empty"),
    ("destination outside pattern", GOOD.replace("move E ", "move W "), 6, 5, "not tested empty"),
    (
        "slide without support",
        GOOD.replace("? # # ?", "? # . ?"),
        4,
        1,
        "a slide needs modules",
    ),
    (
        "diagonal without free way past the corner",
        "rule R1: move NE\n    # .\n    @ #\n",
        1,
        1,
        "without a free way past the corner",
    ),
    (
        "corner turn without pivot",
        "rule R1: move NE\n    . .\n    @ .\n",
        1,
        1,
        "needs a pivot module",
    ),
    ("unknown direction", GOOD.replace("move E", "move UP"), 4, 10, "unknown direction 'UP'"),
    ("stay is no move", GOOD.replace("move E", "move stay"), 4, 10, "unknown direction 'stay'"),
    ("unknown action", GOOD.replace("move E", "jump E"), 4, 10, "unknown action 'jump E'"),
    ("no action", GOOD.replace(" move E             # ride east", ""), 4, 9, "has no action"),
    ("set without states", GOOD.replace("move E", "move E, set on"), 4, 18, "needs a 'states:' header"),
    ("duplicate rule name", GOOD + "\n" + GOOD.split("\n\n", 1)[1], 9, 6, "duplicate rule name 'R1'"),
    (
        "bad exclusive",
        GOOD.replace("exclusive: yes", "exclusive: maybe"),
        2,
        12,
        "exclusive must be yes or no",
    ),
    ("unknown header key", "colour: red\n" + GOOD, 1, 1, "unrecognised line"),
    ("header after rule", GOOD + "name: late\n", 8, 1, "after the first rule"),
    (
        "bad rule header",
        GOOD.replace("rule R1: move E", "rule R1 move E"),
        4,
        1,
        "must read 'rule NAME: ACTIONS'",
    ),
    ("row outside a rule", "    ? @ ?\n" + GOOD, 1, 1, "pattern row outside a rule"),
    ("no rules", "name: empty\n", 1, 1, "no rules"),
    (
        "rule without rows",
        "rule R1: move E\nrule R2: move W\n    . @ n\n    # # ?\n",
        1,
        1,
        "no pattern rows",
    ),
    ("initial without states", "initial: on\n" + GOOD, 1, 10, "'initial' needs a 'states' line"),
    ("malformed state", "states: on=1 off=F\n" + GOOD, 1, 9, "must read name=LETTER"),
    ("reserved state letter", "states: on=O off=F\n" + GOOD, 1, 9, "clashes with a built-in symbol"),
    ("one state", "states: on=A\n" + GOOD, 1, 9, "need 2 to 4 distinct states"),
    ("duplicate state letter", "states: on=A off=A\n" + GOOD, 1, 9, "need 2 to 4 distinct states"),
    ("unknown initial", "states: on=A off=F\ninitial: mid\n" + GOOD, 2, 10, "unknown initial state 'mid'"),
    (
        "unknown state in set",
        "states: on=A off=F\n" + GOOD.replace("move E", "move E, set mid"),
        5,
        18,
        "unknown state 'mid'",
    ),
    (
        "unknown state in when",
        "states: on=A off=F\n" + GOOD.replace("move E", "when mid, move E"),
        5,
        10,
        "unknown state 'mid'",
    ),
]


@pytest.mark.parametrize(
    ("text", "line", "col", "fragment"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_loader_errors_name_file_line_col(
    tmp_path: Path, text: str, line: int, col: int, fragment: str
) -> None:
    assert_error(tmp_path, text, line, col, fragment)


OVERLAP = (
    GOOD
    + """
rule R2: move E             # the same neighbourhood as R1, seen with an obstacle allowed west
    ? ? ? ?
    X @ . .
    ? # # ?
"""
)


def test_overlapping_rules_rejected_in_exclusive_set(tmp_path: Path) -> None:
    assert_error(tmp_path, OVERLAP, 9, 1, "rules R1 (line 4) and R2 can match the same neighbourhood")


def test_overlapping_rules_accepted_when_not_exclusive(tmp_path: Path) -> None:
    rules, _ = load_text(tmp_path, OVERLAP.replace("exclusive: yes", "exclusive: no"))
    assert not rules.exclusive and rules.rule_names == ("R1", "R2")

    def around(dx: int, dy: int) -> int:  # an obstacle west: only R2 matches; a free cell: both
        return {(-1, 0): OBSTACLE, (0, 0): MODULE, (0, -1): MODULE, (1, -1): MODULE}.get((dx, dy), EMPTY)

    assert rules.first_match(around) == 0  # first rule wins; R1's 'n' also allows an obstacle


def test_exclusive_is_default(tmp_path: Path) -> None:
    assert_error(tmp_path, OVERLAP.replace("exclusive: yes\n", ""), 8, 1, "can match the same neighbourhood")


def test_missing_file_and_not_utf8(tmp_path: Path) -> None:
    missing = tmp_path / "none.rules"
    with pytest.raises(RuleFileError) as info:
        load_rules(missing)
    assert str(info.value).startswith(f"{missing}:0:0: no such rule file")
    binary = tmp_path / "bin.rules"
    binary.write_bytes(b"\xff\xfe\x00rule")
    with pytest.raises(RuleFileError) as info:
        load_rules(binary)
    # issue 12: the position of the first bad byte, no longer 0:0
    assert str(info.value).startswith(f"{binary}:1:1: not UTF-8")


def test_not_utf8_names_line_and_column_of_the_first_bad_byte(tmp_path: Path) -> None:
    path = tmp_path / "latin1.rules"
    path.write_bytes("name: x\n# caf\u00e9 ok\nrule A: \xe9".encode() + b" \xe9t\xe9\n")
    with pytest.raises(RuleFileError) as info:
        load_rules(path)
    assert (info.value.line, info.value.col) == (3, 11)  # columns count characters
    assert "byte 0xe9" in str(info.value)


def _many_rules(n: int, overlap_at: int | None = None) -> str:
    """n exclusive rules, each a distinct 3x3 pattern of '#', '.' and 'O' around '@' (pairwise
    disjoint); with ``overlap_at`` the last rule repeats that rule's pattern."""
    lines = ["name: many", "states: inactive=I active=A", "exclusive: yes", ""]
    for i in range(n):
        k = overlap_at if (overlap_at is not None and i == n - 1) else i
        sym = ["#.O"[(k // 3**d) % 3] for d in range(8)]
        lines += [
            f"rule R{i}: set active",
            f"    {' '.join(sym[0:3])}",
            f"    {sym[3]} @ {sym[4]}",
            f"    {' '.join(sym[5:8])}",
            "",
        ]
    return "\n".join(lines)


def test_exclusivity_check_is_not_pairwise_and_reports_the_first_pair(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The check reads each rule's tests once per cell (bit boards over all rules), never once
    per pair of rules: the pairwise scan took 6.2 s on 2,000 rules."""
    from ca_env.rulelang import language, parse_rules

    calls = {"n": 0}
    real = language.Rule.allowed

    def counted(self, *args):
        calls["n"] += 1
        return real(self, *args)

    monkeypatch.setattr(language.Rule, "allowed", counted)
    parsed = parse_rules(_many_rules(2000))
    assert len(parsed.rules) == 2000
    cells = len({o for rule in parsed.rules for o in rule.cells})
    assert calls["n"] <= 2000 * cells  # linear in the rules (a pairwise scan: 2000 x 1999 / 2 pairs)
    with pytest.raises(RuleFileError, match=r"rules R5 \(line 30\) and R300 can match") as info:
        parse_rules(_many_rules(301, overlap_at=5))
    assert info.value.line == 4 + 300 * 5 + 1


STATEFUL = """\
states: inactive=I active=A
initial: active
exclusive: no

rule W1: when inactive, set active   # wake up
    a . a
    n @ I
    a I I

rule M1: when active, move E, set inactive
    ? ? ?
    n @ .
    ? I I
"""


def test_states_when_and_set(tmp_path: Path) -> None:
    rules, _ = load_text(tmp_path, STATEFUL)
    assert rules.states == ("inactive", "active") and rules.state_symbols == ("I", "A")
    assert rules.initial_state == 1 and rules.num_categories == MODULE + 2
    inactive, active = MODULE, MODULE + 1
    w1, m1 = rules.rules
    assert w1.cells[(0, 0)] == frozenset({inactive}) and w1.move == 0 and w1.set_state == 1
    assert m1.cells[(0, 0)] == frozenset({active}) and m1.move == 3 and m1.set_state == 0
    assert w1.cells[(1, 0)] == frozenset({inactive})  # 'I'
    assert w1.cells[(-1, 1)] == frozenset({EMPTY, OBSTACLE, inactive})  # 'a': anything but active
    assert list(rules.set_states) == [1, 0] and list(rules.moves) == [0, 3]


def test_slide_along_state_letters_is_physical(tmp_path: Path) -> None:
    """A slide supported by 'I' modules passes the physics check; by 'a' (maybe empty) it fails."""
    text = STATEFUL.replace("    ? I I\n", "    ? a I\n")
    assert_error(tmp_path, text, 10, 1, "a slide needs modules")


# -- compiled matcher vs Rule.matches ------------------------------------------------------------------


def random_neighbourhoods(rng: np.random.Generator, rules, count: int) -> np.ndarray:
    """(count, 2ry+1, 2rx+1) categories, the centre a module; biased towards rule-like scenes."""
    h, w = 2 * rules.radius_y + 1, 2 * rules.radius_x + 1
    cats = rules.num_categories
    probs = np.array([0.45, 0.1] + [0.45 / (cats - 2)] * (cats - 2))
    grids = rng.choice(cats, size=(count, h, w), p=probs).astype(np.uint8)
    grids[:, rules.radius_y, rules.radius_x] = rng.integers(MODULE, cats, size=count)
    # half of them copy a real rule's tests, with one random cell perturbed, to hit matches
    for j in range(0, count, 2):
        rule = rules.rules[rng.integers(len(rules.rules))]
        for (dx, dy), ok in rule.cells.items():
            grids[j, rules.radius_y - dy, rules.radius_x + dx] = rng.choice(sorted(ok))
        if rng.random() < 0.5:
            grids[j, rng.integers(h), rng.integers(w)] = rng.integers(cats)
        grids[j, rules.radius_y, rules.radius_x] = max(grids[j, rules.radius_y, rules.radius_x], MODULE)
    return grids


@pytest.mark.parametrize("name", available_rule_sets())
def test_compiled_matcher_agrees_with_rule_matches(name: str) -> None:
    rules = load_rules(name)
    rng = np.random.default_rng(0)
    grids = random_neighbourhoods(rng, rules, 4000)
    rx, ry = rules.radius_x, rules.radius_y
    matched = 0
    for grid in grids:
        cells = np.zeros((1, 1, grid.shape[0] + 2, grid.shape[1] + 2), dtype=np.uint8)
        cells[0, 0, 1:-1, 1:-1] = grid[::-1]  # the grid is drawn north-up; window rows run south-up

        def category_at(dx: int, dy: int, grid=grid) -> int:
            return int(grid[ry - dy, rx + dx])

        expected = rules.first_match(category_at)
        got = K.match_rule(cells, 0, 0, rx + 1, ry + 1, rules.forbid, rx, ry)
        assert got == expected, f"{name}: compiled {got}, Rule.matches {expected}\n{grid}"
        if rules.exclusive:
            assert sum(r.matches(category_at) for r in rules.rules) <= 1
        matched += expected >= 0
    assert matched > 500, "too few matches: the comparison would be weak"


def test_parse_rules_defaults_source() -> None:
    with pytest.raises(RuleFileError) as info:
        parse_rules("nonsense")
    assert str(info.value).startswith("<string>:1:1: ")
