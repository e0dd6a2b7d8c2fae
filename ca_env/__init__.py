"""ca_env: decentralized control of self-reconfigurable lattice robots."""

__version__ = "0.1.0"
