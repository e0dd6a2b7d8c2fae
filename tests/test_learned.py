"""Learned policies: loading and validating checkpoints, masking, and compiling them into rules."""

from __future__ import annotations

import json
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("sb3_contrib")

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from ca_env.core.geometry import NUM_ACTIONS  # noqa: E402
from ca_env.core.simulator import Simulator  # noqa: E402
from ca_env.policies import RulePolicy, make_policy  # noqa: E402
from ca_env.policies.checkpoint import CONFIG_MEMBER, CheckpointError  # noqa: E402
from ca_env.policies.learned import LearnedPolicy  # noqa: E402
from ca_env.policies.runner import PolicyRunner  # noqa: E402
from ca_env.policies.table import LookupTablePolicy, legal_masks_of, neighbourhood_space  # noqa: E402
from ca_env.rulelang import load_rules  # noqa: E402
from train import common  # noqa: E402
from train.maskable_ppo import Config  # noqa: E402


def _config(tmp: Path, **kw) -> Config:
    base = dict(shape="3x2", num_worlds=8, n_steps=16, batch_size=256, n_epochs=1, total_timesteps=768, shield="none",
                runs_dir=str(tmp), progress_bar=False, eval_rounds=0, stay_bias=0.0)  # fmt: skip
    base.update(kw)
    return Config(**base)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A barely trained 3x3 MaskablePPO checkpoint (the weights only need to be some function)."""
    from sb3_contrib import MaskablePPO

    tmp = tmp_path_factory.mktemp("learned")
    cfg = _config(tmp)
    env = common.make_env(cfg)
    model = common.build_model(MaskablePPO, cfg, env, None)
    model.learn(cfg.total_timesteps)
    # widen the network's preferences so the table has many different moves in it
    import torch

    with torch.no_grad():
        model.policy.action_net.weight.mul_(200.0)
    return common.save_checkpoint(model, cfg, tmp / "tiny.zip", "maskable_ppo")


@pytest.fixture(scope="module")
def space():
    windows = neighbourhood_space()
    return windows, legal_masks_of(windows)


def test_make_policy_loads_zip(checkpoint: Path) -> None:
    policy = make_policy(str(checkpoint))
    assert isinstance(policy, LearnedPolicy)
    assert policy.radius == 1 and policy.deterministic and policy.name == "tiny"


def test_moves_are_legal_and_argmax_of_masked_logits(checkpoint: Path, space) -> None:
    windows, legal = space
    policy = LearnedPolicy.load(checkpoint)
    moves = policy.act(windows, legal, np.random.default_rng(0)).moves
    assert ((legal >> moves) & 1).all(), "a learned policy chose an illegal move"
    logits = policy.logits(windows)
    bits = ((legal[:, None] >> np.arange(NUM_ACTIONS)) & 1).astype(bool)
    assert np.array_equal(moves, np.where(bits, logits, -np.inf).argmax(axis=1))
    assert len(np.unique(moves)) > 2, "test network too flat to tell anything apart"


def test_larger_neighbourhoods_are_centre_cropped(checkpoint: Path, space) -> None:
    windows, legal = space
    policy = LearnedPolicy.load(checkpoint)
    big = np.zeros((len(windows), 5, 5), dtype=np.uint8)
    big[:, 1:4, 1:4] = windows
    rng = np.random.default_rng(0)
    assert np.array_equal(policy.act(big, legal, rng).moves, policy.act(windows, legal, rng).moves)


def test_sampled_mode_is_legal_and_reproducible(checkpoint: Path, space) -> None:
    windows, legal = space
    policy = LearnedPolicy.load(checkpoint, deterministic=False)
    assert not policy.deterministic
    a = policy.act(windows, legal, np.random.default_rng(5)).moves
    b = policy.act(windows, legal, np.random.default_rng(5)).moves
    c = policy.act(windows, legal, np.random.default_rng(6)).moves
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert ((legal >> a) & 1).all()


def test_table_agrees_with_network_on_every_3x3_input(checkpoint: Path, space) -> None:
    windows, legal = space
    policy = LearnedPolicy.load(checkpoint)
    table = LookupTablePolicy.from_policy(policy)
    rng = np.random.default_rng(0)
    assert np.array_equal(table.act(windows, legal, rng).moves, policy.act(windows, legal, rng).moves)


def test_exported_rules_load_and_agree_with_table(checkpoint: Path, space, tmp_path: Path) -> None:
    windows, legal = space
    table = LookupTablePolicy.from_policy(LearnedPolicy.load(checkpoint), name="tiny")
    path = table.save_rules(tmp_path / "tiny.rules")
    rules = load_rules(path)
    assert rules.name == "tiny" and len(rules.rule_names) > 0
    rng = np.random.default_rng(0)
    assert np.array_equal(
        RulePolicy(rules).act(windows, legal, rng).moves, table.act(windows, legal, rng).moves
    )


def test_network_and_compiled_rules_give_the_same_run(checkpoint: Path, tmp_path: Path) -> None:
    """The benchmark protocol on the network equals the compiled kernel on its rule file."""
    policy = LearnedPolicy.load(checkpoint)
    path = LookupTablePolicy.from_policy(policy).save_rules(tmp_path / "tiny.rules")
    runner = PolicyRunner(policy, shape="4x3", batch=3, seed=1, check_connectivity=True)
    runner.run(30)
    sim = Simulator(load_rules(str(path)), shape="4x3", batch=3, scheduler="round-robin", seed=1)
    sim.run(30)
    for a, b in zip(runner.summaries(), sim.summaries(), strict=True):
        assert (a.displacement, a.moves, a.disconnected_round) == (
            b.displacement,
            b.moves,
            b.disconnected_round,
        )


# ----------------------------------------------------------------------------- refusals
def _rewrite_config(src: Path, dst: Path, **changes) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.namelist():
            data = zin.read(item)
            if item == CONFIG_MEMBER:
                meta = json.loads(data)
                if changes.pop("drop", False):
                    continue
                for key, value in changes.items():
                    meta["env_kwargs"][key] = value
                data = json.dumps(meta).encode()
            zout.writestr(item, data)
    return dst


def test_not_a_zip_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "junk.zip"
    bad.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match=r"junk\.zip: not a zip"):
        make_policy(str(bad))


def test_missing_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        LearnedPolicy.load(tmp_path / "nothing.zip")


def test_missing_config_is_refused(checkpoint: Path, tmp_path: Path) -> None:
    bad = _rewrite_config(checkpoint, tmp_path / "noconfig.zip", drop=True)
    with pytest.raises(CheckpointError, match=r"noconfig\.zip: no ca_env\.json inside"):
        LearnedPolicy.load(bad)


def test_wrong_observation_range_is_refused(checkpoint: Path, tmp_path: Path) -> None:
    bad = _rewrite_config(checkpoint, tmp_path / "range.zip", obs_range=2)
    with pytest.raises(CheckpointError, match=r"range\.zip: .*wrong observation range"):
        LearnedPolicy.load(bad)


def test_wrong_action_count_is_refused(tmp_path: Path) -> None:
    import gymnasium as gym
    from stable_baselines3 import PPO

    class Dummy(gym.Env):
        observation_space = gym.spaces.Box(0, 1, (27,), dtype=np.int8)
        action_space = gym.spaces.Discrete(5)

        def reset(self, seed=None, options=None):
            return np.zeros(27, dtype=np.int8), {}

        def step(self, action):
            return np.zeros(27, dtype=np.int8), 0.0, True, False, {}

    model = PPO("MlpPolicy", Dummy(), n_steps=8, batch_size=8, device="cpu")
    cfg = _config(tmp_path)
    path = common.save_checkpoint(model, cfg, tmp_path / "five_actions.zip", "ppo")
    with pytest.raises(CheckpointError, match=r"five_actions\.zip: network has 5 actions, expected 9"):
        LearnedPolicy.load(path)


def test_truncated_archive_is_refused(checkpoint: Path, tmp_path: Path) -> None:
    bad = tmp_path / "cut.zip"
    bad.write_bytes(checkpoint.read_bytes()[:200])
    with pytest.raises(CheckpointError, match=r"cut\.zip"):
        LearnedPolicy.load(bad)


# ----------------------------------------------------------------------------- the local shield
class _RandomShielded(LearnedPolicy):
    """A random legal mover restricted to shield-safe moves (no network needed)."""

    def __init__(self) -> None:  # noqa: D107 - only the attributes act() reads
        self.name, self.radius, self.num_states, self.deterministic = "random-shielded", 1, 1, False

    def act(self, neighbourhoods, legal, rng):
        from ca_env.core.local import safe_move_masks
        from ca_env.policies import Decision

        allowed = legal & safe_move_masks(neighbourhoods)
        bits = (allowed[:, None] >> np.arange(NUM_ACTIONS)) & 1
        moves = (rng.random(bits.shape) * bits).argmax(axis=1)
        return Decision(moves.astype(np.int64), np.full(len(moves), -1, dtype=np.int64))


def test_shield_safe_moves_never_split_a_robot() -> None:
    runner = PolicyRunner(_RandomShielded(), shape="6x3", batch=8, seed=3)
    runner.run(150)
    summaries = runner.summaries()
    assert sum(s.moves for s in summaries) > 500, "the random mover hardly moved"
    assert all(s.disconnected_round is None for s in summaries)


def test_shield_allows_every_move_of_the_five_rule_set() -> None:
    """The 5-rule set never needs a move the shield forbids (so the shield costs it nothing)."""
    from ca_env.core.local import safe_move_masks

    runner = PolicyRunner("five", shape="10x5", batch=2, seed=0)
    policy = runner.policy
    from ca_env.core.local import neighbourhoods

    for _ in range(40):
        w = runner.world
        b = np.repeat(np.arange(w.batch), w.modules)
        i = np.tile(np.arange(w.modules), w.batch)
        cats = neighbourhoods(w, b, i, 2)
        legal = legal_masks_of(cats)
        moves = policy.act(cats, legal, np.random.default_rng(0)).moves
        assert ((safe_move_masks(cats) >> moves) & 1).all()
        runner.round()


def test_shielded_checkpoint_masks_unsafe_moves(checkpoint: Path, space, tmp_path: Path) -> None:
    from ca_env.core.local import safe_move_masks

    with zipfile.ZipFile(checkpoint) as zin, zipfile.ZipFile(tmp_path / "shielded.zip", "w") as zout:
        for item in zin.namelist():
            data = zin.read(item)
            if item == CONFIG_MEMBER:
                data = json.dumps({**json.loads(data), "shield": "local"}).encode()
            zout.writestr(item, data)
    windows, legal = space
    plain = LearnedPolicy.load(checkpoint)
    shielded = LearnedPolicy.load(tmp_path / "shielded.zip")
    assert plain.shield == "none" and shielded.shield == "local"
    moves = shielded.act(windows, legal, np.random.default_rng(0)).moves
    assert ((safe_move_masks(windows) >> moves) & 1).all()
    table = LookupTablePolicy.from_policy(shielded)
    assert np.array_equal(table.act(windows, legal, np.random.default_rng(0)).moves, moves)


# ----------------------------------------------------------------------------- shipped policies
SHIPPED = sorted((REPO / "baselines" / "learned").glob("*.zip"))


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_checkpoint_loads_and_its_rules_agree(path: Path, space) -> None:
    assert path.stat().st_size < 2_000_000
    policy = make_policy(str(path))
    assert isinstance(policy, LearnedPolicy) and policy.radius == 1 and policy.shield == "local"
    windows, legal = space
    rules_file = path.with_suffix(".rules")
    if policy.deterministic:
        rng = np.random.default_rng(0)
        expected = policy.act(windows, legal, rng).moves
        assert np.array_equal(RulePolicy(rules_file).act(windows, legal, rng).moves, expected)
    runner = PolicyRunner(policy, shape="10x5", batch=2, seed=0)
    runner.run(60)
    assert all(s.disconnected_round is None and s.displacement > 0 for s in runner.summaries())


def test_ship_marks_a_sampled_controller(checkpoint: Path, tmp_path: Path) -> None:
    from train.ship import ship

    ship(checkpoint, tmp_path / "sampled.zip", deterministic=False)
    assert not make_policy(str(tmp_path / "sampled.zip")).deterministic
    assert not (tmp_path / "sampled.rules").exists()
    ship(checkpoint, tmp_path / "det.zip", deterministic=True)
    assert make_policy(str(tmp_path / "det.zip")).deterministic
    assert load_rules(tmp_path / "det.rules").name == "det"
