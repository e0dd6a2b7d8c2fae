"""Env views over the batched core: PettingZoo ParallelEnv / AEC, and an SB3 VecEnv.

Import the submodules directly (``ca_env.envs.parallel``, ``ca_env.envs.aec``,
``ca_env.envs.vec``); the VecEnv needs the ``rl`` extra (stable-baselines3).
"""
