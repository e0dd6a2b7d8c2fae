"""The batched SB3 VecEnv: agreement with the ParallelEnv, episode ends, masks, bad input, training."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import ca_env
from ca_env.envs.parallel import InvalidActionError


def masked_random(masks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    scores = rng.random(masks.shape) * masks
    scores[:, 0] += 1e-9
    return scores.argmax(axis=1)


def test_vec_agrees_with_parallel_env():
    """World 0 of the VecEnv and the ParallelEnv, same seed and actions: same obs, rewards, ends."""
    rounds = 25
    venv = ca_env.make_vec("ca_env/Obstacles-v0", num_worlds=3, seed=4, max_cycles=rounds)
    env = ca_env.make("ca_env/Obstacles-v0", max_cycles=rounds)
    n = venv.modules
    vobs = venv.reset()
    pobs, _ = env.reset(seed=4)
    rng = np.random.default_rng(0)
    for k in range(rounds):
        p_flat = np.stack([pobs[a]["observation"].ravel() for a in env.possible_agents])
        np.testing.assert_array_equal(vobs[:n], p_flat)
        masks = np.stack(venv.env_method("action_masks"))
        p_masks = np.stack([pobs[a]["action_mask"] for a in env.possible_agents])
        np.testing.assert_array_equal(masks[:n], p_masks.astype(bool))
        actions = masked_random(masks, rng)
        vobs, vrew, vdone, vinfo = venv.step(actions)
        pobs, prew, pterm, ptrunc, pinfo = env.step(
            dict(zip(env.possible_agents, actions[:n].tolist(), strict=True))
        )
        np.testing.assert_allclose(vrew[:n], [prew[a] for a in env.possible_agents])
        assert vdone[:n].tolist() == [pterm[a] or ptrunc[a] for a in env.possible_agents]
        assert vdone.all() == (k == rounds - 1)
    # at the end: the terminal observation is the ParallelEnv's last one, then auto-reset
    p_flat = np.stack([pobs[a]["observation"].ravel() for a in env.possible_agents])
    terminal = np.stack([vinfo[i]["terminal_observation"] for i in range(n)])
    np.testing.assert_array_equal(terminal, p_flat)
    assert all(info["TimeLimit.truncated"] for info in vinfo)
    assert vinfo[0]["metrics"]["round"] == rounds
    assert (venv.lattice.rounds() == 0).all()
    fresh = ca_env.make_vec("ca_env/Obstacles-v0", num_worlds=3, seed=4).reset()
    np.testing.assert_array_equal(vobs, fresh)  # every world is back at the start block


def test_split_termination_per_world():
    venv = ca_env.make_vec(
        "ca_env/Locomotion-v0", shape="3x2", num_worlds=8, seed=0, terminate_on_split=True, max_cycles=1000
    )
    venv.reset()
    rng = np.random.default_rng(0)
    ended = np.zeros(8, dtype=bool)
    for _ in range(300):
        _, rew, done, infos = venv.step(masked_random(venv.action_masks(), rng))
        world_done = done.reshape(8, 6)
        assert (world_done == world_done[:, :1]).all()  # a world's modules end together
        for b in np.flatnonzero(world_done[:, 0]):
            info = infos[b * 6]
            assert info["TimeLimit.truncated"] is False and info["metrics"]["components"] > 1
            assert venv.lattice.rounds()[b] == 0  # reset on its own
        ended |= world_done[:, 0]
        if ended.all():
            break
    assert ended.sum() >= 2 and not done.all()


def test_seed_reproducible_and_distinct():
    def run(seed):
        venv = ca_env.make_vec("ca_env/Locomotion-v0", num_worlds=4, seed=123)
        venv.seed(seed)
        obs = venv.reset()
        rng = np.random.default_rng(9)
        total = 0.0
        for _ in range(40):
            obs, rew, _, _ = venv.step(masked_random(venv.action_masks(), rng))
            total += rew.sum()
        return obs, venv.lattice.world.pos.copy(), total

    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] == b[2]
    assert not np.array_equal(a[1], c[1])
    assert not np.array_equal(a[1][0], a[1][1])  # worlds of one batch get different streams


def test_bad_action_arrays():
    venv = ca_env.make_vec("ca_env/Locomotion-v0", shape="3x2", num_worlds=2)
    venv.reset()
    with pytest.raises(InvalidActionError, match=r"shape \(12,\) = 2 worlds x 6 modules, got \(11,\)"):
        venv.step(np.zeros(11, dtype=np.int64))
    bad = np.zeros(12, dtype=np.int64)
    bad[7] = 9
    with pytest.raises(
        InvalidActionError, match=r"action 9 for slot 7 \(world 1, module_1\) is outside Discrete\(9\)"
    ):
        venv.step(bad)
    with pytest.raises(InvalidActionError, match=r"action 0.5 for slot 0"):
        venv.step(np.full(12, 0.5))
    venv.step(np.zeros((12, 1), dtype=np.int64))  # SB3's (n, 1) layout is accepted


def test_pickle_close_and_attrs():
    venv = ca_env.make_vec("ca_env/Locomotion-v0", shape="4x3", num_worlds=2, render_mode="rgb_array")
    venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(5):
        venv.step(masked_random(venv.action_masks(), rng))
    clone = pickle.loads(pickle.dumps(venv))
    actions = masked_random(venv.action_masks(), rng)
    a, b = venv.step(actions), clone.step(actions)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert venv.has_attr("action_masks") and venv.env_is_wrapped(object) == [False] * 24
    assert len(venv.env_method("action_masks", indices=[0, 3])) == 2
    assert venv.render().ndim == 3
    venv.close()
    clone.close()


def test_sb3_ppo_and_maskable_ppo_train():
    """Smoke: both algorithms run a few thousand steps through VecMonitor, seeded."""
    pytest.importorskip("sb3_contrib")
    from sb3_contrib import MaskablePPO
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    for algo in (PPO, MaskablePPO):
        venv = VecMonitor(ca_env.make_vec("ca_env/Locomotion-v0", shape="3x2", num_worlds=8, max_cycles=16))
        model = algo(
            "MlpPolicy", venv, n_steps=32, batch_size=256, n_epochs=1, seed=0, device="cpu", verbose=0
        )
        model.learn(total_timesteps=3000)
        assert model.num_timesteps >= 3000
        assert len(model.ep_info_buffer) > 0  # episodes ended through truncation and were counted
    obs = venv.reset()
    actions, _ = model.predict(obs, action_masks=np.stack(venv.env_method("action_masks")))
    masks = np.stack(venv.env_method("action_masks"))
    assert masks[np.arange(len(actions)), actions].all()  # MaskablePPO only picks legal actions


def test_serial_threaded_and_core_kernel_agree():
    """The fused env step == step.execute_actions (the core's RL step), serial or threaded."""
    from ca_env.core import kernels as K
    from ca_env.core.step import execute_actions
    from ca_env.envs.batched import EnvConfig, LatticeBatch

    cfg = EnvConfig(shape="6x4", terrain="step:x=10,h=2")
    serial = LatticeBatch(cfg, batch=5, seed=3, parallel=False)
    threaded = LatticeBatch(cfg, batch=5, seed=3, parallel=True)
    core = LatticeBatch(cfg, batch=5, seed=3)
    rng = np.random.default_rng(0)
    _, mask, legal = serial.observe()
    for _ in range(60):
        actions = masked_random(mask.reshape(-1, 9), rng).reshape(5, 24)
        out_s = serial.step(actions, legal)
        out_t = threaded.step(actions, legal)
        w = core.world
        moves = np.where((legal >> actions) & 1, actions, 0)
        execute_actions(
            w.cells, w.pos, w.state, w.x0, w.y0, w.rng, w.stats, np.zeros((5, 0, 4), np.int64), moves,
            np.full(moves.shape, -1, np.int64), w.tmap, w.terrain.x_min, w.terrain.y_min, w.radius_x, w.radius_y, True,
        )  # fmt: skip
        w.handle_growth()
        for a, b in zip(out_s, out_t, strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(serial.world.pos, w.pos)
        np.testing.assert_array_equal(serial.world.stats, w.stats)
        _, mask, legal = out_s[:3]
    assert serial.world.stats[:, K.S_MOVES].min() > 0
