"""Invariants of the fast core, checked by hypothesis against independent reference code.

Module count kept, one module per cell, none in an obstacle, connectivity reported right
(``WorldBatch.components()`` and the S_COMPONENTS / S_LARGEST stats against a flood fill),
every executed move legal on the state just before it, window consistent with positions,
and ``legal_masks`` equal to the reference legality for every module.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_sim import ReferenceWorld, available_rule_sets, flood_components, terrain_specs

from ca_env.core import kernels as K
from ca_env.core.geometry import MODULE
from ca_env.core.rng import seed_states
from ca_env.core.simulator import Simulator
from ca_env.core.terrain import parse_terrain
from ca_env.core.world import Shape, WorldBatch
from ca_env.rulelang import load_rules

RULE_SETS = available_rule_sets()
SCHEDULERS = ["round-robin", "async", "sync"]


@st.composite
def runs(draw: st.DrawFn) -> tuple[str, str, str, str, int, int, list[int]]:
    width = draw(st.integers(2, 8))
    height = draw(st.integers(1, 5))
    depth = draw(st.sampled_from([1, 1, 2, 3]))
    shape = f"{width}x{height}x{depth}"
    return (
        draw(st.sampled_from(RULE_SETS)),
        shape,
        draw(terrain_specs(width)),
        draw(st.sampled_from(SCHEDULERS)),
        draw(st.integers(0, 2**31)),
        draw(st.integers(1, 3)),
        draw(st.lists(st.integers(1, 60), min_size=1, max_size=4)),
    )


def reference_world(world: WorldBatch, b: int) -> ReferenceWorld:
    positions = [tuple(int(v) for v in p) for p in world.pos[b]]
    return ReferenceWorld(world.terrain, positions, [int(s) for s in world.state[b]])


def assert_world_sound(world: WorldBatch, n_modules: int, check_stats: bool) -> None:
    terrain = world.terrain
    comps = world.components()
    masks = world.legal_masks()
    for b in range(world.batch):
        pos = world.pos[b]
        assert pos.shape == (n_modules, 3)
        assert len({tuple(p) for p in pos.tolist()}) == n_modules, "two modules share a cell"
        assert not any(terrain.is_obstacle(int(x), int(y)) for x, y, _ in pos), "module in an obstacle"
        assert int((world.cells[b] >= MODULE).sum()) == n_modules, "module count changed in the window"
        sizes = flood_components(tuple(p) for p in pos.tolist())
        assert (comps[b, 0], comps[b, 1]) == (len(sizes), sizes[0])
        if check_stats:
            assert world.stats[b, K.S_COMPONENTS] == len(sizes)
            assert world.stats[b, K.S_LARGEST] == sizes[0]
        ref = reference_world(world, b)
        assert [ref.legal_mask(i) for i in range(n_modules)] == masks[b].tolist()
    world.check_invariants()


@settings(max_examples=60)
@given(run=runs())
def test_invariants_hold_during_runs(run) -> None:
    rules, shape, terrain, scheduler, seed, batch, chunks = run
    sim = Simulator(
        load_rules(rules), shape=shape, terrain=terrain, batch=batch, scheduler=scheduler, seed=seed
    )
    n = sim.world.modules
    assert_world_sound(sim.world, n, check_stats=False)
    for rounds in chunks:
        sim.run(rounds)
        assert_world_sound(sim.world, n, check_stats=True)


@settings(max_examples=60)
@given(run=runs())
def test_every_logged_move_is_legal_and_first_match(run) -> None:
    """Replay each world's move log on a reference world, checking each move before making it."""
    rules, shape, terrain, scheduler, seed, batch, chunks = run
    sim = Simulator(
        load_rules(rules),
        shape=shape,
        terrain=terrain,
        batch=batch,
        scheduler=scheduler,
        seed=seed,
        log_capacity=100_000,
    )
    start = sim.world.copy()
    for rounds in chunks:
        sim.run(rounds)
    rule_set = sim.rules
    for b in range(batch):
        assert sim.world.stats[b, K.S_LOGGED] < sim.log.shape[1]
        ref = reference_world(start, b)
        for rnd, step, module, last in sim.logged_moves(b).tolist():
            if scheduler == "sync":
                d, new_state = last, -1  # the log holds the executed direction
            else:
                # the logged rule must be the first one that matches, on the state at that turn
                assert rule_set.first_match(ref.around(module)) == last, (rnd, step, module)
                d, new_state = rule_set.rules[last].move, rule_set.rules[last].set_state
            assert ref.is_legal(module, d), f"round {rnd} step {step}: module {module} made illegal move {d}"
            if d:
                ref.move(module, d)
            if new_state >= 0:
                ref.states[module] = new_state
        np.testing.assert_array_equal(np.array(ref.positions), sim.world.pos[b])
        if scheduler != "sync" or rule_set.num_states == 1:
            np.testing.assert_array_equal(np.array(ref.states), sim.world.state[b])


@st.composite
def scattered_worlds(draw: st.DrawFn) -> tuple[str, list[tuple[int, int, int]], list[int], int]:
    """Arbitrary module sets (often in pieces, often touching terrain) in a small box."""
    terrain_spec = draw(
        st.sampled_from(
            [
                "flat",
                "step:x=4,h=2",
                "bumps:x=1,h=1,w=1,gap=1,n=4",
                "pits:x=2,d=2,w=2,gap=1,n=3",
                "random:h=3,seed=3,x=0,length=12",
            ]
        )
    )
    terrain = parse_terrain(terrain_spec)
    depth = draw(st.integers(1, 2))
    free = [
        (x, y, z)
        for z in range(depth)
        for y in range(-2, 6)
        for x in range(0, 12)
        if not terrain.is_obstacle(x, y)
    ]
    cells = draw(st.lists(st.sampled_from(free), min_size=1, max_size=40, unique=True))
    num_states = draw(st.integers(1, 2))
    states = draw(st.lists(st.integers(0, num_states - 1), min_size=len(cells), max_size=len(cells)))
    return terrain_spec, cells, states, depth


def place_modules(terrain_spec: str, cells: list, states: list[int], depth: int) -> WorldBatch:
    """A one-world batch with modules wherever the test says (a window that holds them all)."""
    terrain = parse_terrain(terrain_spec)
    n = len(cells)
    world = WorldBatch(
        shape=Shape(n, 1, depth),
        terrain=terrain,
        cells=np.zeros((1, depth, 24, 48), dtype=np.uint8),
        pos=np.array([cells], dtype=np.int64),
        state=np.array([states], dtype=np.uint8),
        x0=np.array([-18], dtype=np.int64),
        y0=terrain.y_min - 2,
        rng=seed_states(0, 1),
        stats=np.zeros((1, K.NUM_STATS), dtype=np.int64),
        start_sum_x=np.zeros(1, dtype=np.int64),
        radius_x=2,
        radius_y=2,
        tmap=np.ascontiguousarray(terrain.solid, dtype=np.uint8),
    )
    world.redraw()
    return world


@settings(max_examples=200)
@given(world_spec=scattered_worlds())
def test_legal_masks_and_components_on_arbitrary_configurations(world_spec) -> None:
    terrain_spec, cells, states, depth = world_spec
    world = place_modules(terrain_spec, cells, states, depth)
    world.check_invariants()
    sizes = flood_components(cells)
    comps = world.components()
    assert (comps[0, 0], comps[0, 1]) == (len(sizes), sizes[0])
    ref = ReferenceWorld(world.terrain, list(cells), list(states))
    assert world.legal_masks()[0].tolist() == [ref.legal_mask(i) for i in range(len(cells))]


def test_legal_mask_examples() -> None:
    """Hand-checked cases, so the reference legality itself is pinned down."""
    # a 2x2 block on the floor: every module can only roll round a corner of the block
    # (SW module: NW round (0,1); SE: NE round (1,1); NW: NE and SW; NE: SE and NW); no slide
    # is legal, since a slide needs modules along both the start and the target
    world = place_modules("flat", [(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0)], [0] * 4, 1)
    bits = {name: 1 << d for d, name in enumerate(("stay", "N", "NE", "E", "SE", "S", "SW", "W", "NW"))}
    expected = [
        bits["stay"] | bits["NW"],
        bits["stay"] | bits["NE"],
        bits["stay"] | bits["NE"] | bits["SW"],
        bits["stay"] | bits["SE"] | bits["NW"],
    ]
    assert world.legal_masks()[0].tolist() == expected
    # a lone module has no move at all (nothing to slide along, no pivot)
    assert place_modules("flat", [(3, 0, 0)], [0], 1).legal_masks()[0, 0] == 1
    # a module beside a column slides up along it; the floor is no surface to slide on
    col = place_modules("flat", [(0, 0, 0), (0, 1, 0), (1, 0, 0)], [0] * 3, 1)
    assert (col.legal_masks()[0, 2] >> 1) & 1  # (1,0) slides N along (0,0)-(0,1)
    assert not (col.legal_masks()[0, 2] >> 3) & 1  # E along the floor only: illegal
