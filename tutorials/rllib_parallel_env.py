"""# The ParallelEnv from RLlib: one PPO module shared by every module of the robot

RLlib's own PettingZoo wrapper mishandles a ParallelEnv (it resets in its constructor, loses
the agent order and never updates `agents`), so ca_env ships a thin `MultiAgentEnv` over the
same `LatticeParallelEnv`: `ca_env.envs.rllib.LatticeMultiAgentEnv`. `register_rllib_envs()`
makes every registered id an RLlib env name. All agents map to one RLModule (`"shared"`), the
parameter sharing of the SB3 and cleanrl tutorials. Needs the `ray` extra.

Run it (a smoke-sized budget, most of its time is starting Ray; scale out with
`num_env_runners`, or see `train/rllib_ppo.py` for the full script):

```sh
.venv/bin/python tutorials/rllib_parallel_env.py --iterations 1
```

It prints, per iteration, the env steps sampled and the mean episode return.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_WAIT_POLICY", "passive")
os.environ.setdefault("RAY_DEDUP_LOGS", "0")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0].lstrip("# "))
    parser.add_argument("--iterations", type=int, default=1)
    parser.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray")
    args = parser.parse_args()

    import ray
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    from ca_env.envs.rllib import SHARED_MODULE, register_rllib_envs, shared_policy_mapping

    ray.init(num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
    register_rllib_envs()  # "ca_env/Locomotion-v0" etc. are now RLlib env names
    config = (
        PPOConfig()
        .environment("ca_env/Locomotion-v0", env_config={"shape": "3x2", "obs_range": 1, "max_cycles": 20})
        .multi_agent(policies={SHARED_MODULE}, policy_mapping_fn=shared_policy_mapping)
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(
                rl_module_specs={SHARED_MODULE: RLModuleSpec(model_config={"fcnet_hiddens": [32]})}
            )
        )
        .env_runners(num_env_runners=0, num_envs_per_env_runner=1)  # sample on the driver
        .learners(num_learners=0)
        .training(train_batch_size_per_learner=200, minibatch_size=100, num_epochs=1)
        .debugging(seed=0)
    )
    algo = config.build_algo()
    try:
        for it in range(args.iterations):
            result = algo.train()
            runners = result.get("env_runners", {})
            print(
                f"iteration {it + 1}: {runners.get('num_env_steps_sampled_lifetime')} env steps, "
                f"mean episode return {runners.get('episode_return_mean')}"
            )
    finally:
        algo.stop()
        ray.shutdown()


if __name__ == "__main__":
    main()
