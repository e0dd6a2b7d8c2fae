"""The fast paths of issue 14 give the same answers as the paths they replace."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from reference_sim import available_rule_sets

from ca_env.bench.protocol import evaluate, evaluate_seeds
from ca_env.bench.suite import SUITES
from ca_env.core import kernels as K
from ca_env.core.rng import seed_states
from ca_env.core.world import WorldBatch
from ca_env.policies import RulePolicy
from ca_env.rulelang import load_rules

CHECKPOINT = Path(__file__).resolve().parents[1] / "baselines/learned/mppo-spaced-shield-r1.zip"


@pytest.mark.parametrize("name", available_rule_sets())
def test_match_plan_agrees_with_match_rule(name: str) -> None:
    tables = load_rules(name).tables
    plan = tables.plan
    if not plan.usable:
        pytest.skip("more rules than a plan holds")
    rx, ry = tables.radius_x, tables.radius_y
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 2 + tables.num_states, size=(2000, 1, 2 * ry + 3, 2 * rx + 3)).astype(np.uint8)
    cells[:, 0, ry + 1, rx + 1] = 2 + rng.integers(0, tables.num_states, size=2000)
    hits = 0
    for b in range(len(cells)):
        want = K.match_rule(cells, b, 0, rx + 1, ry + 1, tables.forbid, rx, ry)
        got = K.match_plan(cells, b, 0, rx + 1, ry + 1, plan.offsets, plan.kill, np.uint64(plan.all_rules))
        assert got == want
        hits += want >= 0
    assert hits > 20, "too few matches to tell anything"


def test_ring_table_agrees_with_legal_mask() -> None:
    rng = np.random.default_rng(1)
    cells = rng.choice(np.array([0, 1, 2, 3], dtype=np.uint8), size=(3000, 1, 3, 3), p=[0.4, 0.1, 0.4, 0.1])
    cells[:, 0, 1, 1] = 2
    for b in range(len(cells)):
        assert K.ring_legal_mask(cells, b, 0, 1, 1) == K.legal_mask(cells, b, 0, 1, 1)


def test_per_world_seeds_give_single_world_streams() -> None:
    w = WorldBatch.create("4x3", seeds=[5, 0, 9])
    assert w.batch == 3
    for b, s in enumerate([5, 0, 9]):
        assert np.array_equal(w.rng[b], seed_states(s, 1)[0])
    assert np.array_equal(WorldBatch.create("4x3", batch=2, seed=3).rng, seed_states(3, 2))


class _SlowRules(RulePolicy):
    """A rule set through the executor (act overridden, so no fast path), marked pure."""

    pure = True

    def act(self, neighbourhoods, legal, rng):  # noqa: ANN001, ANN201
        return super().act(neighbourhoods, legal, rng)


@pytest.mark.parametrize("task_name", ["flat-6x3", "bumps-h1"])
def test_evaluate_seeds_gives_the_one_seed_rows(task_name: str) -> None:
    task = SUITES["v0"].task(task_name)
    policy = _SlowRules("eight")
    batched = evaluate_seeds(policy, task, task.seeds)
    single = [evaluate(policy, task, s) for s in task.seeds]
    assert [e.metrics for e in batched] == [e.metrics for e in single]
    assert all(e.evaluator == "policy-runner" for e in batched)


def test_evaluate_seeds_of_the_shipped_checkpoint() -> None:
    pytest.importorskip("sb3_contrib")
    from ca_env.policies import make_policy

    task = SUITES["v0"].task("flat-10x5")
    net = make_policy(str(CHECKPOINT))
    batched = evaluate_seeds(net, task, task.seeds)
    rules = [evaluate(make_policy(str(CHECKPOINT.with_suffix(".rules"))), task, s) for s in task.seeds]
    assert [e.metrics for e in batched] == [e.metrics for e in rules]


@pytest.mark.parametrize(("radius", "num_states"), [(1, 1), (2, 1), (2, 3), (3, 4)])
def test_world_observation_agrees_with_module_observation(radius: int, num_states: int) -> None:
    """The flat-index observe of a whole world (the RL step's) gives what the per-module
    observe gives (the AEC view's), on robots moved by random legal actions."""
    from ca_env.core.observe import observe_all_serial, observe_module
    from ca_env.envs.batched import LatticeBatch
    from ca_env.envs.config import EnvConfig

    lat = LatticeBatch(EnvConfig(shape="6x4", obs_range=radius, num_states=num_states), batch=3, seed=2)
    rng = np.random.default_rng(0)
    obs, mask, legal = lat.observe()
    for _ in range(40):
        scores = rng.random(mask.shape) * mask
        scores[..., 0] += 1e-9
        obs, mask, legal, *_ = lat.step(scores.argmax(axis=2), legal)
    w, cfg = lat.world, lat.config
    one_obs = np.empty(cfg.obs_shape, dtype=np.int8)
    one_mask = np.empty(cfg.num_actions, dtype=np.int8)
    for b in range(w.batch):
        for i in range(w.modules):
            bits = observe_module(
                w.cells, w.pos, w.x0, w.y0, b, i, radius, lat.nbits, num_states, one_obs, one_mask
            )
            np.testing.assert_array_equal(one_obs, obs[b, i])
            np.testing.assert_array_equal(one_mask, mask[b, i])
            assert bits == legal[b, i]
    again = np.empty_like(obs), np.empty_like(mask), np.empty_like(legal)
    observe_all_serial(w.cells, w.pos, w.x0, w.y0, radius, lat.nbits, num_states, *again)
    for fresh, stepped in zip(again, (obs, mask, legal), strict=True):
        np.testing.assert_array_equal(fresh, stepped)
