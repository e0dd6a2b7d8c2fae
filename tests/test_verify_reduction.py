"""The verifier's partial-order reduction, and the properties grounded and livelock freedom.

The reduction (round-robin) must give the verdicts of the full search on every case, reach
every configuration the full search reaches, and exactly its round-boundary states: those are
the three facts the soundness argument in docs/verification.md rests on.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from ca_env.cli import main
from ca_env.core.terrain import parse_terrain
from ca_env.core.world import parse_shape
from ca_env.rulelang import load_rules
from ca_env.verify import HOLDS, PROPERTIES, VIOLATED, Explorer, VerifyError, verify

_SWEEP_PATH = Path(__file__).resolve().parents[1] / "rules" / "tools" / "verify_sweep.py"
_spec = importlib.util.spec_from_file_location("verify_sweep", _SWEEP_PATH)
assert _spec is not None and _spec.loader is not None
sweep = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sweep)

#: the full search of a small sweep case stays well under this
_FULL_BOUND = 3_000_000


def _small_cases():
    """Every case of verify_sweep.py on its small robots, with the family's rule sets, and the
    5-rule set on flat ground; 3x3 is marked slow (seconds each in the full search)."""
    out = []
    for family in ("low", "high"):
        for shape, terrain in sweep.cases(family):
            if shape not in sweep.SMALL_SHAPES:
                continue
            for rules in sweep.FAMILY_RULES[family]:
                marks = [pytest.mark.slow] if shape == "3x3" else []
                out.append(pytest.param(rules, shape, terrain, marks=marks, id=f"{rules}-{shape}-{terrain}"))
    for shape in sweep.SMALL_SHAPES:
        out.append(pytest.param("five", shape, "flat", id=f"five-{shape}-flat"))
    return out


@pytest.mark.parametrize(("rules", "shape", "terrain"), _small_cases())
def test_reduced_and_full_search_give_the_same_verdicts(rules, shape, terrain):
    full = verify(rules, shape, terrain, "round-robin", max_states=_FULL_BOUND, reduce=False)
    reduced = verify(rules, shape, terrain, "round-robin", max_states=_FULL_BOUND)
    assert full.complete and reduced.complete
    assert reduced.verdicts == full.verdicts
    assert reduced.states <= full.states
    assert reduced.exact == full.exact


def _configurations(rules: str, shape: str, terrain: str, reduce: bool):
    """(every configuration reached, processed bits dropped; the round-boundary states)."""
    explorer = Explorer(load_rules(rules), parse_shape(shape), parse_terrain(terrain), "round-robin", reduce)
    ex = explorer.explore()
    assert ex.complete
    configs, boundary = set(), set()
    for key in ex.keys:
        boards, proc, code = explorer.unpack(key)
        configs.add((tuple(boards), code))
        if proc == 0:
            boundary.add(key)
    return configs, boundary


@pytest.mark.parametrize(
    ("rules", "shape", "terrain"),
    [
        ("five", "3x3", "flat"),
        ("five", "4x2", "flat"),
        ("eight_rulesmd", "3x2", "pits:x=4,d=1,w=2,gap=6,n=1"),  # splits
        ("eight", "3x2", "step:x=4,h=2"),  # deadlocks
        ("twentytwo", "3x2", "wall:x=4,h=3,w=1"),
        ("twentytwo_without_a5", "3x2", "wall:x=4,h=3,w=1"),
        ("five", "3x2", "pits:x=4,d=1,w=6,gap=6,n=1"),  # airborne
    ],
)
def test_reduction_reaches_every_configuration_and_exactly_the_round_boundaries(rules, shape, terrain):
    full_cfg, full_rb = _configurations(rules, shape, terrain, reduce=False)
    red_cfg, red_rb = _configurations(rules, shape, terrain, reduce=True)
    assert red_cfg == full_cfg
    assert red_rb == full_rb


@pytest.mark.parametrize(
    ("rules", "shape", "terrain"),
    [("twentytwo", "3x2", "step:x=4,h=2"), ("five", "3x3", "flat"), ("eight", "3x2", "wall:x=4,h=1,w=1")],
)
def test_certainly_idle_modules_never_fire_in_any_order_of_the_round(rules, shape, terrain):
    """The lemma behind the reduction, by brute force: from states of the full graph, follow
    every order of the round's remaining turns; a module called certainly idle never fires."""
    explorer = Explorer(load_rules(rules), parse_shape(shape), parse_terrain(terrain), "round-robin", False)
    ex = explorer.explore(reference=True)
    keys = list(ex.keys)
    fw, pad = explorer.fw, explorer.pad
    checked = 0
    for key in keys[:: max(1, len(keys) // 120)]:
        boards, proc, code = explorer.unpack(key)
        obstacles = explorer.obstacle_board(explorer.fx0_of_code(code))
        occ = 0
        for b in boards:
            occ |= b
        matched = 0
        for f in explorer.fire_boards(boards, obstacles):
            matched |= f
        idle = explorer.certainly_idle(boards, obstacles, occ & ~proc, matched)
        checked += idle != 0
        # (state, the idle modules' cells in that state's frame): frames put the westmost
        # column at `pad`, so a move that changes it shifts every cell
        stack = [(key, idle)]
        seen = {(key, idle)}
        while stack:
            k, cells = stack.pop()
            bk, proc_k, _ = explorer.unpack(k)
            if not proc_k and k != key:
                continue  # the round is over
            occ_k = 0
            for b in bk:
                occ_k |= b
            for succ, _dx, p, rule, split, _exact in explorer.successors(k):
                if rule < 0:
                    nxt = cells
                else:
                    assert not (cells >> p) & 1, "a certainly idle module fired"
                    off = explorer.rule_moves[rule][0]
                    moved = (occ_k & ~(1 << p)) | (1 << (p + off))
                    mincol = min(q % fw for q in range(moved.bit_length()) if (moved >> q) & 1)
                    delta = mincol - pad
                    nxt = cells >> delta if delta >= 0 else cells << -delta
                if not split and (succ, nxt) not in seen:
                    seen.add((succ, nxt))
                    stack.append((succ, nxt))
    assert checked > 0


def test_reduction_is_much_smaller_on_bigger_robots():
    full = verify("five", "4x3", "flat", reduce=False)
    reduced = verify("five", "4x3", "flat")
    assert reduced.verdicts == full.verdicts
    assert reduced.states * 5 < full.states


def test_async_is_not_reduced():
    a = verify("five", "3x3", "flat", "async")
    b = verify("five", "3x3", "flat", "async", reduce=False)
    assert (a.states, a.transitions, a.verdicts) == (b.states, b.transitions, b.verdicts)


# -- grounded ------------------------------------------------------------------------------------


def _touches(positions: np.ndarray, terrain: str) -> bool:
    ter = parse_terrain(terrain)
    for x, y in positions.tolist():
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            if ter.obstacles(np.array([x + dx]), np.array([y + dy]))[0]:
                return True
    return False


def test_five_walks_over_a_wide_pit_in_the_air():
    """The paper's model has no gravity: the caterpillar crosses a pit wider than itself with no
    module touching anything; grounded names it, with the shortest path to such a state."""
    terrain = "pits:x=4,d=1,w=6,gap=6,n=1"
    result = verify("five", "3x2", terrain)
    assert result.verdicts["grounded"] == VIOLATED
    assert result.verdicts["safety"] == HOLDS
    trace = result.traces["grounded"]
    assert not _touches(trace.steps[-1].positions, terrain)
    assert _touches(trace.start_positions, terrain)
    assert all(_touches(s.positions, terrain) for s in trace.steps[:-1] if s.rule != "-")
    full = verify("five", "3x2", terrain, reduce=False)
    assert full.verdicts == result.verdicts
    assert len(full.traces["grounded"].steps) >= len([s for s in trace.steps if s.rule != "-"])


@pytest.mark.parametrize(
    ("rules", "shape", "terrain"),
    [
        ("five", "3x3", "flat"),
        ("eight_rulesmd", "3x2", "bumps:x=4,h=1,w=1,gap=6,n=1"),
        ("twentytwo", "3x2", "wall:x=4,h=2,w=1"),
    ],
)
def test_sets_on_the_ground_stay_grounded(rules, shape, terrain):
    assert verify(rules, shape, terrain).verdicts["grounded"] == HOLDS


def test_properties_selects_the_verdicts():
    r = verify("five", "3x2", "pits:x=4,d=1,w=6,gap=6,n=1", properties=("safety", "grounded"))
    assert r.verdicts == {"safety": HOLDS, "grounded": VIOLATED}
    assert set(r.traces) == {"grounded"}
    assert set(verify("five", "3x2").verdicts) == set(PROPERTIES)
    with pytest.raises(VerifyError, match="unknown property"):
        verify("five", "3x2", properties=("flying",))


def test_cli_reports_grounded_and_livelock(capsys):
    assert (
        main(
            [
                "verify",
                "--rules",
                "five",
                "--shape",
                "3x2",
                "--terrain",
                "pits:x=4,d=1,w=6,gap=6,n=1",
                "--quiet",
            ]
        )
        == 1
    )
    out = capsys.readouterr().out
    assert "grounded violated" in out and "livelock-free holds" in out
    assert main(["verify", "--rules", "five", "--shape", "3x2", "--no-reduction", "--json"]) == 0
    import json

    data = json.loads(capsys.readouterr().out)
    assert data["states"] == 456 and data["grounded"] == HOLDS and data["livelock_free"] == HOLDS


@pytest.mark.slow
def test_compiled_reduction_equals_the_reference_with_two_states_over_a_wall():
    """A case where moving modules of both states are possible writers at once (the reference
    once over-approximated their destinations' states: the compiled search differed)."""
    explorer = Explorer(
        load_rules("twentytwo_without_a5"),
        parse_shape("3x3"),
        parse_terrain("wall:x=4,h=6,w=1"),
        "round-robin",
    )
    fast, ref = explorer.explore(), explorer.explore(reference=True)
    assert list(fast.keys) == list(ref.keys)
    assert np.array_equal(np.asarray(fast.edge_dst), np.asarray(ref.edge_dst))


# -- the lead's adversarial fixtures, and robots that rise out of the frame -----------------------

_ADVERSARIAL = Path(__file__).resolve().parent / "data" / "adversarial"


def test_the_toggler_is_a_livelock_and_the_flyer_leaves_the_ground():
    toggler = verify(str(_ADVERSARIAL / "toggler.rules"), "3x2")
    assert toggler.verdicts["livelock_free"] == VIOLATED
    assert toggler.verdicts["progress"] == VIOLATED
    assert all(s.move == "stay" for s in toggler.traces["livelock_free"].steps)
    flyer = verify(str(_ADVERSARIAL / "flyer.rules"), "3x2", "wall:x=4,h=1,w=1")
    assert flyer.verdicts["grounded"] == VIOLATED
    assert not _touches(flyer.traces["grounded"].steps[-1].positions, "wall:x=4,h=1,w=1")


_RISER = """
name: riser
rule R1: move NE
    ? # .
    ? @ .
    ? ? ?
rule R2: move NE
    ? . .
    ? @ #
    ? ? ?
"""


@pytest.mark.parametrize("reference", [False, True])
def test_a_robot_that_rises_for_ever_is_airborne_and_nothing_else_is_claimed(reference):
    """Two modules leapfrog north-east for ever. The frame ends above any robot that touches the
    terrain: such a state is airborne (grounded violated, a real path) and is not expanded, so
    the other verdicts are unknown, not a deadlock at the frame's edge."""
    from ca_env.rulelang import parse_rules

    r = verify(parse_rules(_RISER, "riser.rules"), "1x2", reference=reference)
    assert r.verdicts["grounded"] == VIOLATED
    others = {v for k, v in r.verdicts.items() if k != "grounded"}
    assert others == {"unknown (the robot rises out of the frame)"}
