"""Policies by name or file: the one lookup the benchmark, the CLI and the scripts use."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ca_env.policies.base import Policy, RandomLegalPolicy, StayPolicy
from ca_env.policies.rulesets import RulePolicy


def make_policy(spec: str) -> Policy:
    """A policy from a name (``five``, ``eight``, ``twentytwo``, ``stay``, ``random``), a
    rule-file path, an SB3 checkpoint (``.zip``, see ``POLICY_LOADERS``), an RLlib checkpoint
    directory (``train/rllib_ppo.py``) or a Python callable ``module:function``
    (:mod:`ca_env.policies.callable`)."""
    if spec == "stay":
        return StayPolicy()
    if spec == "random":
        return RandomLegalPolicy()
    for suffix, loader in POLICY_LOADERS.items():
        if spec.endswith(suffix):
            return loader(spec)
    if Path(spec, "rllib_checkpoint.json").is_file():  # an RLlib checkpoint is a directory
        from ca_env.policies.learned import LearnedPolicy

        return LearnedPolicy.load_rllib(spec)
    from ca_env.policies.callable import is_callable_spec, load_callable

    if is_callable_spec(spec) and not Path(spec).exists():  # module:function (runs that code)
        return load_callable(spec)
    return RulePolicy(spec)


#: file suffix -> loader, for policies stored in files other than ``.rules`` (checkpoints)
POLICY_LOADERS: dict[str, Callable[[str], Policy]] = {}


def _load_learned(path: str) -> Policy:
    """Learned checkpoints (``train/``): imported on first use, torch is an optional extra."""
    from ca_env.policies.learned import LearnedPolicy

    return LearnedPolicy.load(path)


POLICY_LOADERS[".zip"] = _load_learned


def _load_torch(path: str) -> Policy:
    """Torch-native checkpoints (``train/torch_ppo.py``): read with ``weights_only=True``."""
    from ca_env.policies.torch_native import load_torch_policy

    return load_torch_policy(path)


POLICY_LOADERS[".pt"] = _load_torch
