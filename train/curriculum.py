"""A curriculum over robot sizes and terrains for one MaskablePPO module policy.

SB3 fixes ``num_envs`` for a model's life, so every stage keeps the number of slots
(worlds x modules) equal to ``--slots``: a stage with an N-module robot runs ``slots // N``
worlds, and N must divide ``slots``. The observation (range r, one-hot channels) does not
depend on the robot's size, so one network moves from stage to stage. Example::

    .venv/bin/python train/curriculum.py --stages "5x4/flat/1000000;10x5/flat/2000000" --slots 800
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

try:
    from train import common
except ImportError:  # run as a script: python train/curriculum.py
    import common  # type: ignore[no-redef]


@dataclass
class Config(common.TrainConfig):
    """MaskablePPO trained through a sequence of (shape, terrain, agent-steps) stages."""

    exp_name: str = "curriculum"
    """name of the experiment (part of the run name)"""
    stages: str = "5x4/flat/1000000;10x5/flat/2000000;10x5/step:x=16,h=2/1000000"
    """stages as shape/terrain/agent_steps separated by ';' (the last one is evaluated)"""
    slots: int = 800
    """VecEnv slots (worlds x modules) of every stage"""


@dataclass(frozen=True)
class Stage:
    shape: str
    terrain: str
    timesteps: int


def parse_stages(text: str, slots: int) -> list[Stage]:
    """``"5x4/flat/1000000;..."`` -> stages, checking that each robot size divides ``slots``."""
    from ca_env.core.world import parse_shape

    stages = []
    for k, part in enumerate(p for p in text.split(";") if p.strip()):
        pieces = part.strip().split("/")
        if len(pieces) != 3:
            raise ValueError(f"--stages item {k} {part!r} must read shape/terrain/agent_steps")
        shape, terrain, steps = pieces
        modules = parse_shape(shape).modules
        if slots % modules:
            raise ValueError(
                f"--stages item {k}: {shape} has {modules} modules, which does not divide --slots {slots}"
            )
        try:
            timesteps = int(steps)
        except ValueError:
            raise ValueError(f"--stages item {k}: agent_steps {steps!r} is not an integer") from None
        stages.append(Stage(shape, terrain, timesteps))
    if not stages:
        raise ValueError("--stages is empty")
    return stages


def main(cfg: Config) -> dict:
    from sb3_contrib import MaskablePPO

    from ca_env.core.world import parse_shape

    stages = parse_stages(cfg.stages, cfg.slots)
    tb_dir, path = common.setup(cfg)
    model = None
    log = []
    start = time.perf_counter()
    for k, stage in enumerate(stages):
        worlds = cfg.slots // parse_shape(stage.shape).modules
        env = common.make_env(cfg, num_worlds=worlds, shape=stage.shape, terrain=stage.terrain)
        if model is None:
            model = common.build_model(MaskablePPO, cfg, env, tb_dir)
        else:
            model.set_env(env)
        t0 = time.perf_counter()
        model.learn(
            stage.timesteps,
            callback=common.metrics_callback(),
            tb_log_name=cfg.exp_name,
            reset_num_timesteps=(k == 0 and not cfg.resume),
            progress_bar=cfg.progress_bar,
        )
        log.append(
            {**dataclasses.asdict(stage), "worlds": worlds, "wall_s": round(time.perf_counter() - t0, 1)}
        )
        print(f"stage {k}: {stage.shape} on {stage.terrain}, {worlds} worlds, done in {log[-1]['wall_s']} s")
        env.close()
    wall = time.perf_counter() - start
    last = dataclasses.replace(cfg, shape=stages[-1].shape, terrain=stages[-1].terrain)
    return common.finish(model, last, path, "maskable_ppo", wall, {"stages": log})


if __name__ == "__main__":
    common.cli(main, Config)
