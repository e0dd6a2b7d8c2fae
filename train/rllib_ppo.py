"""PPO on RLlib (new API stack) with one RLModule shared by every module of the robot.

The env is :class:`ca_env.envs.rllib.LatticeMultiAgentEnv` (our own MultiAgentEnv, not Ray's
PettingZoo wrapper); every agent maps to the RLModule ``"shared"``. Sampling scales out with
``--num-env-runners`` (Ray actors, on this machine or, with ``--address``, on a cluster whose
nodes have ``ca_env`` installed); no distribution code of our own. Example::

    .venv/bin/python train/rllib_ppo.py --iterations 50 --num-env-runners 2 --seed 0
    .venv/bin/python train/rllib_ppo.py --address auto --num-env-runners 32   # join a cluster

Writes TensorBoard scalars to ``runs_dir/run_name`` and an RLlib checkpoint (a directory, with
``ca_env.json`` inside naming the env kwargs and the whole config) to ``runs_dir/run_name/
checkpoint`` at the end and every ``--checkpoint-every`` iterations. ``--resume DIR`` continues
from such a checkpoint. Needs the ``ray`` and ``rl`` extras.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

try:
    from train import common
except ImportError:  # run as a script: python train/rllib_ppo.py
    import common  # type: ignore[no-redef]

from ca_env.envs.rllib import (  # noqa: E402
    SHARED_MODULE,
    LatticeMultiAgentEnv,
    StayBiasedMaskingPPOModule,
    StayBiasedPPOModule,
    shared_policy_mapping,
)

#: the "algo" key of the checkpoint's ca_env.json
ALGO = "rllib_ppo"


@dataclass
class Config:
    """PPO on RLlib with one RLModule shared by all modules."""

    exp_name: str = "rllib_ppo"
    """name of the experiment (part of the run name)"""
    env_id: str = "ca_env/Locomotion-v0"
    """registered env id (``ca_env.envs.registration``); the fields below override its kwargs"""
    shape: str = "10x5"
    """robot start block WxH"""
    terrain: str = "flat"
    """terrain spec, e.g. flat or step:x=16,h=2"""
    obs_range: int = 1
    """Chebyshev range r of the observation"""
    max_cycles: int = 200
    """rounds per episode (truncation)"""
    progress_weight: float = 10.0
    """team reward per cell of eastward centroid displacement per round"""
    split_penalty: float = 10.0
    """team reward -= split_penalty * (components - 1) after a round"""
    terminate_on_split: bool = True
    """end the episode as soon as the robot splits"""
    mask_actions: bool = False
    """observe the legal-move mask and sample only legal moves (RLlib's ActionMaskingTorchRLModule)"""
    seed: int = 0
    """seed of RLlib (env resets, torch, sampling)"""
    iterations: int = 100
    """training iterations (calls of algo.train(): one sample-and-update each)"""
    address: str = ""
    """Ray cluster to join ('auto', 'ray://host:10001'); empty starts a local Ray"""
    num_cpus: int = 0
    """CPUs of the local Ray that an empty --address starts (0: all of this machine's)"""
    num_env_runners: int = 0
    """remote sampling actors (0: sample on the driver)"""
    num_envs_per_env_runner: int = 4
    """envs each runner steps (one robot each)"""
    train_batch_size: int = 4000
    """env steps (rounds) per training batch"""
    minibatch_size: int = 512
    """minibatch size of the SGD epochs"""
    num_epochs: int = 4
    """optimisation epochs per batch"""
    learning_rate: float = 3e-4
    """Adam step size"""
    gamma: float = 0.98
    """discount per round"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    clip_range: float = 0.2
    """PPO clip"""
    ent_coef: float = 0.01
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss weight"""
    stay_bias: float = 3.0
    """added to the initial logit of 'stay', so a fresh policy rarely splits the robot"""
    net_arch: str = "64,64"
    """hidden layer widths of the policy and value MLPs, comma separated"""
    torch_threads: int = 1
    """torch intra-op threads (the machine is shared)"""
    runs_dir: str = "runs"
    """TensorBoard logs and the checkpoint go to runs_dir/run_name"""
    save_path: str = ""
    """checkpoint directory (default runs_dir/run_name/checkpoint)"""
    checkpoint_every: int = 0
    """also checkpoint every this many iterations (0: only at the end)"""
    resume: str = ""
    """continue from this RLlib checkpoint directory (weights and optimizer state)"""


def env_config(cfg: Config) -> dict[str, Any]:
    """What the RLlib env is built from: the id, the env kwargs (as in the SB3 scripts), the layout."""
    return {
        "env_id": cfg.env_id,
        **common.env_kwargs(cfg),  # type: ignore[arg-type]
        "observation": "masked" if cfg.mask_actions else "flat",
    }


def algo_config(cfg: Config):
    """The PPOConfig: one shared RLModule, all agents mapped to it, sizes and losses from cfg."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    module_kwargs: dict[str, Any] = {
        "module_class": StayBiasedMaskingPPOModule if cfg.mask_actions else StayBiasedPPOModule,
        "model_config": {
            "fcnet_hiddens": common.net_arch(cfg),  # type: ignore[arg-type]
            "fcnet_activation": "tanh",
            "stay_bias": cfg.stay_bias,
        },
    }
    if cfg.minibatch_size > cfg.train_batch_size:
        raise ValueError(
            f"--minibatch-size {cfg.minibatch_size} is larger than --train-batch-size {cfg.train_batch_size}"
        )
    return (
        PPOConfig()
        .environment(LatticeMultiAgentEnv, env_config=env_config(cfg))
        .multi_agent(policies={SHARED_MODULE}, policy_mapping_fn=shared_policy_mapping)
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(rl_module_specs={SHARED_MODULE: RLModuleSpec(**module_kwargs)})
        )
        .env_runners(
            num_env_runners=cfg.num_env_runners,
            num_envs_per_env_runner=cfg.num_envs_per_env_runner,
            num_cpus_per_env_runner=1,
        )
        .learners(num_learners=0)
        .training(
            train_batch_size_per_learner=cfg.train_batch_size,
            minibatch_size=cfg.minibatch_size,
            num_epochs=cfg.num_epochs,
            lr=cfg.learning_rate,
            gamma=cfg.gamma,
            lambda_=cfg.gae_lambda,
            clip_param=cfg.clip_range,
            entropy_coeff=cfg.ent_coef,
            vf_loss_coeff=cfg.vf_coef,
        )
        .debugging(seed=cfg.seed)
    )


def save(algo, cfg: Config, path: Path, report: dict[str, Any]) -> Path:
    """The RLlib checkpoint directory with ``ca_env.json`` (env kwargs, config, provenance) inside."""
    path = Path(path).resolve()
    algo.save_to_path(str(path))
    meta = {
        "algo": ALGO,
        "env_id": cfg.env_id,
        "env_kwargs": common.env_kwargs(cfg),  # type: ignore[arg-type]
        "rllib_env_config": env_config(cfg),
        "fcnet_activation": "tanh",  # as algo_config builds the module (read by the policy loader)
        "train_config": dataclasses.asdict(cfg),
        "commit": common.git_commit(),
        "command": " ".join(sys.argv),
        "training": report,
    }
    (path / "ca_env.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return path


def _summary(result: dict[str, Any]) -> dict[str, float]:
    """The few numbers worth a log line out of an RLlib result dict."""
    runners = result.get("env_runners", {})
    learner = result.get("learners", {}).get(SHARED_MODULE, {})
    keys = {
        "episode_return_mean": runners.get("episode_return_mean"),
        "episode_len_mean": runners.get("episode_len_mean"),
        "env_steps": runners.get("num_env_steps_sampled_lifetime"),
        "agent_steps": runners.get("num_agent_steps_sampled_lifetime"),
        "policy_loss": learner.get("policy_loss"),
        "vf_loss": learner.get("vf_loss"),
        "entropy": learner.get("entropy"),
    }
    out = {}
    for k, v in keys.items():
        if isinstance(v, dict):  # per-agent / per-module breakdowns: sum them
            v = sum(float(x) for x in v.values())
        if v is not None:
            out[k] = float(v)
    return out


def resume(algo, cfg: Config) -> None:
    """Continue from ``cfg.resume`` without RLlib's ``restore_from_path``, which unpickles every
    state file of the directory (so a crafted checkpoint would run code): the module weights,
    Adam state, counters and metrics are read by the numpy-only unpickler that ``make_policy``
    uses (:func:`ca_env.policies.checkpoint.read_rllib_state`) and handed to
    ``Algorithm.set_state``, which syncs the weights to the env runners."""
    from ca_env.policies.checkpoint import CheckpointError, read_rllib_checkpoint, read_rllib_state

    path = Path(cfg.resume)
    if not path.is_dir():
        raise CheckpointError(f"--resume {path}: no such checkpoint directory")
    meta, _ = read_rllib_checkpoint(path)  # the same checks as a policy (settings, weights, NaN)
    if meta["env_kwargs"]["obs_range"] != cfg.obs_range:
        raise CheckpointError(
            f"{path}: trained with obs_range {meta['env_kwargs']['obs_range']}, --obs-range is {cfg.obs_range}"
        )
    state = read_rllib_state(path)
    try:
        algo.set_state(state)
    except (KeyError, ValueError, TypeError, RuntimeError, AttributeError) as err:
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise CheckpointError(
            f"{path}: its state does not fit this run's algorithm ({first[:200]})"
        ) from None


def main(cfg: Config) -> dict[str, Any]:
    import ray
    import torch

    if cfg.iterations < 1:
        raise ValueError(f"--iterations must be >= 1, got {cfg.iterations}")
    torch.set_num_threads(max(1, cfg.torch_threads))
    name = common.run_name(cfg)  # type: ignore[arg-type]
    run_dir = Path(cfg.runs_dir) / name
    path = Path(cfg.save_path) if cfg.save_path else run_dir / "checkpoint"
    started_ray = not ray.is_initialized()
    if started_ray:
        ray.init(
            address=cfg.address or "local",  # "local": our own Ray, never a stray `ray start` one
            num_cpus=(cfg.num_cpus or None) if not cfg.address else None,
            include_dashboard=False,
            log_to_driver=False,
        )
    writer = None
    try:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir))
    except ImportError:  # tensorboard is optional here
        pass
    algo = algo_config(cfg).build_algo()
    try:
        if cfg.resume:
            resume(algo, cfg)
        start = time.perf_counter()
        history: list[dict[str, float]] = []
        for it in range(1, cfg.iterations + 1):
            numbers = _summary(algo.train())
            history.append(numbers)
            print(
                f"iteration {it}/{cfg.iterations} " + " ".join(f"{k}={v:.4g}" for k, v in numbers.items()),
                flush=True,
            )
            if writer is not None:
                for k, v in numbers.items():
                    writer.add_scalar(f"rllib/{k}", v, it)
            if cfg.checkpoint_every and it % cfg.checkpoint_every == 0 and it < cfg.iterations:
                save(algo, cfg, path, {"iterations": it})
        wall = time.perf_counter() - start
        last = history[-1]
        report: dict[str, Any] = {
            "iterations": cfg.iterations,
            "train_wall_s": round(wall, 1),
            "env_steps": int(last.get("env_steps", 0)),
            "agent_steps": int(last.get("agent_steps", 0)),
            "agent_steps_per_s": round(last.get("agent_steps", 0) / max(wall, 1e-9), 1),
            "episode_return_mean": last.get("episode_return_mean"),
        }
        checkpoint = save(algo, cfg, path, report)
        print(json.dumps({"checkpoint": str(checkpoint), **report}, indent=2))
        return {"checkpoint": str(checkpoint), "history": history, **report}
    finally:
        algo.stop()
        if writer is not None:
            writer.close()
        if started_ray:
            ray.shutdown()


if __name__ == "__main__":
    common.cli(main, Config)
