"""MaskablePPO (sb3-contrib): the shared module policy chooses only among the legal moves.

Illegal moves are most of the action space (a module in the interior of the robot can only
stay), so masking them removes most of the exploration noise of plain PPO. The masks come
from ``LatticeVecEnv.action_masks`` (via ``env_method``). Example::

    .venv/bin/python train/maskable_ppo.py --total-timesteps 3000000 --seed 0
"""

from __future__ import annotations

import time
from dataclasses import dataclass

try:
    from train import common
except ImportError:  # run as a script: python train/maskable_ppo.py
    import common  # type: ignore[no-redef]


@dataclass
class Config(common.TrainConfig):
    """MaskablePPO with parameter sharing over all modules and legal-move masks."""

    exp_name: str = "maskable_ppo"
    """name of the experiment (part of the run name)"""


def main(cfg: Config) -> dict:
    from sb3_contrib import MaskablePPO

    tb_dir, path = common.setup(cfg)
    env = common.make_env(cfg)
    model = common.build_model(MaskablePPO, cfg, env, tb_dir)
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
    return common.finish(model, cfg, path, "maskable_ppo", wall)


if __name__ == "__main__":
    common.cli(main, Config)
