"""Training scripts: flags from the config, a smoke run per script, same-seed determinism (one
update, and a whole tiny run to its shipped rule file), resume."""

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

from ca_env.policies.checkpoint import CONFIG_MEMBER  # noqa: E402
from ca_env.policies.learned import LearnedPolicy  # noqa: E402
from ca_env.rulelang import load_rules  # noqa: E402
from train import common, curriculum, maskable_ppo, ppo, ship  # noqa: E402

SMALL = dict(shape="3x2", num_worlds=8, n_steps=16, batch_size=256, n_epochs=1, progress_bar=False)


def test_flags_come_from_the_config_fields() -> None:
    cfg = common.parse_config(
        maskable_ppo.Config, ["--seed", "3", "--net-arch", "32", "--no-terminate-on-split"]
    )
    assert cfg.seed == 3 and cfg.net_arch == "32" and cfg.terminate_on_split is False
    assert cfg.exp_name == "maskable_ppo"
    docs = common.field_docs(curriculum.Config)
    assert "agent-steps" in docs["total_timesteps"] and "shape/terrain/agent_steps" in docs["stages"]
    with pytest.raises(SystemExit):
        common.parse_config(ppo.Config, ["--no-such-flag", "1"])


def test_run_name_carries_env_seed_and_time() -> None:
    name = common.run_name(ppo.Config(seed=7))
    env, exp, seed, stamp = name.split("__")
    assert (env, exp, seed) == ("ca_env-Locomotion-v0", "ppo", "7") and stamp.isdigit()


def test_bad_net_arch_is_refused() -> None:
    with pytest.raises(ValueError, match="--net-arch"):
        common.net_arch(ppo.Config(net_arch="64,x"))


@pytest.mark.parametrize("script", [ppo, maskable_ppo])
def test_smoke_train_save_load_evaluate(script, tmp_path: Path) -> None:
    cfg = script.Config(
        **SMALL, total_timesteps=2000, runs_dir=str(tmp_path), eval_rounds=30, eval_batch=2, stay_bias=0.0
    )
    report = script.main(cfg)
    ckpts = list(tmp_path.glob("*/model.zip"))
    assert len(ckpts) == 1
    path = ckpts[0]
    with zipfile.ZipFile(path) as archive:
        meta = json.loads(archive.read(CONFIG_MEMBER))
    assert meta["algo"] == script.__name__.split(".")[-1]
    assert meta["env_kwargs"]["obs_range"] == 1 and meta["train_config"]["total_timesteps"] == 2000
    side = json.loads(path.with_suffix(".json").read_text())
    assert side["training"]["evaluation"]["rounds"] == 30
    assert report["agent_steps"] >= 2000 and report["agent_steps_per_s"] > 0
    assert report["rules"] == str(path.with_suffix(".rules"))  # a fresh policy moves somewhere
    assert load_rules(path.with_suffix(".rules")).name == "model"
    assert list(tmp_path.glob("*/*/events.out.tfevents*")), "no TensorBoard log"
    policy = LearnedPolicy.load(path)
    result = common.evaluate(policy, shape="3x2", batch=2, rounds=20)
    assert result["rounds"] == 20 and np.isfinite(result["velocity_mean"])


def _params_after_one_update(seed: int, tmp: Path, reward: str = "team") -> list[np.ndarray]:
    from sb3_contrib import MaskablePPO

    cfg = maskable_ppo.Config(**SMALL, seed=seed, runs_dir=str(tmp), reward=reward)
    common.setup(cfg)
    env = common.make_env(cfg)
    model = common.build_model(MaskablePPO, cfg, env, None)
    model.learn(cfg.n_steps * env.num_envs)  # exactly one rollout and one update
    return [p.detach().numpy().copy() for p in model.policy.parameters()]


def test_same_seed_same_first_update(tmp_path: Path) -> None:
    a = _params_after_one_update(0, tmp_path, reward="local")
    b = _params_after_one_update(0, tmp_path, reward="local")
    c = _params_after_one_update(1, tmp_path, reward="local")
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def _ship_tiny_run(tmp: Path, name: str) -> tuple[bytes, list[np.ndarray]]:
    """The shipped rule file and the policy's weights of a tiny run of the shipping recipe
    (train/benchmark/mppo_spaced_shield_r1.sh: spaced turns, local reward, width penalty), with
    episodes short enough to end and restart inside the budget."""
    cfg = maskable_ppo.Config(
        **{**SMALL, "n_steps": 8}, total_timesteps=4 * 8 * 8 * 6, turns="spaced", reward="local",
        width_penalty=1.0, max_cycles=12, gamma=0.995, stay_bias=0.0, eval_rounds=0,
        save_path=str(tmp / name / "model.zip"), runs_dir=str(tmp / name),
    )  # fmt: skip
    maskable_ppo.main(cfg)
    dst = tmp / name / "shipped" / "tiny.zip"
    ship.ship(tmp / name / "model.zip", dst)
    policy = LearnedPolicy.load(dst)
    return dst.with_suffix(".rules").read_bytes(), [
        p.detach().numpy() for p in policy.model.policy.parameters()
    ]


def test_same_seed_same_shipped_table(tmp_path: Path) -> None:
    """Training is deterministic run to run, through episode restarts and several updates, down
    to the tabulated rule file that ship.py writes (a shipped script must reproduce its file)."""
    rules_a, weights_a = _ship_tiny_run(tmp_path, "a")
    rules_b, weights_b = _ship_tiny_run(tmp_path, "b")
    assert b"rule T1:" in rules_a  # the table moves somewhere: there is something to compare
    assert rules_a == rules_b
    assert all(np.array_equal(x, y) for x, y in zip(weights_a, weights_b, strict=True))


def test_local_reward_averages_to_the_team_reward() -> None:
    cfg = maskable_ppo.Config(
        **SMALL, reward="local", split_penalty=0.0, terminate_on_split=False, mover_split_penalty=0.0
    )
    local = common.make_env(cfg)
    team = common.make_env(maskable_ppo.Config(**SMALL, split_penalty=0.0, terminate_on_split=False))
    local.reset()
    team.reset()
    rng = np.random.default_rng(0)
    n = local.get_attr("modules")[0]
    for _ in range(10):
        masks = local.env_method("action_masks")
        actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
        _, r_local, _, _ = local.step(actions)
        _, r_team, _, _ = team.step(actions)
        assert np.allclose(r_local.reshape(-1, n).mean(axis=1), r_team.reshape(-1, n)[:, 0], atol=1e-5)
        assert np.allclose(r_team.reshape(-1, n), r_team.reshape(-1, n)[:, :1])


def test_width_penalty_charges_stretching() -> None:
    """Team reward with --width-penalty = centroid progress - penalty * growth of the x extent."""
    kw = dict(split_penalty=0.0, terminate_on_split=False, progress_weight=2.0)
    shaped = common.make_env(maskable_ppo.Config(**SMALL, **kw, width_penalty=1.0))
    plain = common.make_env(maskable_ppo.Config(**SMALL, **kw))
    shaped.reset()
    plain.reset()
    rng = np.random.default_rng(1)
    n = shaped.get_attr("modules")[0]
    grew = 0
    for _ in range(10):
        x = shaped.venv.lattice.world.pos[:, :, 0].copy()
        masks = shaped.env_method("action_masks")
        actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
        _, r_shaped, _, _ = shaped.step(actions)
        _, r_plain, _, _ = plain.step(actions)
        x_after = shaped.venv.lattice.world.pos[:, :, 0]
        growth = (x_after.max(1) - x_after.min(1)) - (x.max(1) - x.min(1))
        grew += int((growth != 0).sum())
        expected = r_plain.reshape(-1, n)[:, 0] - 2.0 * growth
        assert np.allclose(r_shaped.reshape(-1, n), expected[:, None], atol=1e-5)
    assert grew > 0


def test_resume_continues_from_checkpoint(tmp_path: Path) -> None:
    first = maskable_ppo.Config(
        **SMALL, total_timesteps=768, save_path=str(tmp_path / "a.zip"), eval_rounds=0
    )
    maskable_ppo.main(first)
    again = maskable_ppo.Config(
        **SMALL,
        total_timesteps=768,
        resume=str(tmp_path / "a.zip"),
        save_path=str(tmp_path / "b.zip"),
        eval_rounds=0,
    )
    report = maskable_ppo.main(again)
    assert report["agent_steps"] == 2 * 768
    with pytest.raises(ValueError, match="obs_range"):
        maskable_ppo.main(
            maskable_ppo.Config(
                **{**SMALL, "total_timesteps": 768}, obs_range=2, resume=str(tmp_path / "a.zip")
            )
        )


def test_curriculum_keeps_slots_constant(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not divide --slots 24"):
        curriculum.parse_stages("5x4/flat/100", 24)
    with pytest.raises(ValueError, match="shape/terrain/agent_steps"):
        curriculum.parse_stages("3x2/flat", 24)
    cfg = curriculum.Config(
        n_steps=16, batch_size=128, n_epochs=1, progress_bar=False, slots=24,
        stages="3x2/flat/384;4x3/step:x=6,h=1/384", save_path=str(tmp_path / "c.zip"), eval_rounds=10, eval_batch=2,
    )  # fmt: skip
    report = curriculum.main(cfg)
    assert [s["worlds"] for s in report["stages"]] == [4, 2]
    meta = json.loads((tmp_path / "c.json").read_text())
    assert meta["env_kwargs"]["shape"] == "4x3" and meta["env_kwargs"]["terrain"] == "step:x=6,h=1"


def test_spaced_shielded_training_rounds_never_split() -> None:
    """With --turns spaced and --shield local every training round is a valid sequential
    schedule of shield-safe moves, so random masked play never splits the robot."""
    cfg = maskable_ppo.Config(**{**SMALL, "shape": "6x3"}, turns="spaced", shield="local", max_cycles=1000)
    env = common.make_env(cfg)
    env.reset()
    rng = np.random.default_rng(0)
    moved = 0
    for _ in range(200):
        masks = np.array(env.env_method("action_masks"))
        movers = masks[:, 1:].any(axis=1).reshape(cfg.num_worlds, -1)
        pos = env.venv.lattice.world.pos[:, :, :2]  # VecMonitor -> LatticeVecEnv
        for b in np.flatnonzero(movers.any(axis=1)):  # one (x mod 3, y mod 3) class per world
            assert len({tuple(p) for p in pos[b][movers[b]] % 3}) == 1
        actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
        moved += int((actions != 0).sum())
        _, _, dones, infos = env.step(actions)
        assert not dones.any(), "a spaced, shielded round split the robot"
    assert moved > 300


def test_bad_choices_are_refused() -> None:
    with pytest.raises(ValueError, match="--turns"):
        common.make_env(maskable_ppo.Config(**SMALL, turns="some"))
    with pytest.raises(ValueError, match="--shield"):
        common.make_env(maskable_ppo.Config(**SMALL, shield="maybe"))
    with pytest.raises(ValueError, match="--reward"):
        common.make_env(maskable_ppo.Config(**SMALL, reward="own"))
