"""ca_env: decentralized control of self-reconfigurable lattice robots."""

from ca_env.envs.registration import (
    install_pettingzoo_registration,
    make,
    make_aec,
    make_torchrl,
    make_vec,
    register,
    registry,
)

__version__ = "0.1.0"

__all__ = ["make", "make_aec", "make_torchrl", "make_vec", "register", "registry"]

install_pettingzoo_registration()
