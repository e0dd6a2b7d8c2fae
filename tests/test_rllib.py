"""The RLlib route: our MultiAgentEnv adapter's contract, and one PPO iteration on a local Ray."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray")
pytest.importorskip("torch")

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from ray.rllib.env.env_context import EnvContext  # noqa: E402
from ray.rllib.env.multi_agent_env import MultiAgentEnv  # noqa: E402
from ray.rllib.utils.pre_checks.env import check_multiagent_environments  # noqa: E402

from ca_env.envs.registration import make  # noqa: E402
from ca_env.envs.rllib import (  # noqa: E402
    SHARED_MODULE,
    LatticeMultiAgentEnv,
    register_rllib_envs,
    shared_policy_mapping,
)

SMALL = {"shape": "3x2", "max_cycles": 12, "obs_range": 1}


def _rollout(env: LatticeMultiAgentEnv, seed: int, rounds: int) -> list[tuple]:
    """Random legal-or-not actions until the episode ends; checks the contract at every step."""
    rng = np.random.default_rng(seed)
    obs, infos = env.reset(seed=seed)
    assert env.agents == env.possible_agents == list(obs) == list(infos)
    trace = []
    for _ in range(rounds):
        actions = {a: int(rng.integers(env.get_action_space(a).n)) for a in env.agents}
        obs, rewards, terminateds, truncateds, infos = env.step(actions)
        assert set(obs) == set(env.agents) == set(rewards) == set(infos)
        assert set(terminateds) == set(truncateds) == set(env.agents) | {"__all__"}
        for a in env.agents:
            assert env.get_observation_space(a).contains(obs[a]), a
        ended = terminateds["__all__"] or truncateds["__all__"]
        assert terminateds["__all__"] == any(terminateds[a] for a in env.agents)
        assert truncateds["__all__"] == any(truncateds[a] for a in env.agents)
        assert env.episode_over == ended
        trace.append(
            (
                np.stack([obs[a] for a in env.agents]).copy(),
                rewards[env.agents[0]],
                terminateds["__all__"],
                ended,
            )
        )
        if ended:
            break
    return trace


def test_is_a_multi_agent_env_with_per_agent_spaces_and_no_reset_in_constructor() -> None:
    env = LatticeMultiAgentEnv(SMALL)
    assert isinstance(env, MultiAgentEnv)
    assert env.agents == [] and env.episode_over  # nothing reset before the runner asks
    assert env.possible_agents == [f"module_{i}" for i in range(6)]
    assert set(env.observation_spaces) == set(env.action_spaces) == set(env.possible_agents)
    for a in env.possible_agents:
        assert env.get_observation_space(a) is env.observation_spaces[a] is env.get_observation_space(a)
        assert env.get_action_space(a) is env.action_spaces[a]
        assert env.get_observation_space(a).shape == (3 * 3 * 3,)
        assert env.get_action_space(a).n == 9
    with pytest.raises(RuntimeError, match="reset"):
        env.step({a: 0 for a in env.possible_agents})
    with pytest.raises(ValueError, match="unknown agent 'module_6'"):
        env.get_action_space("module_6")
    with pytest.raises(ValueError, match="observation must be one of"):
        LatticeMultiAgentEnv({**SMALL, "observation": "pixels"})
    check_multiagent_environments(LatticeMultiAgentEnv(SMALL))  # RLlib's own checker


def test_rollout_agents_match_keys_every_step_and_all_flag_on_truncation() -> None:
    env = LatticeMultiAgentEnv({**SMALL, "terminate_on_split": False})
    trace = _rollout(env, seed=3, rounds=100)
    assert (
        len(trace) == SMALL["max_cycles"] and trace[-1][3] and not trace[-1][2]
    )  # truncated, not terminated
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step({a: 0 for a in env.agents})
    obs, _ = env.reset(seed=4)  # a new episode brings every agent back
    assert list(obs) == env.agents == env.possible_agents


def test_termination_on_split_sets_all_in_terminateds() -> None:
    env = LatticeMultiAgentEnv({**SMALL, "terminate_on_split": True, "max_cycles": 200})
    for seed in range(20):
        trace = _rollout(env, seed=seed, rounds=200)
        if trace[-1][2]:
            break
    else:
        pytest.fail("random actions never split a 3x2 robot in 20 episodes")
    assert trace[-1][3] and len(trace) < 200


def test_observations_are_the_parallel_envs_numbers_and_runs_repeat_per_seed() -> None:
    env = LatticeMultiAgentEnv(SMALL)
    par = make("ca_env/Locomotion-v0", **SMALL)
    obs, _ = env.reset(seed=11)
    pobs, _ = par.reset(seed=11)
    for a in env.agents:
        np.testing.assert_array_equal(obs[a], pobs[a]["observation"].reshape(-1).astype(np.float32))
    first = _rollout(env, seed=5, rounds=SMALL["max_cycles"])
    second = _rollout(LatticeMultiAgentEnv(SMALL), seed=5, rounds=SMALL["max_cycles"])
    assert len(first) == len(second)
    for (o1, r1, *_), (o2, r2, *_) in zip(first, second, strict=True):
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2


def test_masked_layout_env_context_render_and_registered_names() -> None:
    ctx = EnvContext({**SMALL, "observation": "masked", "render_mode": "ansi"}, worker_index=3)
    env = LatticeMultiAgentEnv(ctx)
    obs, _ = env.reset(seed=0)
    one = obs["module_0"]
    assert set(one) == {"observations", "action_mask"} and one["action_mask"].dtype == np.float32
    assert env.get_observation_space("module_0").contains(one)
    assert one["action_mask"][0] == 1.0  # staying is always legal
    assert isinstance(env.render(), str)  # render() takes no argument; the mode came with the config
    assert "ca_env/Obstacles-v0" in register_rllib_envs()
    assert shared_policy_mapping("module_4", None, worker=None) == SHARED_MODULE


@pytest.fixture
def local_ray():
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def test_flags_and_run_name() -> None:
    from train import common, rllib_ppo

    cfg = common.parse_config(rllib_ppo.Config, ["--iterations", "3", "--address", "auto", "--mask-actions"])
    assert cfg.iterations == 3 and cfg.address == "auto" and cfg.mask_actions
    env, exp, seed, stamp = common.run_name(cfg).split("__")
    assert (env, exp, seed) == ("ca_env-Locomotion-v0", "rllib_ppo", "0") and stamp.isdigit()
    assert rllib_ppo.env_config(cfg)["observation"] == "masked"
    with pytest.raises(ValueError, match="--minibatch-size"):
        rllib_ppo.algo_config(rllib_ppo.Config(train_batch_size=64, minibatch_size=128))


def test_one_ppo_iteration_on_local_ray_then_resume(local_ray, tmp_path: Path) -> None:
    from train import rllib_ppo

    small = dict(
        shape="3x2",
        iterations=1,
        num_env_runners=0,
        num_envs_per_env_runner=1,
        train_batch_size=128,
        minibatch_size=64,
        num_epochs=1,
        runs_dir=str(tmp_path),
    )
    report = rllib_ppo.main(rllib_ppo.Config(**small))
    checkpoint = Path(report["checkpoint"])
    assert checkpoint.is_dir() and (checkpoint / "rllib_checkpoint.json").is_file()
    meta = json.loads((checkpoint / "ca_env.json").read_text())
    assert meta["algo"] == "rllib_ppo" and meta["env_kwargs"]["shape"] == "3x2"
    assert meta["train_config"]["iterations"] == 1
    assert report["env_steps"] >= 128 and report["agent_steps"] == 6 * report["env_steps"]
    assert np.isfinite(report["history"][0]["policy_loss"])
    # the stay bias (3.0) makes a fresh policy's entropy well below uniform (ln 9 = 2.2)
    assert report["history"][0]["entropy"] < 1.6
    assert local_ray.is_initialized()  # main() leaves a Ray it did not start running
    assert_loads_as_the_module_it_saved(checkpoint)
    again = rllib_ppo.main(
        rllib_ppo.Config(**{**small, "resume": str(checkpoint), "save_path": str(tmp_path / "c2")})
    )
    assert again["env_steps"] >= 2 * 128  # the lifetime counters continue from the checkpoint


def assert_loads_as_the_module_it_saved(checkpoint: Path) -> None:
    """The checkpoint is a benchmark policy: its numpy actor gives RLlib's own logits on every
    3x3 window, and the protocol scores it."""
    import torch
    from ray.rllib.core.rl_module.rl_module import RLModule

    from ca_env.bench.protocol import evaluate
    from ca_env.bench.suite import get_suite
    from ca_env.core.local import neighbourhood_space
    from ca_env.core.observe import one_hot
    from ca_env.policies import make_policy

    policy = make_policy(str(checkpoint))
    cats = neighbourhood_space()
    module = RLModule.from_checkpoint(checkpoint / "learner_group" / "learner" / "rl_module" / "shared")
    obs = one_hot(cats, 1).reshape(len(cats), -1).astype(np.float32)
    with torch.no_grad():
        expected = module.forward_inference({"obs": torch.as_tensor(obs)})["action_dist_inputs"].numpy()
    np.testing.assert_allclose(policy.logits(cats), expected, atol=1e-5)
    cell = evaluate(policy, get_suite("v0").task("flat-3x2"), seed=0).metrics
    assert cell.rounds == 1000 and cell.modules == 6
