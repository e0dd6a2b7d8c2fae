"""The PettingZoo env views: conformance, determinism, equivalence with the simulator, bad input."""

from __future__ import annotations

import pickle
import subprocess
import sys
import types

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, render_test
from pettingzoo.utils.conversions import parallel_to_aec

import ca_env
from ca_env.core import kernels as K
from ca_env.core.local import neighbourhoods
from ca_env.core.observe import categories_from_observation, legal_bits_from_mask, one_hot
from ca_env.core.simulator import Simulator
from ca_env.envs.agents import PolicyAgent
from ca_env.envs.parallel import InvalidActionError
from ca_env.envs.rendering import record_gif
from ca_env.policies import RulePolicy
from ca_env.policies.runner import PolicyRunner
from ca_env.rulelang import load_rules

IDS = sorted(ca_env.registry)


def random_masked_actions(obs: dict, rng: np.random.Generator) -> dict:
    """A uniformly random legal action per agent (the benchmark's policy)."""
    out = {}
    for agent, o in obs.items():
        legal = np.flatnonzero(o["action_mask"])
        out[agent] = int(rng.choice(legal))
    return out


def rollout(env, seed: int, rounds: int, action_seed: int = 0):
    """(observations, rewards) of every round of a random-legal-action rollout."""
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    frames = [np.stack([o["observation"] for o in obs.values()])]
    rewards = []
    for _ in range(rounds):
        obs, rew, term, trunc, _ = env.step(random_masked_actions(obs, rng))
        frames.append(np.stack([o["observation"] for o in obs.values()]))
        rewards.append(next(iter(rew.values())))
        if not env.agents:
            break
    return np.stack(frames), np.array(rewards), env.lattice.world.pos.copy()


def test_registered_ids():
    assert {"ca_env/Locomotion-v0", "ca_env/Obstacles-v0", "ca_env/Layers-v0"} <= set(IDS)
    assert "step" in ca_env.make("ca_env/Obstacles-v0").config.terrain
    assert ca_env.make("ca_env/Layers-v0").lattice.world.shape.depth == 2
    with pytest.raises(ValueError, match="unknown env id 'ca_env/Nope-v0'"):
        ca_env.make("ca_env/Nope-v0")
    with pytest.raises(ValueError, match="ca_env/Name-vN"):
        ca_env.register("Bad")


@pytest.mark.parametrize("env_id", IDS)
def test_parallel_api(env_id):
    env = ca_env.make(env_id)
    parallel_api_test(env, num_cycles=60)
    assert env.max_cycles == 60  # the API test sets exactly this attribute


@pytest.mark.parametrize("env_id", IDS)
def test_pettingzoo_registry(env_id):
    env = pettingzoo.make("parallel", env_id, shape="3x2")
    assert isinstance(env, pettingzoo.ParallelEnv) and env.max_cycles == 500
    assert pettingzoo.make("parallel", env_id, max_cycles=7).max_cycles == 7
    aec = pettingzoo.make("aec", env_id, shape="3x2", max_cycles=3)
    assert isinstance(aec, pettingzoo.AECEnv)


@pytest.mark.parametrize("env_id", IDS)
def test_render_test(env_id):
    render_test(lambda render_mode: parallel_to_aec(ca_env.make(env_id, render_mode=render_mode)))


@pytest.mark.parametrize("env_id", IDS)
def test_max_cycles(env_id):
    mod = types.SimpleNamespace(
        parallel_env=lambda **kw: ca_env.make(env_id, **kw),
        env=lambda **kw: parallel_to_aec(ca_env.make(env_id, **kw)),
    )
    max_cycles_test(mod)


def test_aec_api():
    api_test(ca_env.make_aec("ca_env/Locomotion-v0", shape="4x3", max_cycles=20), num_cycles=100)
    mod = types.SimpleNamespace(
        parallel_env=lambda **kw: ca_env.make("ca_env/Locomotion-v0", shape="4x3", **kw),
        env=lambda **kw: ca_env.make_aec("ca_env/Locomotion-v0", shape="4x3", **kw),
    )
    max_cycles_test(mod)


def test_import_is_light_and_registers_either_order():
    code = (
        "import sys, ca_env; heavy = [m for m in ('numpy', 'numba', 'pettingzoo', 'torch') if m in sys.modules];"
        "assert not heavy, heavy; import pettingzoo;"
        "e = pettingzoo.make('parallel', 'ca_env/Locomotion-v0', shape='3x2'); print(type(e).__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "LatticeParallelEnv"
    code = "import pettingzoo, ca_env; print(type(pettingzoo.make('parallel', 'ca_env/Layers-v0')).__name__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "LatticeParallelEnv"


def test_determinism_200_rounds():
    env = ca_env.make("ca_env/Locomotion-v0", max_cycles=200)
    a_obs, a_rew, a_pos = rollout(env, seed=5, rounds=200)
    b_obs, b_rew, b_pos = rollout(ca_env.make("ca_env/Locomotion-v0", max_cycles=200), seed=5, rounds=200)
    assert len(a_rew) == 200
    np.testing.assert_array_equal(a_obs, b_obs)
    np.testing.assert_array_equal(a_rew, b_rew)
    np.testing.assert_array_equal(a_pos, b_pos)
    c_obs, _, c_pos = rollout(env, seed=6, rounds=200)  # other seed, same actions stream
    assert not np.array_equal(a_pos, c_pos)
    # reset() without a seed after a seeded reset is reproducible too, but a new episode
    env.reset(seed=5)
    first = env.reset()[0]["module_0"]["observation"].copy()
    env.reset(seed=5)
    assert np.array_equal(env.reset()[0]["module_0"]["observation"], first)


@pytest.mark.parametrize("seed", [0, 3])
def test_exact_semantics_aec_matches_policy_runner_and_simulator(seed):
    """RulePolicy('five') through the AEC view == PolicyRunner == the compiled rule kernel."""
    rounds = 80
    policy = RulePolicy("five")
    env = ca_env.make_aec("ca_env/Locomotion-v0", max_cycles=rounds)
    env.reset(seed=seed)
    rng = np.random.default_rng(0)
    sim = Simulator(load_rules("five"), shape="10x5", seed=seed)
    runner = PolicyRunner(RulePolicy("five"), shape="10x5", seed=seed)
    rounds_seen = 0
    for _agent in env.agent_iter():
        obs, _, term, trunc, _ = env.last()
        if term or trunc:
            env.step(None)
            continue
        cats = categories_from_observation(obs["observation"][None])
        decision = policy.act(cats, legal_bits_from_mask(obs["action_mask"][None]), rng)
        env.step(int(decision.moves[0]))
        done_rounds = int(env.lattice.world.stats[0, K.S_ROUNDS])
        if done_rounds > rounds_seen:  # a round just ended: compare whole trajectories
            rounds_seen = done_rounds
            sim.run(1)
            runner.run(1)
            np.testing.assert_array_equal(env.lattice.world.pos, sim.world.pos)
            np.testing.assert_array_equal(runner.world.pos, sim.world.pos)
    assert rounds_seen == rounds
    assert env.lattice.metrics(0)["velocity"] == pytest.approx(sim.summary().velocity)
    assert sim.summary().velocity > 0.03  # the rule set walks: the comparison is not vacuous


def test_parallel_env_with_rule_policy_is_the_sync_scheduler():
    rounds = 100
    env = ca_env.make("ca_env/Locomotion-v0", max_cycles=rounds)
    obs, _ = env.reset(seed=2)
    agent = PolicyAgent(RulePolicy("five"), env)
    total = 0.0
    while env.agents:
        obs, rew, *_ = env.step(agent(obs))
        total += rew["module_0"]
    sim = Simulator(load_rules("five"), shape="10x5", seed=2, scheduler="sync")
    sim.run(rounds)
    np.testing.assert_array_equal(env.lattice.world.pos, sim.world.pos)
    assert total == pytest.approx(sim.summary().displacement)
    assert total > 1.0


def test_observations_are_one_hot_of_executor_neighbourhoods():
    env = ca_env.make("ca_env/Obstacles-v0", obs_range=3)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(30):
        obs, *_ = env.step(random_masked_actions(obs, rng))
    w = env.lattice.world
    n = w.modules
    cats = neighbourhoods(w, np.zeros(n, np.int64), np.arange(n), 3)
    stacked = np.stack([obs[a]["observation"] for a in env.possible_agents])
    np.testing.assert_array_equal(one_hot(cats, 1), stacked)
    np.testing.assert_array_equal(categories_from_observation(stacked), cats)
    np.testing.assert_array_equal(env.categories(), cats)
    assert stacked.sum(axis=1).min() == 1  # exactly one category channel per cell
    masks = np.stack([obs[a]["action_mask"] for a in env.possible_agents])
    np.testing.assert_array_equal(legal_bits_from_mask(masks), w.legal_masks()[0])


def test_one_hot_state_bits_round_trip():
    cats = np.array([[[0, 1, 2], [3, 4, 5], [2, 5, 0]]], dtype=np.uint8)
    oh = one_hot(cats, num_states=4)
    assert oh.shape == (1, 5, 3, 3)
    np.testing.assert_array_equal(categories_from_observation(oh, num_states=4), cats)
    with pytest.raises(ValueError, match="category 5"):
        one_hot(cats, num_states=2)


def test_stateful_actions():
    env = ca_env.make("ca_env/Locomotion-v0", shape="3x2", num_states=2)
    assert env.action_space("module_0").n == 18
    obs, _ = env.reset(seed=0)
    assert obs["module_0"]["observation"].shape == (4, 5, 5)
    assert obs["module_0"]["action_mask"].shape == (18,)
    actions = dict.fromkeys(env.agents, 0)
    actions["module_4"] = 9  # stay, take state 1
    obs, *_ = env.step(actions)
    assert env.lattice.world.state[0].tolist() == [0, 0, 0, 0, 1, 0]
    # module_3 sees module_4 east of it, state bit set: channel 3 at (dy=0, dx=+1)
    assert obs["module_3"]["observation"][3, 2, 3] == 1


def test_illegal_action_is_stay_and_counted():
    env = ca_env.make("ca_env/Locomotion-v0", shape="3x2")
    obs, _ = env.reset(seed=0)
    assert obs["module_4"]["action_mask"][5] == 0  # south of the middle top module is occupied
    actions = dict.fromkeys(env.agents, 0)
    actions["module_4"] = 5
    before = env.lattice.world.pos.copy()
    _, _, _, _, infos = env.step(actions)
    np.testing.assert_array_equal(env.lattice.world.pos, before)
    assert infos["module_0"]["illegal_actions"] == 1 and infos["module_0"]["skipped_moves"] == 0


def test_skipped_moves_are_counted():
    env = ca_env.make("ca_env/Locomotion-v0", shape="3x2")
    obs, _ = env.reset(seed=0)
    # the two top corner modules both turn over the middle one onto (1, 2): whichever runs
    # second finds the cell taken and is skipped
    assert obs["module_3"]["action_mask"][2] == 1 and obs["module_5"]["action_mask"][8] == 1
    actions = dict.fromkeys(env.agents, 0) | {"module_3": 2, "module_5": 8}
    _, _, _, _, infos = env.step(actions)
    assert infos["module_0"]["skipped_moves"] == 1 and infos["module_0"]["moves"] == 1
    assert infos["module_0"]["illegal_actions"] == 0


def test_split_penalty_and_termination():
    env = ca_env.make(
        "ca_env/Locomotion-v0", shape="3x2", terminate_on_split=True, split_penalty=2.0, max_cycles=400
    )
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(400):
        obs, rew, term, trunc, infos = env.step(random_masked_actions(obs, rng))
        if not env.agents:
            break
    assert term["module_0"] and not trunc["module_0"] and env.agents == []
    comps = infos["module_0"]["components"]
    assert comps > 1 and rew["module_0"] <= -2.0 * (comps - 1) + 1.0
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_truncation_at_max_cycles():
    env = ca_env.make("ca_env/Locomotion-v0", shape="3x2", max_cycles=3)
    obs, _ = env.reset(seed=0)
    for k in range(3):
        obs, _, term, trunc, _ = env.step(dict.fromkeys(env.agents, 0))
        assert all(trunc.values()) == (k == 2) and not any(term.values())
    assert env.agents == []


@pytest.mark.parametrize(
    "actions, message",
    [
        ({"module_0": 9}, "action 9 for agent 'module_0' is outside Discrete"),
        ({"module_0": -1}, "action -1 for agent 'module_0'"),
        ({"module_0": 1.5}, "action 1.5 for agent 'module_0' is not an integer"),
        ({"module_0": "E"}, "action 'E' for agent 'module_0'"),
    ],
)
def test_bad_action_values(actions, message):
    env = ca_env.make("ca_env/Locomotion-v0", shape="3x2")
    env.reset(seed=0)
    full = dict.fromkeys(env.agents, 0) | actions
    with pytest.raises(InvalidActionError, match=message):
        env.step(full)


def test_bad_action_keys():
    env = ca_env.make("ca_env/Locomotion-v0", shape="3x2")
    env.reset(seed=0)
    full = dict.fromkeys(env.agents, 0)
    missing = {k: v for k, v in full.items() if k != "module_3"}
    with pytest.raises(InvalidActionError, match="no action for agent 'module_3'"):
        env.step(missing)
    with pytest.raises(InvalidActionError, match="unknown agent 'robot_7'"):
        env.step(full | {"robot_7": 0})
    with pytest.raises(InvalidActionError, match="unknown agent 'module_99'"):
        env.step(missing | {"module_99": 0})
    with pytest.raises(InvalidActionError, match="unknown agent 'module_9'"):
        env.observation_space("module_9")
    aec = ca_env.make_aec("ca_env/Locomotion-v0", shape="3x2")
    aec.reset(seed=0)
    with pytest.raises(InvalidActionError, match=f"action 12 for agent '{aec.agent_selection}'"):
        aec.step(12)


def test_pickle_and_close():
    env = ca_env.make("ca_env/Locomotion-v0", render_mode="rgb_array")
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=1)
    for _ in range(10):
        obs, *_ = env.step(random_masked_actions(obs, rng))
    clone = pickle.loads(pickle.dumps(env))
    actions = random_masked_actions(obs, rng)
    a = env.step(actions)
    b = clone.step(actions)
    np.testing.assert_array_equal(env.lattice.world.pos, clone.lattice.world.pos)
    assert a[1] == b[1] and a[4] == b[4]
    assert clone.render().shape == env.render().shape
    env.close()
    clone.close()
    aec = pickle.loads(pickle.dumps(ca_env.make_aec("ca_env/Layers-v0")))
    aec.reset(seed=0)
    aec.close()


def test_render_modes_and_state(capsys):
    for mode, check in (
        ("rgb_array", lambda r: r.dtype == np.uint8 and r.ndim == 3 and r.shape[2] == 3),
        ("ansi", lambda r: isinstance(r, str) and r.count("#") == 50),
        ("human", lambda r: r is None),
        (None, lambda r: r is None),
    ):
        env = ca_env.make("ca_env/Locomotion-v0", render_mode=mode)
        env.reset(seed=0)
        assert check(env.render()), mode
        env.close()
    assert "#" in capsys.readouterr().out  # headless human mode prints the picture
    with pytest.raises(ValueError, match="render_mode 'video'"):
        ca_env.make("ca_env/Locomotion-v0", render_mode="video")
    env = ca_env.make("ca_env/Layers-v0")
    env.reset(seed=0)
    state = env.state()
    assert state.shape == env.state_space.shape and state.dtype == np.uint8
    assert int((state >= 2).sum()) == 100 and env.state_space.contains(state)


def test_record_gif(tmp_path):
    from PIL import Image

    env = ca_env.make("ca_env/Locomotion-v0", shape="4x3")
    path = tmp_path / "walk.gif"
    frames = record_gif(env, RulePolicy("five"), path, rounds=12)
    assert frames == 13
    with Image.open(path) as im:
        assert im.n_frames > 1
    rng = np.random.default_rng(0)
    assert record_gif(env, lambda obs: random_masked_actions(obs, rng), tmp_path / "r.gif", rounds=3) == 4


def test_bad_config():
    with pytest.raises(ValueError, match="scheduler 'async'"):
        ca_env.make("ca_env/Locomotion-v0", scheduler="async")
    with pytest.raises(ValueError, match="obs_range"):
        ca_env.make("ca_env/Locomotion-v0", obs_range=0)
    with pytest.raises(ValueError, match="terminate_on_split needs"):
        ca_env.make("ca_env/Locomotion-v0", terminate_on_split=True, check_connectivity=False)
    with pytest.raises(ValueError, match="max_cycles"):
        ca_env.make("ca_env/Locomotion-v0", max_cycles=0)
    with pytest.raises(ValueError, match="shape"):
        ca_env.make("ca_env/Locomotion-v0", shape="ten")


def test_docstring_examples_run():
    import doctest

    import ca_env.envs.aec
    import ca_env.envs.parallel

    for module in (ca_env.envs.parallel, ca_env.envs.aec):
        result = doctest.testmod(module, raise_on_error=False)
        assert result.attempted > 0 and result.failed == 0, module.__name__


def test_run_episode_evaluates_policies_alike():
    from ca_env.envs.agents import run_episode
    from ca_env.policies import StayPolicy

    env = ca_env.make("ca_env/Locomotion-v0", max_cycles=60)
    five = run_episode(env, RulePolicy("five"), seed=1)
    stay = run_episode(env, StayPolicy(), seed=1)
    assert five["round"] == stay["round"] == 60
    assert five["return"] == pytest.approx(five["displacement"]) and five["velocity"] > 0.03
    assert stay["return"] == 0.0 and stay["moves"] == 0
