"""The one evaluation protocol: tasks built from the env ids they name, the same semantics as the
env's paper schedule, and the shipped checkpoints scoring exactly as they did before the redesign."""

from __future__ import annotations

from pathlib import Path

import pytest

import ca_env
from ca_env.bench.protocol import evaluate, resolve_policy, task_config
from ca_env.bench.suite import get_suite, make_task
from ca_env.envs.agents import PolicyAgent
from ca_env.policies import RulePolicy

REPO = Path(__file__).resolve().parents[1]


def test_tasks_are_built_from_their_env_ids():
    suite = get_suite("v0")
    for task in suite.tasks:
        config = task_config(task)
        assert config.shape == task.shape and config.schedule == "turns"
    spec = ca_env.registry["ca_env/Obstacles-v0"]
    bare = make_task("bare", "ca_env/Obstacles-v0", "6x3", spec.kwargs["terrain"], 10, None, "")
    assert task_config(bare).terrain == spec.kwargs["terrain"]
    with pytest.raises(ValueError, match="unknown env id"):
        task_config(make_task("nowhere", "ca_env/Nowhere-v0", "6x3", "flat", 10, None, ""))
    with pytest.raises(ValueError, match="shape"):
        task_config(make_task("bad", "ca_env/Locomotion-v0", "0x3", "flat", 10, None, ""))


def test_protocol_is_the_env_under_the_paper_schedule():
    """A rule set scored by the protocol moves exactly as it does in the -v1 ParallelEnv."""
    task = get_suite("v0").task("flat-3x2")
    cell = evaluate(RulePolicy("five"), task, seed=0).metrics
    env = ca_env.make("ca_env/Locomotion-v1", shape="3x2", max_cycles=100_000)
    obs, _ = env.reset(seed=0)
    agent = PolicyAgent(RulePolicy("five"), env)
    lattice = env.unwrapped.lattice
    while lattice.rounds()[0] < task.rounds:
        obs, *_ = env.step(agent(obs))
    info = lattice.metrics(0)
    assert info["moves"] == cell.moves == 1662
    assert info["velocity"] == pytest.approx(cell.velocity)


# rows of `ca-env bench run --suite v0` at ba5b90d (before the redesign), identical to the
# committed leaderboard/results.sqlite: (checkpoint, task, seed) -> (velocity, moves, deadlock_round)
SHIPPED_ROWS = {
    ("mppo-sync-shield-r1.zip", "flat-3x2", 2): (0.108833333333333, 660, None),
    ("mppo-spaced-shield-r1.zip", "flat-6x3", 0): (0.00794444444444444, 215, 32),
    ("mppo-spaced-shield-r1.zip", "flat-10x5", 1): (0.00884, 773, 58),
    ("mppo-sync-shield-r1.zip", "flat-10x5", 2): (0.01658, 845, None),
}


@pytest.mark.parametrize(("name", "task", "seed"), sorted(SHIPPED_ROWS))
def test_shipped_checkpoints_score_as_before(name, task, seed):
    pytest.importorskip("sb3_contrib")
    policy = resolve_policy(str(REPO / "baselines" / "learned" / name))
    cell = evaluate(policy, get_suite("v0").task(task), seed).metrics
    velocity, moves, deadlock = SHIPPED_ROWS[(name, task, seed)]
    assert (cell.moves, cell.deadlock_round, cell.splits) == (moves, deadlock, 0)
    assert cell.velocity == pytest.approx(velocity, abs=1e-12)
