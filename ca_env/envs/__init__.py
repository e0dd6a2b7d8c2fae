"""Env views over the batched core: PettingZoo ParallelEnv / AEC, an SB3 VecEnv and a TorchRL env.

Import the submodules directly (``ca_env.envs.parallel``, ``ca_env.envs.aec``,
``ca_env.envs.vec``, ``ca_env.envs.torchrl``); the VecEnv needs the ``rl`` extra
(stable-baselines3), the TorchRL env the ``torchrl`` extra. ``make_torchrl`` is importable from
here without importing torch (it imports the env when called).
"""

from ca_env.envs.registration import make_torchrl

__all__ = ["make_torchrl"]
