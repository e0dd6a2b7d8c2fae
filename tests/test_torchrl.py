"""The native TorchRL env (ca_env.make_torchrl) and the BenchMARL task over it.

Specs pass TorchRL's own check for every registered id; every env option reaches the env and
gives the VecEnv's steps on the same seed (observations, masks, rewards, episode ends, resets);
the kernels write into the memory of the tensors handed out; BenchMARL's runner trains IPPO,
MAPPO and IQL with the action masks, and an exported actor is a ca_env policy.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")
pytest.importorskip("tensordict")

import ca_env  # noqa: E402
from ca_env.envs.config import EnvConfig  # noqa: E402
from ca_env.envs.parallel import InvalidActionError  # noqa: E402

#: a non-default value of every EnvConfig field, to check that each one reaches the env
OPTION_VALUES = {
    "shape": "4x3",
    "terrain": "step:x=6,h=2",
    "scheduler": "round-robin",  # the only one the envs take
    "obs_range": 1,
    "num_states": 2,
    "progress_weight": 2.5,
    "split_penalty": 3.0,
    "terminate_on_split": True,
    "check_connectivity": True,
    "schedule": "turns",
    "shield": "local",
    "reward": "local",
    "mover_split_penalty": 0.5,
    "width_penalty": 0.25,
    "support": "ground",
}
SMALL = {"shape": "4x3", "max_cycles": 12}


def _random_actions(rng: np.random.Generator, mask: np.ndarray, illegal_share: float = 0.1) -> np.ndarray:
    """(M, A) bool masks -> (M,) actions: uniform legal ones, and a few illegal ones (run as stay)."""
    actions = (rng.random(mask.shape) * mask).argmax(1)
    wild = rng.random(len(mask)) < illegal_share
    actions[wild] = rng.integers(0, mask.shape[1], size=int(wild.sum()))
    return actions


def _agree_with_vec(env_id: str, worlds: int, steps: int, seed: int, **kwargs) -> None:
    """The TorchRL env and the VecEnv, same id, kwargs, seed and actions: the same steps."""
    env = ca_env.make_torchrl(env_id, num_worlds=worlds, seed=seed, **kwargs)
    vec = ca_env.make_vec(env_id, num_worlds=worlds, seed=seed, **kwargs)
    n = env.modules
    td = env.reset()
    obs = vec.reset()
    rng = np.random.default_rng(seed)
    for t in range(steps):
        assert np.array_equal(td["agents", "observation"].reshape(worlds * n, -1).numpy(), obs), t
        assert np.array_equal(
            td["agents", "action_mask"].reshape(worlds * n, -1).numpy(), vec.action_masks()
        ), t
        actions = _random_actions(rng, vec.action_masks())
        td["agents", "action"] = torch.as_tensor(actions.reshape(worlds, n))
        out, td = env.step_and_maybe_reset(td)
        obs, rewards, dones, infos = vec.step(actions)
        nxt = out["next"]
        assert np.allclose(nxt["agents", "reward"].reshape(-1).numpy(), rewards), t
        assert np.array_equal(nxt["agents", "done"].reshape(-1).numpy(), dones), t
        assert np.array_equal(np.repeat(nxt["done"].reshape(-1).numpy(), n), dones), t
        for slot in np.flatnonzero(dones):  # the terminal observation, before the reset
            assert np.array_equal(
                nxt["agents", "observation"].reshape(worlds * n, -1)[slot].numpy(),
                infos[slot]["terminal_observation"],
            )
            assert bool(nxt["truncated"].reshape(-1)[slot // n]) == infos[slot]["TimeLimit.truncated"]


# ----------------------------------------------------------------------------- specs
@pytest.mark.parametrize("env_id", sorted(ca_env.registry))
def test_check_env_specs_passes_for_every_id(env_id: str) -> None:
    from torchrl.envs.utils import check_env_specs

    env = ca_env.make_torchrl(env_id, num_worlds=3, max_cycles=4)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert env.batch_size == torch.Size([3])
    assert td["agents", "observation"].shape == (3, env.modules, int(np.prod(env.config.obs_shape)))
    assert td["agents", "action_mask"].dtype == torch.bool
    assert td["state"].shape == (3, int(np.prod(env.state_shape)))


def test_layout_is_one_group_with_per_agent_and_global_entries() -> None:
    env = ca_env.make_torchrl("ca_env/Locomotion-v0", num_worlds=2, **SMALL)
    assert set(env.full_action_spec.keys(True, True)) == {("agents", "action")}
    assert set(env.full_reward_spec.keys(True, True)) == {("agents", "reward")}
    assert set(env.full_done_spec.keys(True, True)) == {
        "done", "terminated", "truncated", ("agents", "done"), ("agents", "terminated"), ("agents", "truncated"),
    }  # fmt: skip
    assert {"state", ("agents", "observation"), ("agents", "action_mask")} <= set(
        env.observation_spec.keys(True, True)
    )
    assert (
        "state"
        not in ca_env.make_torchrl(
            "ca_env/Locomotion-v0", num_worlds=2, state=False, **SMALL
        ).observation_spec.keys()
    )


# ----------------------------------------------------------------------------- agreement
@pytest.mark.parametrize("env_id", ["ca_env/Locomotion-v0", "ca_env/Obstacles-v1", "ca_env/Layers-v0"])
def test_steps_agree_with_the_vec_env_on_the_same_seed(env_id: str) -> None:
    # max_cycles 12 crosses two episode ends: the resets TorchRL asks for match the VecEnv's
    _agree_with_vec(env_id, worlds=3, steps=30, seed=5, **SMALL)


def test_every_env_option_is_covered_here() -> None:
    fields = {f.name for f in dataclasses.fields(EnvConfig)}
    assert fields <= set(OPTION_VALUES), (
        f"add a value for {sorted(fields - set(OPTION_VALUES))} to OPTION_VALUES"
    )


@pytest.mark.parametrize("option", sorted(OPTION_VALUES))
def test_each_env_option_is_honoured(option: str) -> None:
    if option not in {f.name for f in dataclasses.fields(EnvConfig)}:
        pytest.skip(f"EnvConfig has no {option} on this checkout")
    kwargs = {**SMALL, option: OPTION_VALUES[option]}
    if option in ("mover_split_penalty",):
        kwargs["reward"] = "local"
    env = ca_env.make_torchrl("ca_env/Locomotion-v0", num_worlds=2, **kwargs)
    assert getattr(env.config, option) == OPTION_VALUES[option]  # it reached the env's config
    assert env.max_cycles == SMALL["max_cycles"]
    _agree_with_vec("ca_env/Locomotion-v0", worlds=2, steps=16, seed=3, **kwargs)


def test_options_change_what_the_env_does() -> None:
    """Not only passed on: the shield narrows the masks, turns let few modules move, the local
    reward differs between modules, obs_range and num_states change the spaces."""
    shield = ca_env.make_torchrl(
        "ca_env/Locomotion-v0", num_worlds=8, seed=1, shape="6x4", shield="local", max_cycles=50
    )
    td = shield.reset()
    rng = np.random.default_rng(0)
    narrowed = 0
    for _ in range(10):
        mask = td["agents", "action_mask"]
        legal = shield.lattice.world.legal_masks()  # what the lattice allows, unshielded
        allowed = torch.as_tensor((legal[..., None] >> np.arange(9)) & 1, dtype=torch.bool)
        assert bool((mask <= allowed).all())
        narrowed += int((allowed & ~mask).sum())
        td["agents", "action"] = torch.as_tensor(
            _random_actions(rng, mask.reshape(-1, 9).numpy(), 0.0).reshape(8, -1)
        )
        _, td = shield.step_and_maybe_reset(td)
    assert narrowed > 0
    turns = ca_env.make_torchrl("ca_env/Locomotion-v1", num_worlds=4, seed=1, shape="6x4", max_cycles=50)
    movers = turns.reset()["agents", "action_mask"][..., 1:].any(-1).sum(-1)
    assert bool((movers < turns.modules).all())
    states = ca_env.make_torchrl("ca_env/Locomotion-v0", num_worlds=1, num_states=3, obs_range=1, **SMALL)
    assert states.full_action_spec["agents", "action"].space.n == 27
    assert states.observation_spec["agents", "observation"].shape[-1] == int(np.prod(states.config.obs_shape))
    local = ca_env.make_torchrl(
        "ca_env/Locomotion-v0", num_worlds=4, seed=2, reward="local", shape="6x4", max_cycles=50
    )
    td = local.reset()
    rng = np.random.default_rng(0)
    spread = 0.0
    for _ in range(5):
        mask = td["agents", "action_mask"].reshape(-1, 9).numpy()
        td["agents", "action"] = torch.as_tensor(_random_actions(rng, mask, 0.0).reshape(4, -1))
        out, td = local.step_and_maybe_reset(td)
        spread += float(out["next", "agents", "reward"].std(dim=1).sum())
    assert spread > 0


def test_state_is_the_parallel_env_crop_of_every_world() -> None:
    for env_id in ("ca_env/Obstacles-v0", "ca_env/Layers-v1"):
        env = ca_env.make_torchrl(env_id, num_worlds=3, seed=4, max_cycles=100)
        td = env.reset()
        rng = np.random.default_rng(1)
        depth, height, width = env.state_shape
        for _ in range(25):
            mask = td["agents", "action_mask"].reshape(-1, env.config.num_actions).numpy()
            td["agents", "action"] = torch.as_tensor(_random_actions(rng, mask).reshape(3, -1))
            out, td = env.step_and_maybe_reset(td)
            state = out["next", "state"].numpy()
            for b in range(3):
                assert np.array_equal(state[b], env.lattice.state_crop(b, width, height).ravel())


# ----------------------------------------------------------------------------- in place
def test_kernels_write_into_the_tensors_handed_out() -> None:
    env = ca_env.make_torchrl("ca_env/Locomotion-v0", num_worlds=2, copy_outputs=False, **SMALL)
    td = env.reset()
    obs_ptr = td["agents", "observation"].data_ptr()
    mask_ptr = td["agents", "action_mask"].data_ptr()
    assert obs_ptr == env._buf.obs.ctypes.data and mask_ptr == env._buf.mask.ctypes.data
    rng = np.random.default_rng(0)
    for _ in range(5):
        mask = td["agents", "action_mask"].reshape(-1, 9).numpy()
        td["agents", "action"] = torch.as_tensor(_random_actions(rng, mask).reshape(2, -1))
        out, td = env.step_and_maybe_reset(td)
        assert out["next", "agents", "observation"].data_ptr() == obs_ptr  # one buffer, overwritten
        assert out["next", "agents", "action_mask"].data_ptr() == mask_ptr
    fresh = ca_env.make_torchrl("ca_env/Locomotion-v0", num_worlds=2, **SMALL)  # copy_outputs=True
    roll = fresh.rollout(6, break_when_any_done=False)
    obs = roll["next", "agents", "observation"]
    assert not torch.equal(obs[:, 0], obs[:, -1])  # what rollout stacked is each step's own
    live = fresh._buf  # the arrays of the last step: the tensors handed out are their memory
    assert np.shares_memory(live.obs, live.tensors["obs"].numpy())


def test_bad_actions_and_options_are_one_clear_error() -> None:
    env = ca_env.make_torchrl("ca_env/Locomotion-v0", num_worlds=2, **SMALL)
    td = env.reset()
    td["agents", "action"] = torch.full((2, env.modules), 9, dtype=torch.int64)
    with pytest.raises(InvalidActionError, match=r"action 9 for world 0, module_0 is outside Discrete\(9\)"):
        env.step(td)
    with pytest.raises(ValueError, match="unknown env option 'sheild'"):
        ca_env.make_torchrl("ca_env/Locomotion-v0", num_worlds=2, sheild="local")
    with pytest.raises(ValueError, match="shield must be one of"):
        ca_env.make_torchrl("ca_env/Locomotion-v0", num_worlds=2, shield="global")
    with pytest.raises(ValueError, match="num_worlds must be >= 1"):
        ca_env.make_torchrl("ca_env/Locomotion-v0", num_worlds=0)


def test_seed_takes_effect_at_the_next_full_reset() -> None:
    a = ca_env.make_torchrl("ca_env/Locomotion-v1", num_worlds=2, seed=0, **SMALL)
    b = ca_env.make_torchrl("ca_env/Locomotion-v1", num_worlds=2, seed=1, **SMALL)
    b.set_seed(0)
    ra, rb = a.rollout(8, break_when_any_done=False), b.rollout(8, break_when_any_done=False)
    assert torch.equal(ra["agents", "action_mask"][:, 0], rb["agents", "action_mask"][:, 0])


# ----------------------------------------------------------------------------- BenchMARL
HAVE_BENCHMARL = importlib.util.find_spec("benchmarl") is not None
benchmarl_needed = pytest.mark.skipif(not HAVE_BENCHMARL, reason="benchmarl extra not installed")

if HAVE_BENCHMARL:
    from benchmarl.experiment import Callback

    class KeepBatches(Callback):
        """Keeps the collected batches (at module level: BenchMARL pickles its callbacks)."""

        batches: list = []

        def on_batch_collected(self, batch) -> None:  # noqa: ANN001 - BenchMARL's hook
            KeepBatches.batches.append(batch)


def _tiny_experiment(algorithm: str, tmp_path: Path, callbacks=()):  # noqa: ANN001, ANN202
    from benchmarl.algorithms import IppoConfig, IqlConfig, MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from ca_env.envs.benchmarl import CaEnvTask

    algo = {"ippo": IppoConfig, "mappo": MappoConfig, "iql": IqlConfig}[algorithm]
    task = CaEnvTask.LOCOMOTION.configured(shape="4x3", max_cycles=20)
    cfg = ExperimentConfig.get_from_yaml()
    cfg.prefer_continuous_actions = False
    cfg.max_n_iters = 1
    cfg.on_policy_collected_frames_per_batch = cfg.off_policy_collected_frames_per_batch = 80
    cfg.on_policy_n_envs_per_worker = cfg.off_policy_n_envs_per_worker = 4
    cfg.on_policy_n_minibatch_iters = 1
    cfg.on_policy_minibatch_size = 40
    cfg.off_policy_n_optimizer_steps = 2
    cfg.off_policy_train_batch_size = 16
    cfg.off_policy_memory_size = 1000
    cfg.evaluation = False
    cfg.render = False
    cfg.loggers = []
    cfg.create_json = False
    cfg.save_folder = str(tmp_path)
    model = MlpConfig.get_from_yaml()
    model.num_cells = [16, 16]
    return Experiment(
        task=task,
        algorithm_config=algo.get_from_yaml(),
        model_config=model,
        critic_model_config=model,
        seed=0,
        config=cfg,
        callbacks=list(callbacks),
    )


@benchmarl_needed
@pytest.mark.parametrize("algorithm", ["ippo", "mappo", "iql"])
def test_benchmarl_trains_with_the_action_masks(algorithm: str, tmp_path: Path) -> None:
    KeepBatches.batches.clear()
    exp = _tiny_experiment(algorithm, tmp_path, [KeepBatches()])
    exp.run()
    assert exp.total_frames >= 80 and KeepBatches.batches
    batch = KeepBatches.batches[-1]
    mask = batch["agents", "action_mask"]
    action = batch["agents", "action"]
    chosen = mask.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    assert bool(chosen.all()), f"{algorithm} chose masked-out actions"
    assert bool((action != 0).any())  # it does move, not only stay
    KeepBatches.batches.clear()


@benchmarl_needed
def test_exported_actor_is_a_ca_env_policy_with_the_same_logits(tmp_path: Path) -> None:
    from ca_env.envs.benchmarl import export_policy, shared_actor_mlp
    from ca_env.policies import make_policy

    exp = _tiny_experiment("mappo", tmp_path)
    path = export_policy(exp, tmp_path / "p.pt")
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["algo"] == "benchmarl_mappo" and meta["env_kwargs"]["obs_range"] == 2
    policy = make_policy(str(path))
    obs = torch.rand(7, policy.obs_size)
    with torch.no_grad():
        want = shared_actor_mlp(exp)(obs).numpy()
    assert np.allclose(policy.model.logits(obs.numpy()), want, atol=1e-5)
    assert not (tmp_path / "p.pt").read_bytes().count(b"benchmarl.")  # no class references to unpickle


@benchmarl_needed
def test_task_configs_are_checked_when_loaded(tmp_path: Path) -> None:
    from ca_env.envs.benchmarl import CaEnvTask

    for task in CaEnvTask:
        loaded = task.get_from_yaml()
        assert loaded.config["env_id"] in ca_env.registry
    bad = tmp_path / "bad.yaml"
    bad.write_text("env_id: ca_env/Locomotion-v1\nshield: sometimes\n")
    with pytest.raises(ValueError, match=r"bad.yaml: shield must be one of"):
        CaEnvTask.LOCOMOTION.get_from_yaml(str(bad))
    bad.write_text("max_cycles: 10\n")
    with pytest.raises(ValueError, match="needs env_id"):
        CaEnvTask.LOCOMOTION.get_from_yaml(str(bad))
