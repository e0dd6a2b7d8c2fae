"""The fast core against the reference simulator: identical trajectories, move by move.

Same seed -> same schedule (both draw from the xoshiro stream of their world), so every
fired rule, every final position and every statistic must agree exactly, for every rule set,
terrain, robot size (layers too), scheduler and batch world.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_sim import ReferenceSim, assert_same_run, available_rule_sets, terrain_specs

from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules

RULE_SETS = available_rule_sets()
SCHEDULERS = ["round-robin", "async", "sync"]


def run_both(
    rules: str,
    shape: str,
    terrain: str,
    scheduler: str,
    seed: int,
    batch: int,
    chunks: list[int],
    support: str = "none",
):
    """Run the fast core in the given chunks of rounds and the reference for the total."""
    sim = Simulator(
        load_rules(rules),
        shape=shape,
        terrain=terrain,
        batch=batch,
        scheduler=scheduler,
        seed=seed,
        log_capacity=200_000,
        support=support,
    )
    for rounds in chunks:
        sim.run(rounds)
    sim.world.check_invariants()
    refs = []
    for b in range(batch):
        ref = ReferenceSim(sim.rules, shape, terrain, scheduler, seed=seed, world_index=b, support=support)
        ref.run(sum(chunks))
        assert_same_run(sim, b, ref)
        refs.append(ref)
    return sim, refs


@settings(max_examples=80)
@given(data=st.data())
def test_random_configurations_match_reference(data: st.DataObject) -> None:
    width = data.draw(st.integers(2, 8), label="width")
    height = data.draw(st.integers(1, 5), label="height")
    depth = data.draw(st.sampled_from([1, 1, 1, 2]), label="depth")
    shape = f"{width}x{height}" + (f"x{depth}" if depth > 1 else "")
    terrain = data.draw(terrain_specs(width), label="terrain")
    rules = data.draw(st.sampled_from(RULE_SETS), label="rules")
    scheduler = data.draw(st.sampled_from(SCHEDULERS), label="scheduler")
    seed = data.draw(st.integers(0, 2**31), label="seed")
    batch = data.draw(st.integers(1, 3), label="batch")
    chunks = data.draw(st.lists(st.integers(0, 80), min_size=1, max_size=3), label="chunks")
    support = data.draw(st.sampled_from(["none", "ground"]), label="support")
    run_both(rules, shape, terrain, scheduler, seed, batch, chunks, support)


FLYER = Path(__file__).parent / "data" / "adversarial" / "flyer.rules"


@pytest.mark.parametrize("scheduler", SCHEDULERS)
def test_support_ground_refuses_like_reference(scheduler: str) -> None:
    """The flying 8-rule set (its south-west rules never fire) leaves the ground after a bump:
    under support "ground" the core refuses the same moves as the reference, and under "none"
    both count the same airborne rounds."""
    terrain = "bumps:x=8,h=2,w=1,gap=5,n=1"
    _, refs = run_both(
        str(FLYER), "4x3", terrain, scheduler, seed=2, batch=2, chunks=[150, 150], support="ground"
    )
    if scheduler == "round-robin":
        assert sum(r.refused for r in refs) > 0, "no refused move: the support rule went untested"
    assert all(r.airborne_rounds == 0 for r in refs)
    _, refs = run_both(str(FLYER), "4x3", terrain, scheduler, seed=2, batch=2, chunks=[300], support="none")
    if scheduler == "round-robin":
        assert all(r.airborne_rounds > 0 for r in refs), "the flyer stayed on the ground"


@pytest.mark.parametrize("scheduler", SCHEDULERS)
@pytest.mark.parametrize("rules", RULE_SETS)
def test_layers_match_reference(rules: str, scheduler: str) -> None:
    run_both(rules, "4x3x2", "bumps:x=6,h=1,w=1,gap=3,n=2", scheduler, seed=11, batch=2, chunks=[30, 30])


@pytest.mark.parametrize("rules", RULE_SETS)
def test_paper_robot_matches_reference(rules: str) -> None:
    """The paper's 10x5 robot for 300 rounds over bumps, two worlds."""
    run_both(rules, "10x5", "bumps:x=14,h=2,w=2,gap=5,n=3", "round-robin", seed=3, batch=2, chunks=[120, 180])


def test_long_walk_recentres_window() -> None:
    """300+ rounds of a fast 3x2 walker: the window re-centres many times, nothing changes."""
    sim, refs = run_both("five", "3x2", "flat", "round-robin", seed=5, batch=2, chunks=[150, 200])
    assert sim.world.x0.min() > 40, "the window never re-centred: the test would not test it"
    assert refs[0].summary().velocity > 0.18


def test_long_walk_over_terrain_recentres_window() -> None:
    sim, _ = run_both("eight", "5x3", "stairs:x=7,h=1,w=4,n=2", "round-robin", seed=2, batch=1, chunks=[350])
    assert sim.world.x0[0] > 20


def test_split_robot_grows_window_async() -> None:
    """Async splits the robot; the pieces drift apart until the window must grow."""
    sim = Simulator(load_rules("five"), shape="3x2", terrain="flat", batch=1, scheduler="async", seed=1)
    width = sim.world.cells.shape[-1]
    sim, refs = run_both("five", "3x2", "flat", "async", seed=1, batch=2, chunks=[100, 250])
    assert refs[0].summary().disconnected_round is not None
    assert sim.world.cells.shape[-1] > width, "the window never grew: the test would not test it"


def test_width_two_splits_and_grows_window() -> None:
    sim, refs = run_both("five", "2x3", "flat", "round-robin", seed=4, batch=2, chunks=[300])
    assert all(r.summary().disconnected_round is not None for r in refs)
    assert sim.world.cells.shape[-1] > 32


def test_sync_skips_moves_like_reference() -> None:
    """Synchronous rounds skip moves that became illegal; the counts must agree too."""
    sim, refs = run_both(
        "eight_rulesmd", "3x2", "pits:x=12,d=2,w=2", "sync", seed=0, batch=3, chunks=[60, 90]
    )
    assert sum(r.skipped for r in refs) > 0, "no skipped move: the skip path went untested"


def test_async_split_healed_within_the_round_is_reported() -> None:
    """Under async a split is seen after the move that makes it, even when a later move of the
    same round joins the pieces again (the round still ends in one piece)."""
    sim = Simulator(load_rules("five"), shape="3x2", terrain="flat", batch=200, scheduler="async", seed=0)
    sim.run(12)
    healed = [
        b
        for b, s in enumerate(sim.summaries())
        if s.disconnected_round is not None and s.connected_rounds == s.rounds
    ]
    assert healed, "no world split and healed within a round: the test would not test it"
    b = healed[0]
    ref = ReferenceSim(sim.rules, "3x2", "flat", "async", seed=0, world_index=b)
    ref.run(12)
    assert ref.summary() == sim.summary(b)
    assert sim.summary(b).splits >= 1
