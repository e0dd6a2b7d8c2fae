"""Exhaustive verification: exact verdicts on small robots, cross-checked against the simulator."""

from __future__ import annotations

import itertools
import json
import re
from importlib.resources import files

import numpy as np
import pytest

from ca_env.cli import main
from ca_env.core.simulator import Simulator
from ca_env.core.terrain import parse_terrain
from ca_env.core.world import parse_shape
from ca_env.rulelang import load_rules, parse_rules
from ca_env.verify import HOLDS, PROPERTIES, UNKNOWN_BOUND, VIOLATED, Explorer, TerrainZones, verify
from ca_env.verify.graph import find_non_progress_cycle, strongly_connected


def _v3(verdicts: dict[str, str]) -> dict[str, str]:
    """The three verdicts of the paper's claims (grounded and livelock_free are checked apart)."""
    return {k: verdicts[k] for k in ("safety", "deadlock_free", "progress")}


def _connected(cells: set[tuple[int, int]]) -> bool:
    start = next(iter(cells))
    seen, stack = {start}, [start]
    while stack:
        x, y = stack.pop()
        for nb in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if nb in cells and nb not in seen:
                seen.add(nb)
                stack.append(nb)
    return len(seen) == len(cells)


# -- the paper's claims for the 5-rule set ------------------------------------------------------


@pytest.mark.parametrize(("shape", "states"), [("3x2", 456), ("4x2", 2294), ("3x3", 7663)])
def test_five_round_robin_is_safe_deadlock_free_and_progressing(shape, states):
    result = verify("five", shape, "flat", "round-robin", reduce=False)
    assert result.complete
    assert result.verdicts == {p: HOLDS for p in PROPERTIES}
    assert result.states == states
    assert not result.traces


@pytest.mark.slow
@pytest.mark.parametrize(("shape", "states"), [("4x3", 74219), ("5x3", 750565)])
def test_five_round_robin_larger(shape, states):
    result = verify("five", shape, "flat", "round-robin", reduce=False)
    assert result.all_hold and result.states == states


@pytest.mark.parametrize("shape", ["3x2", "4x2", "3x3", "4x3"])
def test_five_async_splits_at_the_north_east_corner(shape):
    """Lemma 3: the trailing rider reaches N (east of the leader's old place H, above I), the leader
    slides I -> J with R5 and leaves it hanging."""
    result = verify("five", shape, "flat", "async")
    assert result.verdicts["safety"] == VIOLATED
    assert result.verdicts["deadlock_free"] == HOLDS
    trace = result.traces["safety"]
    steps = trace.steps
    final = {tuple(p) for p in steps[-1].positions.tolist()}
    assert not _connected(final)
    assert all(_connected({tuple(p) for p in s.positions.tolist()}) for s in steps[:-1])
    leader, last = steps[-1].module, steps[-1]
    assert last.rule == "R5"
    w, h = parse_shape(shape).width, parse_shape(shape).height
    # the leader went round the NE corner (R4) earlier and now slides down the east face
    r4 = [i for i, s in enumerate(steps) if s.module == leader and s.rule == "R4"]
    assert r4, "the leader never rounded the NE corner"
    ix, iy = last.at
    hanging = steps[-1].positions[[i for i in range(w * h) if i != leader]]
    lonely = [tuple(p) for p in hanging.tolist() if tuple(p) == (ix, iy + 1)]
    assert lonely == [(ix, iy + 1)], "the piece cut off is not the cell at N above I"
    # between the leader's H->I (R4) and I->J (R5) the trailer moved at least twice
    trailer_moves = [s for s in steps[r4[-1] + 1 : -1] if s.module != leader]
    assert len(trailer_moves) >= 2
    assert all(s.rule in ("R2", "R3") for s in trailer_moves)


# -- the 8-rule set over obstacles ---------------------------------------------------------------


@pytest.mark.parametrize("terrain", ["step:x=4,h=1", "wall:x=4,h=1,w=1", "bumps:x=4,h=1,w=1,gap=2,n=2"])
def test_eight_crosses_obstacles_of_height_h_minus_1(terrain):
    result = verify("eight", "3x2", terrain, "round-robin")
    assert result.complete
    assert _v3(result.verdicts) == {"safety": HOLDS, "deadlock_free": HOLDS, "progress": HOLDS}


@pytest.mark.parametrize("terrain", ["step:x=4,h=2", "wall:x=4,h=2,w=1"])
def test_eight_deadlocks_in_one_piece_at_height_h(terrain):
    result = verify("eight", "3x2", terrain, "round-robin")
    assert result.verdicts["safety"] == HOLDS
    assert result.verdicts["deadlock_free"] == VIOLATED
    final = result.traces["deadlock_free"].steps[-1].positions
    assert _connected({tuple(p) for p in final.tolist()})
    assert final[:, 0].max() == 3  # pressed against the obstacle at x = 4


def test_eight_on_flat_ground_equals_five():
    """The same full graph (the reduced ones differ: the reduction reads the rules' tests)."""
    a = verify("eight", "3x2", "flat", "round-robin", reduce=False)
    b = verify("five", "3x2", "flat", "round-robin", reduce=False)
    assert (a.states, a.transitions, a.verdicts) == (b.states, b.transitions, b.verdicts)


# -- soundness of the bound and of the reductions -----------------------------------------------


def test_max_states_never_claims_safe():
    result = verify("five", "3x3", "flat", "round-robin", max_states=500)
    assert not result.complete
    assert result.states <= 500
    assert set(result.verdicts.values()) == {UNKNOWN_BOUND}


def test_simulator_round_ends_are_reachable_states():
    """Every configuration the simulator shows at a round end is a reachable round-boundary state."""
    rules = load_rules("five")
    explorer = Explorer(rules, parse_shape("3x3"), parse_terrain("flat"), "round-robin")
    ex = explorer.explore()
    reachable = set(ex.keys)
    sim = Simulator(load_rules(rules), shape="3x3", batch=4, seed=3)
    for _ in range(60):
        sim.run(1)
        for b in range(4):
            pos = sim.world.pos[b, :, :2]
            boards = [0] * rules.num_states
            lo = pos[:, 0].min()
            for (x, y), s in zip(pos.tolist(), sim.world.state[b].tolist(), strict=True):
                boards[s] |= 1 << explorer.bit(explorer.pad + x - int(lo), y)
            assert explorer.pack(boards, 0, 0) in reachable


def test_async_split_is_what_the_simulator_sees():
    sim = Simulator(load_rules("five"), shape="3x2", batch=32, scheduler="async", seed=1)
    sim.run(200)
    assert any(s.disconnected_round is not None for s in sim.summaries())


def test_terrain_zones():
    assert TerrainZones.of(parse_terrain("flat")).invariant
    z = TerrainZones.of(parse_terrain("step:x=4,h=2"))
    assert (z.invariant, z.west, z.east) == (False, 4, 4)
    z = TerrainZones.of(parse_terrain("wall:x=4,h=2,w=3"))
    assert (z.invariant, z.west, z.east) == (False, 4, 7)


# -- progress: livelocks that stay put or drift west ---------------------------------------------

_TOGGLE = """
name: toggle
states: plain=P other=Q
rule A: when plain, set other
    ? ? ?
    ? @ ?
    ? ? ?
rule B: when other, set plain
    ? ? ?
    ? @ ?
    ? ? ?
"""


def _mirrored_five() -> str:
    """The 5-rule set reflected west-east: it walks west."""
    swap = {"NE": "NW", "NW": "NE", "E": "W", "W": "E", "SE": "SW", "SW": "SE"}
    text = (files("ca_env.rulesets") / "five.rules").read_text(encoding="utf-8")
    out = []
    for line in text.splitlines():
        if line.startswith("rule"):
            line = re.sub(r"move (\w+)", lambda m: f"move {swap.get(m[1], m[1])}", line)
        elif line[:1] in " \t" and line.strip():
            line = "    " + " ".join(reversed(line.split()))
        elif line.startswith("name:"):
            line = "name: five-west"
        out.append(line)
    return "\n".join(out)


def test_state_toggling_is_a_zero_livelock():
    rules = parse_rules(_TOGGLE, "toggle.rules")
    for scheduler in ("round-robin", "async"):
        result = verify(rules, "3x2", "flat", scheduler)
        assert _v3(result.verdicts) == {"safety": HOLDS, "deadlock_free": HOLDS, "progress": VIOLATED}
        assert result.verdicts["livelock_free"] == VIOLATED  # nothing moves: a livelock
        for prop in ("progress", "livelock_free"):
            trace = result.traces[prop]
            assert trace.cycle_start is not None
            assert all(s.move == "stay" for s in trace.steps)
            assert "livelock" in trace.description


def test_westward_walker_fails_progress_with_a_negative_cycle():
    rules = parse_rules(_mirrored_five(), "five-west.rules")
    result = verify(rules, "3x2", "flat", "round-robin")
    assert _v3(result.verdicts) == {"safety": HOLDS, "deadlock_free": HOLDS, "progress": VIOLATED}
    assert result.verdicts["livelock_free"] == HOLDS  # it moves, westward: not a livelock
    trace = result.traces["progress"]
    cycle = trace.steps[trace.cycle_start :]
    dx = sum({"W": -1, "NW": -1, "SW": -1}.get(s.move, 0) for s in cycle)
    assert dx < 0
    assert result.states == verify("five", "3x2", "flat", "round-robin").states  # mirror image


def _brute_min_cycle(n, edges):
    """Least total weight over simple cycles (None if acyclic), by enumeration."""
    out = {}
    for u, v, w in edges:
        out.setdefault(u, []).append((v, w))
    best = None
    for start in range(n):
        stack = [(start, 0, {start})]
        while stack:
            u, total, seen = stack.pop()
            for v, w in out.get(u, ()):
                if v == start:
                    best = total + w if best is None else min(best, total + w)
                elif v > start and v not in seen:
                    stack.append((v, total + w, seen | {v}))
    return best


@pytest.mark.parametrize("seed", range(40))
def test_non_progress_cycle_agrees_with_enumeration(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 8))
    m = int(rng.integers(1, 3 * n))
    edges = [(int(rng.integers(n)), int(rng.integers(n)), int(rng.integers(-1, 2))) for _ in range(m)]
    if seed % 3 == 0:  # mostly eastward graphs, like real rule sets
        edges = [(u, v, abs(w)) for u, v, w in edges]
    src, dst, w = (np.array(c, np.int64) for c in zip(*edges, strict=True))
    found = find_non_progress_cycle(n, src, dst, w, np.zeros(n, np.int64))
    best = _brute_min_cycle(n, edges)
    assert (found is not None) == (best is not None and best <= 0)
    if found is not None:
        assert int(w[found].sum()) <= 0
        assert all(dst[a] == src[b] for a, b in itertools.pairwise(found + found[:1]))


def test_tarjan_matches_mutual_reachability():
    rng = np.random.default_rng(7)
    n = 30
    src = rng.integers(0, n, 60)
    dst = rng.integers(0, n, 60)
    comp = strongly_connected(n, src, dst)
    reach = np.eye(n, dtype=bool)
    reach[src, dst] = True
    for k in range(n):
        reach |= reach[:, [k]] & reach[[k], :]
    assert ((comp[:, None] == comp[None, :]) == (reach & reach.T)).all()


def test_deep_chain_does_not_hit_a_recursion_limit():
    n = 200_000
    src = np.arange(n, dtype=np.int64)
    dst = (src + 1) % n
    w = np.zeros(n, np.int64)
    w[0] = 1
    assert find_non_progress_cycle(n, src, dst, w, np.zeros(n, np.int64)) is None
    w[0] = 0
    assert len(find_non_progress_cycle(n, src, dst, w, np.zeros(n, np.int64))) == n


# -- command line -----------------------------------------------------------------------------


def test_cli_verdicts_exit_status_and_json(capsys, tmp_path):
    assert main(["verify", "--rules", "five", "--shape", "3x2", "--scheduler", "round-robin"]) == 0
    assert "safety holds" in capsys.readouterr().out
    gif = tmp_path / "split.gif"
    code = main(["verify", "--shape", "3x2", "--scheduler", "async", "--json", "--trace-gif", str(gif)])
    assert code == 1
    out = json.loads(capsys.readouterr().out)
    assert out["safety"] == "violated" and out["states"] == 74
    assert out["counterexamples"]["safety"]["steps"][-1]["rule"] == "R5"
    assert gif.stat().st_size > 0
    assert main(["verify", "--shape", "3x3", "--max-states", "100"]) == 3
    assert "unknown (bound reached)" in capsys.readouterr().out


def test_cli_trace_frames(capsys):
    assert main(["verify", "--shape", "3x2", "--scheduler", "async"]) == 1
    out = capsys.readouterr().out
    assert "counterexample to safety: the robot splits" in out
    assert "module 3 at (0, 1) fires R2 (move NE)" in out
    assert out.count("OOOO") >= 2 * 7


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--shape", "3x2x2"], "one layer"),
        (["--shape", "3x2", "--terrain", "wall:x=1,h=1"], "overlaps terrain"),
        (["--shape", "banana"], "must read WxH"),
        (["--shape", "3x2", "--trace-gif", "x.gif"], "nothing to draw"),
    ],
)
def test_cli_user_errors(capsys, argv, message):
    assert main(["verify", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ca-env: error:") and message in err


# -- the 22-rule set (rules/twentytwo.rules) ----------------------------------------------------


@pytest.mark.parametrize("shape", ["3x2", "4x2", "3x3"])
def test_twentytwo_on_flat_ground_holds_under_round_robin(shape):
    result = verify("twentytwo", shape, "flat", "round-robin")
    assert result.complete and result.exact
    assert _v3(result.verdicts) == {"safety": HOLDS, "deadlock_free": HOLDS, "progress": HOLDS}


@pytest.mark.parametrize("shape", ["3x2", "4x2", "3x3"])
def test_twentytwo_on_flat_ground_under_async_only_an_unfair_toggle_stops_progress(shape):
    """Every interleaving includes one module resting (R1) and waking (A5) in place for ever
    while no other module is picked: progress fails only by that unfair cycle, which random
    round-robin rules out; the set without A5 holds all three."""
    result = verify("twentytwo", shape, "flat", "async")
    assert result.complete and result.exact
    assert _v3(result.verdicts) == {"safety": HOLDS, "deadlock_free": HOLDS, "progress": VIOLATED}
    assert result.verdicts["livelock_free"] == VIOLATED  # the toggle moves nothing
    trace = result.traces["progress"]
    cycle = trace.steps[trace.cycle_start :]
    assert {s.move for s in cycle} == {"stay"} and len({s.module for s in cycle}) == 1
    assert {s.rule for s in cycle} == {"R1", "A5"}
    without = verify("twentytwo_without_a5", shape, "flat", "async")
    assert _v3(without.verdicts) == {"safety": HOLDS, "deadlock_free": HOLDS, "progress": HOLDS}


def test_twentytwo_crosses_a_wall_of_the_robots_height_under_round_robin():
    result = verify("twentytwo", "3x2", "wall:x=4,h=2,w=1", "round-robin")
    assert result.complete
    assert _v3(result.verdicts) == {"safety": HOLDS, "deadlock_free": HOLDS, "progress": HOLDS}


def test_twentytwo_without_a5_deadlocks_in_one_piece_behind_a_wall_one_taller():
    """The 17-rule set shipped before A5 (tests/test_search.py: twentytwo holds here)."""
    result = verify("twentytwo_without_a5", "3x2", "wall:x=4,h=3,w=1", "round-robin")
    assert result.verdicts["safety"] == HOLDS
    assert result.verdicts["deadlock_free"] == VIOLATED
    final = result.traces["deadlock_free"].steps[-1].positions
    assert _connected({tuple(p) for p in final.tolist()})


def test_twentytwo_async_livelock_is_a_state_toggle_over_a_step():
    """Without round-robin's fairness one module may flip inactive/active for ever in place."""
    result = verify("twentytwo", "3x2", "step:x=4,h=2", "async")
    assert _v3(result.verdicts) == {"safety": HOLDS, "deadlock_free": HOLDS, "progress": VIOLATED}
    trace = result.traces["progress"]
    cycle = trace.steps[trace.cycle_start :]
    assert {s.move for s in cycle} == {"stay"} and len({s.module for s in cycle}) == 1


# -- the compiled search against the Python reference -------------------------------------------

_CROSS = [
    ("five", "3x2", "flat", "round-robin"),
    ("five", "3x3", "flat", "round-robin"),
    ("five", "4x2", "flat", "async"),
    ("eight", "3x2", "step:x=4,h=2", "round-robin"),
    ("eight", "3x2", "bumps:x=4,h=1,w=1,gap=2,n=2", "round-robin"),
    ("twentytwo", "3x2", "wall:x=4,h=3,w=1", "async"),  # over-approximated (inexact) edges
    ("twentytwo", "3x2", "step:x=4,h=2", "round-robin"),
]


@pytest.mark.parametrize("reduce", [True, False])
@pytest.mark.parametrize(("rules", "shape", "terrain", "scheduler"), _CROSS)
def test_compiled_search_equals_the_reference(rules, shape, terrain, scheduler, reduce):
    """Same states in the same order, same BFS tree and the same edges, element for element."""
    explorer = Explorer(load_rules(rules), parse_shape(shape), parse_terrain(terrain), scheduler, reduce)
    fast = explorer.explore()
    ref = explorer.explore(reference=True)
    assert fast.complete and ref.complete
    assert list(fast.keys) == list(ref.keys)
    for name in (
        "parent",
        "via_cell",
        "via_rule",
        "via_exact",
        "edge_src",
        "edge_dst",
        "edge_dx",
        "edge_exact",
        "edge_moved",
    ):
        assert np.array_equal(np.asarray(getattr(fast, name)), np.asarray(getattr(ref, name))), name
    assert list(fast.airborne_states) == list(ref.airborne_states)
    assert list(fast.split_states) == list(ref.split_states)
    assert list(fast.deadlock_states) == list(ref.deadlock_states)
    assert fast.info["key_bytes"] <= 64


@pytest.mark.parametrize(("rules", "shape", "terrain", "scheduler"), _CROSS)
def test_window_matching_equals_the_test_loop(rules, shape, terrain, scheduler):
    """The one-word window match and the loop over tests (used when the window does not fit a
    word) find the same rules: same states, tree and edges."""
    from ca_env.verify.compiled import P_WINDOW, CompiledSpace

    explorer = Explorer(load_rules(rules), parse_shape(shape), parse_terrain(terrain), scheduler)
    space = CompiledSpace(explorer)
    assert space.prm[P_WINDOW] & 255  # these rule sets fit the window
    window = space.explore()
    space.prm[P_WINDOW] &= ~255
    loop = space.explore()
    assert np.array_equal(window.keys.rows, loop.keys.rows)
    for name in ("parent", "via_cell", "via_rule", "via_exact", "edge_dst", "edge_indptr"):
        assert np.array_equal(np.asarray(getattr(window, name)), np.asarray(getattr(loop, name))), name
    assert np.array_equal(window.edge_weight[0], loop.edge_weight[0])
    assert list(window.split_states) == list(loop.split_states)
    assert list(window.deadlock_states) == list(loop.deadlock_states)


@pytest.mark.parametrize(("rules", "shape", "terrain", "scheduler"), _CROSS)
def test_compiled_verdicts_and_traces_equal_the_reference(rules, shape, terrain, scheduler):
    fast = verify(rules, shape, terrain, scheduler)
    ref = verify(rules, shape, terrain, scheduler, reference=True)
    assert (fast.states, fast.transitions, fast.verdicts, fast.exact) == (
        ref.states,
        ref.transitions,
        ref.verdicts,
        ref.exact,
    )
    assert {k: t.as_dict() for k, t in fast.traces.items()} == {k: t.as_dict() for k, t in ref.traces.items()}


@pytest.mark.parametrize("limit", [1, 2, 50, 777])
def test_compiled_bound_stops_where_the_reference_stops(limit):
    explorer = Explorer(load_rules("five"), parse_shape("3x3"), parse_terrain("flat"), "round-robin")
    fast, ref = explorer.explore(limit), explorer.explore(limit, reference=True)
    assert not fast.complete and not ref.complete
    assert (fast.num_states, fast.num_transitions, fast.expanded) == (
        ref.num_states,
        ref.num_transitions,
        ref.expanded,
    )
    assert list(fast.keys) == list(ref.keys)


def test_default_bound_is_finite_and_large():
    from ca_env.verify import default_max_states

    assert 1_000_000 <= default_max_states() <= 50_000_000


def test_cli_huge_shape_is_a_one_line_error(capsys):
    assert main(["verify", "--shape", "1000x1000", "--max-states", "10"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ca-env: error:") and "too large" in err and err.count("\n") == 1


# -- the compiled search's compact edges and the memory bound ------------------------------------


@pytest.mark.parametrize("seed", range(20))
def test_csr_cycle_search_with_packed_weights_equals_the_edge_list_one(seed):
    """Weights packed above an exact bit (``w << 1 | exact``), edges grouped by source."""
    from ca_env.verify.graph import find_non_progress_cycle_csr

    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(2, 9))
    m = int(rng.integers(1, 4 * n))
    src = np.sort(rng.integers(0, n, m))
    dst = rng.integers(0, n, m)
    w = rng.integers(-1, 2, m) if seed % 2 else rng.integers(0, 2, m)
    depth = rng.integers(0, 3, n)
    packed = ((w << 1) | rng.integers(0, 2, m)).astype(np.int8)
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(src, minlength=n), out=indptr[1:])
    assert find_non_progress_cycle_csr(n, indptr, dst.astype(np.int32), packed, 1, depth) == (
        find_non_progress_cycle(n, src, dst, w, depth)
    )


@pytest.mark.parametrize("limit", [None, 50, 777])
def test_compiled_edge_columns_read_like_arrays(limit):
    explorer = Explorer(
        load_rules("twentytwo"), parse_shape("3x2"), parse_terrain("wall:x=4,h=3,w=1"), "async"
    )
    fast, ref = explorer.explore(limit), explorer.explore(limit, reference=True)
    for name in ("edge_src", "edge_dx", "edge_exact"):
        col, want = getattr(fast, name), np.asarray(getattr(ref, name))
        assert len(col) == len(want)
        assert np.array_equal(np.asarray(col), want), name
        assert [col[i] for i in (0, len(want) // 2, -1)] == [int(want[i]) for i in (0, len(want) // 2, -1)]
        assert np.array_equal(col[3:40:3], want[3:40:3])
        assert np.array_equal(col[[5, 1, 5]], want[[5, 1, 5]])
    assert np.array_equal(
        np.diff(fast.edge_indptr), np.bincount(np.asarray(ref.edge_src), minlength=fast.num_states)
    )
    assert fast.all_exact == bool(np.asarray(ref.edge_exact).all())
    if limit is None:
        assert fast.all_exact is False  # this row has over-approximated edges


def test_default_bound_follows_the_memory_bound(monkeypatch):
    from ca_env.verify import default_max_states
    from ca_env.verify.explore import _BYTES_PER_STATE_BUDGET

    monkeypatch.setenv("CA_ENV_MAX_BYTES", "4G")
    assert default_max_states() == 4 * 1024**3 // _BYTES_PER_STATE_BUDGET
    monkeypatch.setenv("CA_ENV_MAX_BYTES", "1M")
    assert default_max_states() == 1_000_000  # the floor
    monkeypatch.setenv("CA_ENV_MAX_BYTES", "1T")
    assert default_max_states() == 50_000_000  # the ceiling
