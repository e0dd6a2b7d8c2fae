"""The pure simulator core: arrays and compiled kernels, no RL framework imports."""
