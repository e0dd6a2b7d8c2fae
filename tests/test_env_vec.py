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


def test_env_method_masks_stack_to_the_mask_array():
    """sb3-contrib's ``np.stack(env.env_method("action_masks"))`` gives the (num_envs, 9S) array,
    a fresh plain one; item i of the sequence is slot i's mask; other stacks take numpy's path."""
    from ca_env.envs.vec import MaskRow

    venv = ca_env.make_vec("ca_env/Locomotion-v0", shape="4x3", num_worlds=3, num_states=2, seed=1)
    venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(4):
        rows = venv.env_method("action_masks")
        masks = np.stack(rows)
        assert type(masks) is np.ndarray and masks.dtype == np.bool_ and masks.shape == (36, 18)
        np.testing.assert_array_equal(masks, venv.action_masks())
        assert len(rows) == venv.num_envs and all(isinstance(r, MaskRow) for r in rows)
        for i in (0, 7, 35):
            np.testing.assert_array_equal(rows[i], masks[i])
        slow = np.stack(list(rows))  # not the env's tuple: numpy's own stack, same numbers
        np.testing.assert_array_equal(slow, masks)
        np.testing.assert_array_equal(np.stack(rows, axis=1), masks.T)
        masks[:] = False  # a copy: the env's masks are untouched
        assert venv.action_masks()[:, 0].all()
        del rows
        venv.step(masked_random(venv.action_masks(), rng))
    np.testing.assert_array_equal(
        venv.env_method("action_masks", indices=[2, 5]), venv.action_masks()[[2, 5]]
    )


def test_mask_rows_ownership():
    """A held tuple of rows keeps the masks it was given; an unheld one is reused in place;
    observations, rewards and dones are fresh arrays every step."""
    venv = ca_env.make_vec("ca_env/Locomotion-v0", shape="6x3", num_worlds=4, seed=0)
    obs = venv.reset()
    rng = np.random.default_rng(0)
    table = id(venv.env_method("action_masks"))
    venv.step(masked_random(venv.action_masks(), rng))
    assert id(venv.env_method("action_masks")) == table  # nobody held it: written in place
    changed = False
    for _ in range(10):
        held = venv.env_method("action_masks")
        before = np.stack(held)
        kept = before.copy()
        obs_kept = obs.copy()
        obs, rew, done, _ = venv.step(masked_random(before, rng))
        np.testing.assert_array_equal(np.stack(held), kept)  # still the masks it was given
        np.testing.assert_array_equal(held[3], kept[3])
        changed |= not np.array_equal(np.stack(venv.env_method("action_masks")), kept)
        assert held is not venv.env_method("action_masks")
        obs_prev = obs
        obs, _, _, _ = venv.step(masked_random(venv.action_masks(), rng))
        assert obs_prev is not obs and not np.shares_memory(obs_prev, obs)
        del obs_kept
    assert changed  # the masks did move on, so the checks above could fail


def test_mask_rows_pickle_as_views():
    venv = ca_env.make_vec("ca_env/Locomotion-v0", shape="4x3", num_worlds=2, seed=0)
    venv.reset()
    clone = pickle.loads(pickle.dumps(venv))
    rows = clone.env_method("action_masks")
    np.testing.assert_array_equal(np.stack(rows), venv.action_masks())
    assert all(np.shares_memory(r, rows[0].base if rows[0].base is not None else rows[0]) for r in rows[:3])
    del rows
    actions = np.zeros(venv.num_envs, dtype=np.int64)
    venv.step(actions), clone.step(actions)
    np.testing.assert_array_equal(np.stack(clone.env_method("action_masks")), venv.action_masks())


def test_maskable_ppo_collects_the_env_masks():
    """MaskablePPO end to end on the tuple of rows: its rollout buffer holds exactly the masks
    the env gave, and it acts only on legal actions."""
    pytest.importorskip("sb3_contrib")
    from sb3_contrib import MaskablePPO

    venv = ca_env.make_vec("ca_env/Locomotion-v0", shape="4x3", num_worlds=4, num_states=2, max_cycles=20)
    seen = []
    original = venv.env_method

    def spy(name, *args, **kwargs):
        out = original(name, *args, **kwargs)
        if name == "action_masks":
            seen.append(np.stack(out))
        return out

    venv.env_method = spy  # type: ignore[method-assign]
    model = MaskablePPO("MlpPolicy", venv, n_steps=16, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=16 * venv.num_envs * 2)
    assert model.num_timesteps >= 16 * venv.num_envs * 2
    buffer = model.rollout_buffer  # after training: flattened slot-major (swap_and_flatten)
    last = np.stack(seen[-16:])  # the masks of the last rollout, (step, slot, action)
    np.testing.assert_array_equal(buffer.action_masks.reshape(venv.num_envs, 16, -1).swapaxes(0, 1), last)
    taken = buffer.actions.reshape(venv.num_envs, 16).T.astype(np.int64)
    assert np.take_along_axis(last, taken[:, :, None], axis=2).all()
