"""The env's semantics and shaping as options: schedule ("round", "turns", "spaced"), shield and
reward shaping, computed once in the batched step and seen alike by every view."""

from __future__ import annotations

import numpy as np
import pytest

import ca_env
from ca_env.core import kernels as K
from ca_env.core.local import neighbourhoods, safe_move_masks
from ca_env.core.simulator import Simulator
from ca_env.envs.agents import PolicyAgent
from ca_env.envs.batched import LatticeBatch
from ca_env.envs.config import EnvConfig
from ca_env.policies import RulePolicy
from ca_env.rulelang import load_rules


def masked_random(masks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    scores = rng.random(masks.shape) * masks
    scores[:, 0] = np.maximum(scores[:, 0], 1e-12)
    return scores.argmax(axis=1)


@pytest.mark.parametrize(
    ("rules", "shape", "terrain"),
    [
        ("five", "10x5", "flat"),
        ("eight", "6x3", "step:x=8,h=2"),
        ("twentytwo", "4x3", "wall:x=6,h=4,w=1"),
        ("five", "4x3x2", "flat"),
    ],
)
def test_turns_schedule_is_the_compiled_round_robin(rules, shape, terrain):
    """schedule="turns" through the ParallelEnv reproduces the compiled kernel move by move."""
    rule_set = load_rules(rules)
    num_states = rule_set.num_states
    env = ca_env.make(
        "ca_env/Locomotion-v1",
        shape=shape,
        terrain=terrain,
        max_cycles=10_000,
        obs_range=2,
        num_states=num_states,
    )
    obs, _ = env.reset(seed=7)
    agent = PolicyAgent(RulePolicy(rule_set), env)
    sim = Simulator(rule_set, shape=shape, terrain=terrain, seed=7)
    lattice = env.unwrapped.lattice
    steps = 0
    while sim.rounds < 40:
        obs, *_ = env.step(agent(obs))
        steps += 1
        if lattice.next_turn[0] == 0:  # a round just ended: compare with the kernel's round
            sim.run(1)
            np.testing.assert_array_equal(lattice.world.pos, sim.world.pos)
            np.testing.assert_array_equal(lattice.world.state, sim.world.state)
    assert sim.rounds == 40
    assert steps > 40  # a round is several steps
    assert lattice.world.stats[0, K.S_MOVES] == sim.world.stats[0, K.S_MOVES] > 0


def test_turns_batches_are_far_apart_and_others_may_only_stay():
    cfg = EnvConfig(shape="10x5", schedule="turns", obs_range=2)
    lat = LatticeBatch(cfg, batch=3, seed=1)
    rng = np.random.default_rng(0)
    _, mask, legal = lat.observe()
    for _ in range(50):
        pos = lat.world.pos
        for b in range(3):
            act = np.flatnonzero(lat.active[b])
            assert len(act) == lat.active_count[b] >= 1
            p = pos[b, act, :2]
            d = np.abs(p[:, None, :] - p[None, :, :]).max(axis=2)
            assert (d[~np.eye(len(act), dtype=bool)] > lat.reach).all()
            assert (mask[b, ~lat.active[b], 1:] == 0).all()
        actions = masked_random(mask.reshape(-1, 9), rng).reshape(3, -1)
        _, mask, legal, *_ = lat.step(actions, legal)


def test_local_shield_masks_are_legal_and_locally_safe():
    cfg = EnvConfig(shape="6x3", terrain="bumps:x=8,h=1,w=2,gap=4,n=2", shield="local")
    plain = LatticeBatch(EnvConfig(shape="6x3", terrain="bumps:x=8,h=1,w=2,gap=4,n=2"), batch=4, seed=2)
    lat = LatticeBatch(cfg, batch=4, seed=2)
    rng = np.random.default_rng(1)
    _, mask, legal = lat.observe()
    split = 0
    for _ in range(150):
        w = lat.world
        b_idx = np.repeat(np.arange(4), w.modules)
        i_idx = np.tile(np.arange(w.modules), 4)
        plain.world = w  # the unshielded legal masks of the same state
        _, _, plain_legal = plain.observe()
        safe = safe_move_masks(neighbourhoods(w, b_idx, i_idx, 1)).reshape(4, -1)
        np.testing.assert_array_equal(legal, plain_legal & safe)
        np.testing.assert_array_equal(mask, ((legal[:, :, None] >> np.arange(9)) & 1).astype(np.int8))
        actions = masked_random(mask.reshape(-1, 9), rng).reshape(4, -1)
        _, mask, legal, _, _, components = lat.step(actions, legal)
        split += int((components > 1).sum())
    assert w.stats[:, K.S_MOVES].min() > 0


def test_spaced_schedule_moves_one_class_per_world():
    lat = LatticeBatch(EnvConfig(shape="6x3", schedule="spaced"), batch=4, seed=3)
    rng = np.random.default_rng(2)
    _, mask, legal = lat.observe()
    for _ in range(100):
        movers = mask[:, :, 1:].any(axis=2)
        pos = lat.world.pos[:, :, :2]
        for b in np.flatnonzero(movers.any(axis=1)):
            assert len({tuple(p) for p in pos[b][movers[b]] % 3}) == 1
        actions = masked_random(mask.reshape(-1, 9), rng).reshape(4, -1)
        _, mask, legal, *_ = lat.step(actions, legal)


def test_local_reward_is_zero_sum_shaping_of_the_team_reward():
    team = LatticeBatch(EnvConfig(shape="6x3", progress_weight=10.0), batch=4, seed=4)
    local = LatticeBatch(EnvConfig(shape="6x3", progress_weight=10.0, reward="local"), batch=4, seed=4)
    rng = np.random.default_rng(3)
    _, mask, legal = team.observe()
    for _ in range(60):
        actions = masked_random(mask.reshape(-1, 9), rng).reshape(4, -1)
        x_before = local.world.pos[:, :, 0].copy()
        _, mask2, legal2, r_team, _, comps = team.step(actions, legal)
        _, _, _, r_local, _, _ = local.step(actions, legal)
        mask, legal = mask2, legal2
        step = local.world.pos[:, :, 0] - x_before
        np.testing.assert_allclose(r_local - r_team, 10.0 * (step - step.mean(axis=1, keepdims=True)))
        np.testing.assert_allclose(r_local.sum(axis=1), r_team.sum(axis=1))  # zero-sum over the team


def test_mover_split_penalty_charges_the_modules_that_tried_to_move():
    kw = {"shape": "6x3", "progress_weight": 1.0, "reward": "local"}
    free = LatticeBatch(EnvConfig(**kw), batch=8, seed=6)
    charged = LatticeBatch(EnvConfig(**kw, mover_split_penalty=5.0), batch=8, seed=6)
    rng = np.random.default_rng(5)
    _, mask, legal = free.observe()
    charges = 0
    for _ in range(30):
        actions = masked_random(mask.reshape(-1, 9), rng).reshape(8, -1)
        tried = (((legal >> actions) & 1) == 1) & (actions != 0)
        _, mask2, legal2, r_free, _, comps = free.step(actions, legal)
        _, _, _, r_charged, _, _ = charged.step(actions, legal)
        split = comps > 1
        np.testing.assert_allclose(r_free - r_charged, 5.0 * (tried & split[:, None]))
        charges += int((tried & split[:, None]).sum())
        mask, legal = mask2, legal2
    assert charges > 0  # random play on 6x3 splits within 30 rounds


def test_width_penalty_charges_growth():
    cfg = EnvConfig(shape="6x3", progress_weight=2.0, split_penalty=0.0, width_penalty=1.0)
    base = LatticeBatch(EnvConfig(shape="6x3", progress_weight=2.0, split_penalty=0.0), batch=8, seed=5)
    lat = LatticeBatch(cfg, batch=8, seed=5)
    rng = np.random.default_rng(4)
    _, mask, legal = base.observe()
    for _ in range(40):
        actions = masked_random(mask.reshape(-1, 9), rng).reshape(8, -1)
        xb = lat.world.pos[:, :, 0].copy()
        _, mask2, legal2, r0, _, _ = base.step(actions, legal)
        _, _, _, r1, _, _ = lat.step(actions, legal)
        mask, legal = mask2, legal2
        xa = lat.world.pos[:, :, 0]
        growth = (xa.max(1) - xa.min(1)) - (xb.max(1) - xb.min(1))
        np.testing.assert_allclose(r0 - r1, 2.0 * growth[:, None] * np.ones_like(r0))


@pytest.mark.parametrize("view", ["parallel", "aec", "vec"])
def test_every_view_takes_the_options(view):
    kwargs = {"shape": "4x3", "shield": "local", "reward": "local", "mover_split_penalty": 1.0}
    if view == "parallel":
        env = ca_env.make("ca_env/Locomotion-v1", **kwargs)
        env.reset(seed=0)
        assert env.unwrapped.config.schedule == "turns" and env.unwrapped.config.shield == "local"
    elif view == "aec":
        env = ca_env.make_aec("ca_env/Locomotion-v0", **kwargs)
        env.reset(seed=0)
        agent = env.agent_selection
        mask = env.observe(agent)["action_mask"]
        i = env.unwrapped._index[agent] if hasattr(env.unwrapped, "_index") else 0
        w = env.unwrapped.lattice.world
        safe = int(safe_move_masks(neighbourhoods(w, np.zeros(1, np.int64), np.array([i]), 1))[0])
        assert not (mask.astype(bool) & ~((safe >> np.arange(9)) & 1).astype(bool)).any()
    else:
        env = ca_env.make_vec("ca_env/Locomotion-v0", num_worlds=2, **kwargs)
        env.reset()
        assert env.action_masks().shape == (24, 9)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"schedule": "async"}, "schedule must be one of round, turns, spaced"),
        ({"shield": "global"}, "shield must be one of none, local"),
        ({"reward": "own"}, "reward must be one of team, local"),
        ({"width_penalty": float("nan")}, "width_penalty must be a finite number"),
    ],
)
def test_bad_options_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ca_env.make("ca_env/Locomotion-v0", **kwargs)


def test_aec_refuses_the_spaced_schedule():
    with pytest.raises(ValueError, match="spaced"):
        ca_env.make_aec("ca_env/Locomotion-v0", schedule="spaced")
