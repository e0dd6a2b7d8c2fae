"""Training flags through tyro: the choices are enforced, a bad value is one line and exit 2,
every existing flag (and every command in train/benchmark/*.sh) still parses, each shipping script
still trains the config its checkpoint records, and a default config trains without SB3 warnings."""

from __future__ import annotations

import dataclasses
import json
import re
import shlex
import sys
import warnings
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("sb3_contrib")
pytest.importorskip("tyro")

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from train import common, curriculum, maskable_ppo, ppo, rllib_ppo  # noqa: E402

SCRIPTS = {"ppo.py": ppo.Config, "maskable_ppo.py": maskable_ppo.Config, "curriculum.py": curriculum.Config}


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--shield", "global"], "invalid choice 'global' for argument '--shield'"),
        (["--turns", "sometimes"], "invalid choice 'sometimes' for argument '--turns'"),
        (["--reward", "own"], "invalid choice 'own' for argument '--reward'"),
        (["--total-timesteps", "many"], "--total-timesteps"),
        (["--no-such-flag", "1"], "--no-such-flag"),
    ],
)
@pytest.mark.parametrize("config", [ppo.Config, maskable_ppo.Config, curriculum.Config])
def test_bad_flags_are_one_line_and_exit_2(config, argv, message, capsys) -> None:  # noqa: ANN001
    with pytest.raises(SystemExit) as exc:
        common.parse_config(config, argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert "error: " in err and message in err, err
    assert "Traceback" not in err


def test_rllib_config_parses_too(capsys) -> None:  # noqa: ANN001
    cfg = common.parse_config(rllib_ppo.Config, ["--seed", "2"])
    assert cfg.seed == 2
    with pytest.raises(SystemExit):
        common.parse_config(rllib_ppo.Config, ["--bogus"])
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_existing_flag_names_still_work() -> None:
    cfg = common.parse_config(
        maskable_ppo.Config,
        "--total-timesteps 5 --no-progress-bar --turns spaced --shield local --reward local "
        "--width-penalty 1.0 --max-cycles 900 --gamma 0.995 --save-path x/model.zip --num-worlds 2 "
        "--batch-size 64 --no-terminate-on-split".split(),
    )
    assert (cfg.total_timesteps, cfg.progress_bar, cfg.turns, cfg.shield, cfg.reward) == (
        5,
        False,
        "spaced",
        "local",
        "local",
    )
    assert (cfg.width_penalty, cfg.max_cycles, cfg.gamma, cfg.save_path) == (1.0, 900, 0.995, "x/model.zip")
    assert (cfg.num_worlds, cfg.batch_size, cfg.terminate_on_split) == (2, 64, False)
    assert common.parse_config(ppo.Config, ["--shield", "none"]).shield == "none"


def _script_commands() -> list[tuple[str, list[str]]]:
    out = []
    for sh in sorted((REPO / "train" / "benchmark").glob("*.sh")):
        text = sh.read_text().replace("\\\n", " ")
        for line in text.splitlines():
            m = re.search(r"train/(\w+\.py)\s+(.*)", line)
            if m and m.group(1) in SCRIPTS:
                out.append((m.group(1), shlex.split(m.group(2))))
    return out


def test_benchmark_shell_scripts_still_parse() -> None:
    commands = _script_commands()
    assert commands, "no training command found in train/benchmark/*.sh"
    for script, argv in commands:
        cfg = common.parse_config(SCRIPTS[script], argv)
        assert cfg.progress_bar is False  # every committed command has --no-progress-bar


#: train_config keys that say where a run wrote its files, not what it trained
_PATH_KEYS = ("runs_dir", "save_path")


def _shipping_scripts() -> list[tuple[str, str, list[str], Path]]:
    """(script file, training script, its argv, shipped checkpoint) of every train/benchmark/*.sh
    that trains with an SB3 script and ships into baselines/learned/."""
    out = []
    for sh in sorted((REPO / "train" / "benchmark").glob("*.sh")):
        text = sh.read_text().replace("\\\n", " ")
        train = re.search(r"train/(\w+\.py)\s+(.*)", text)
        shipped = re.search(r"train/ship\.py\s+\S+\s+(baselines/learned/\S+\.zip)", text)
        if train and shipped and train.group(1) in SCRIPTS:
            out.append((sh.name, train.group(1), shlex.split(train.group(2)), REPO / shipped.group(1)))
    return out


def test_shipping_scripts_train_the_shipped_config() -> None:
    """A shipping script's command resolves to the training config its checkpoint records (a
    changed default would otherwise retrain a different network from the same command line:
    the minibatch default went from 4096 to an eighth of the rollout, 3200 for 16 worlds of
    10x5, and the rerun of mppo_spaced_shield_r1.sh tabulated 9 of 6,561 entries differently)."""
    scripts = _shipping_scripts()
    assert {sh for sh, *_ in scripts} >= {"mppo_spaced_shield_r1.sh", "mppo_sync_shield_r1.sh"}
    for sh, script, argv, checkpoint in scripts:
        cfg = common.parse_config(SCRIPTS[script], argv)
        env = common.make_env(cfg)  # the minibatch default depends on the number of slots
        cfg.batch_size = common.minibatch_size(cfg, env.num_envs)
        env.close()
        now = dataclasses.asdict(cfg)
        shipped = json.loads(checkpoint.with_suffix(".json").read_text(encoding="utf-8"))["train_config"]
        assert set(shipped) - set(now) == set(), f"{sh}: shipped config fields no flag sets any more"
        differ = {k: (v, now[k]) for k, v in shipped.items() if k not in _PATH_KEYS and now[k] != v}
        assert differ == {}, f"{sh}: (shipped, command's) {differ}"


@pytest.mark.parametrize("script", ["ppo", "maskable_ppo"])
def test_default_config_builds_its_model_without_warnings(script: str, tmp_path: Path) -> None:
    from sb3_contrib import MaskablePPO
    from stable_baselines3 import PPO

    module = {"ppo": ppo, "maskable_ppo": maskable_ppo}[script]
    algo = {"ppo": PPO, "maskable_ppo": MaskablePPO}[script]
    for worlds in (1, 3):  # tiny, and an odd number of worlds
        cfg = module.Config(num_worlds=worlds, progress_bar=False)
        env = common.make_env(cfg)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model = common.build_model(algo, cfg, env, None)
            model.learn(model.n_steps * env.num_envs)  # one rollout and one update
        env.close()
        assert [str(w.message) for w in caught] == []
        assert (cfg.n_steps * env.num_envs) % model.batch_size == 0


def test_curriculum_default_divides_every_stage() -> None:
    cfg = curriculum.Config()
    rollout = cfg.n_steps * cfg.slots
    assert rollout % common.minibatch_size(cfg, cfg.slots) == 0
