"""The exact-semantics executor against the compiled rule kernel, move by move."""

from __future__ import annotations

import numpy as np
import pytest

from ca_env.core import kernels as K
from ca_env.core.geometry import DIRECTIONS
from ca_env.core.local import neighbourhoods
from ca_env.core.simulator import Simulator
from ca_env.policies import Decision, Policy, RandomLegalPolicy, RulePolicy, StayPolicy
from ca_env.policies.runner import PolicyRunner
from ca_env.rulelang import load_rules

CASES = [
    ("five", "flat", "10x5"),
    ("five", "flat", "3x2x3"),
    ("eight", "bumps:x=12,h=2,w=2,gap=4,n=3", "6x3"),
    ("eight", "step:x=8,h=3", "5x3"),
    ("eight", "pits:x=8,d=2,w=2,gap=5,n=2", "6x4x2"),
]


@pytest.mark.parametrize("scheduler", ["round-robin", "async", "sync"])
@pytest.mark.parametrize(("rules", "terrain", "shape"), CASES)
def test_rule_policy_reproduces_the_kernel_move_by_move(rules, terrain, shape, scheduler):
    kwargs = dict(shape=shape, terrain=terrain, batch=3, seed=11, scheduler=scheduler, log_capacity=20_000)
    sim = Simulator(load_rules(rules), **kwargs)
    run = PolicyRunner(RulePolicy(rules), **kwargs)
    sim.run(150)
    run.run(150)
    for b in range(3):
        fast = _rule_log_as_directions_b(sim, b)
        slow = run.logged_moves(b)
        if scheduler != "sync":
            # the executor writes a pass's moves as it executes them; schedule order is (round, turn)
            slow = slow[np.lexsort((slow[:, 1], slow[:, 0]))]
        np.testing.assert_array_equal(fast, slow)
    np.testing.assert_array_equal(sim.world.pos, run.world.pos)
    np.testing.assert_array_equal(sim.world.state, run.world.state)
    np.testing.assert_array_equal(sim.world.stats, run.world.stats)
    np.testing.assert_array_equal(sim.rule_counts, run.rule_counts)


def _rule_log_as_directions_b(sim: Simulator, b: int) -> np.ndarray:
    log = sim.logged_moves(b).copy()
    if sim.scheduler != "sync":  # the sync kernel logs directions already
        log[:, 3] = sim.rules.moves[log[:, 3]]
    return log


def test_a_round_costs_a_few_batched_calls_not_one_per_module():
    run = PolicyRunner(RulePolicy("five"), shape="20x10", batch=4, seed=0)
    run.run(50)
    calls_per_round = run.policy_calls / 50
    assert calls_per_round < 12, calls_per_round  # 200 modules a world, 800 turns a round


def test_neighbourhoods_are_centred_and_north_up():
    run = PolicyRunner(StayPolicy(), shape="3x2", seed=0)
    w = run.world
    cats = neighbourhoods(w, np.array([0]), np.array([0]), 2)[0]  # module 0 at (0, 0)
    assert cats[2, 2] == 2  # itself
    assert cats[2, 3] == 2 and cats[3, 2] == 2  # east and north neighbours are modules
    assert cats[1, 2] == 1  # floor below
    assert cats[2, 1] == 0  # free to the west


def test_stay_policy_deadlocks_in_round_one_and_stays_connected():
    run = PolicyRunner(StayPolicy(), shape="4x3", seed=0)
    run.run(5)
    s = run.summary()
    assert s.deadlock_round == 1 and s.moves == 0 and s.disconnected_round is None


def test_random_policy_keeps_the_invariants():
    run = PolicyRunner(RandomLegalPolicy(), shape="5x3", batch=4, seed=3, log_capacity=10_000)
    for _ in range(40):
        run.run(5)
        run.world.check_invariants()
    assert run.summary().moves > 0
    assert int(run.world.stats[:, K.S_SKIPPED].sum()) == 0  # decisions are always fresh


class _IllegalPolicy(Policy):
    name = "always-north"

    def act(self, neighbourhoods, legal, rng):
        m = len(legal)
        return Decision(np.full(m, 1, dtype=np.int64), np.full(m, -1, dtype=np.int64))


def test_illegal_choices_are_skipped_and_counted():
    run = PolicyRunner(_IllegalPolicy(), shape="3x2", seed=0)
    run.run(3)
    run.world.check_invariants()
    assert run.summary().skipped_moves > 0


class _OutOfRange(Policy):
    name = "broken"

    def act(self, neighbourhoods, legal, rng):
        return Decision(np.full(len(legal), len(DIRECTIONS)), np.full(len(legal), -1))


def test_out_of_range_move_is_a_clear_error():
    run = PolicyRunner(_OutOfRange(), shape="3x2", seed=0)
    with pytest.raises(ValueError, match="chose move 9 for module"):
        run.run(1)


class _PureRules(RulePolicy):
    """A rule set marked pure: the runner plays its rounds on remembered decisions."""

    pure = True


@pytest.mark.parametrize("scheduler", ["round-robin", "async", "sync"])
@pytest.mark.parametrize(("rules", "terrain", "shape"), [*CASES, ("twentytwo", "flat", "10x5")])  # states
def test_remembered_decisions_reproduce_the_kernel_move_by_move(rules, terrain, shape, scheduler):
    kwargs = dict(shape=shape, terrain=terrain, batch=3, seed=11, scheduler=scheduler, log_capacity=20_000)
    sim = Simulator(load_rules(rules), **kwargs)
    run = PolicyRunner(_PureRules(rules), **kwargs)
    sim.run(150)
    run.run(150)
    for b in range(3):  # one turn at a time: the log is in schedule order as it stands
        np.testing.assert_array_equal(_rule_log_as_directions_b(sim, b), run.logged_moves(b))
    np.testing.assert_array_equal(sim.world.pos, run.world.pos)
    np.testing.assert_array_equal(sim.world.state, run.world.state)
    np.testing.assert_array_equal(sim.world.stats, run.world.stats)
    np.testing.assert_array_equal(sim.rule_counts, run.rule_counts)


class _Recording(RulePolicy):
    """Pure rules that note every window they are asked about."""

    pure = True

    def __init__(self, rules):
        super().__init__(rules)
        self.asked: list[bytes] = []

    def act(self, neighbourhoods, legal, rng):
        for w, m in zip(neighbourhoods, legal, strict=True):
            self.asked.append(w.tobytes() + int(m).to_bytes(2, "little"))
        return super().act(neighbourhoods, legal, rng)


@pytest.mark.parametrize("scheduler", ["round-robin", "async"])
def test_a_pure_policy_is_asked_about_each_window_once(scheduler):
    policy = _Recording("eight")
    run = PolicyRunner(
        policy, shape="6x3", terrain="bumps:x=12,h=2,w=2,gap=4,n=3", batch=3, seed=2, scheduler=scheduler
    )
    run.run(100)
    assert len(policy.asked) == len(set(policy.asked)) == len(run._memo) > 0


class _PureOutOfRange(_OutOfRange):
    pure = True


def test_out_of_range_move_of_a_remembered_policy_is_a_clear_error():
    run = PolicyRunner(_PureOutOfRange(), shape="3x2", seed=0)
    with pytest.raises(ValueError, match="chose move 9 for module"):
        run.run(1)
    assert len(run._memo) == 0  # nothing unchecked is remembered
