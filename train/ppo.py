"""PPO with one policy shared by every module (parameter sharing) over the batched VecEnv.

Each module of each world is one VecEnv slot; all slots share one MLP actor-critic and the
team reward of their world. Plain PPO does not see the legal-move masks: an illegal choice is
executed as "stay" (``train/maskable_ppo.py`` masks them). Example::

    .venv/bin/python train/ppo.py --total-timesteps 2000000 --seed 0
"""

from __future__ import annotations

import time
from dataclasses import dataclass

try:
    from train import common
except ImportError:  # run as a script: python train/ppo.py
    import common  # type: ignore[no-redef]


@dataclass
class Config(common.TrainConfig):
    """PPO (stable-baselines3) with parameter sharing over all modules."""

    exp_name: str = "ppo"
    """name of the experiment (part of the run name)"""


def main(cfg: Config) -> dict:
    from stable_baselines3 import PPO

    tb_dir, path = common.setup(cfg)
    env = common.make_env(cfg)
    model = common.build_model(PPO, cfg, env, tb_dir)
    start = time.perf_counter()
    model.learn(
        cfg.total_timesteps,
        callback=common.metrics_callback(),
        tb_log_name=cfg.exp_name,
        reset_num_timesteps=not cfg.resume,
        progress_bar=cfg.progress_bar,
    )
    wall = time.perf_counter() - start
    env.close()
    return common.finish(model, cfg, path, "ppo", wall)


if __name__ == "__main__":
    common.cli(main, Config)
