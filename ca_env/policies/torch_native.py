"""Checkpoints of the torch-native trainer (``train/torch_ppo.py``) as policies.

A ``.pt`` checkpoint is one ``torch.save`` of a plain dict::

    {"format": "ca_env-torch-v1",
     "meta": "<the project's checkpoint JSON, as text>",
     "actor": {"0.weight": Tensor, "0.bias": Tensor, "2.weight": ..., ...}}

``actor`` is the state dict of a ``torch.nn.Sequential`` of Linear layers with ``Tanh`` between
them (none after the last): the MLP from the one-hot observation to the 9S action logits. The
file is read with ``torch.load(weights_only=True)``, which admits tensors, dicts and strings and
refuses any pickled code, and is size-checked first; the actor then runs as a numpy MLP
(:class:`~ca_env.policies.learned.RLlibActor`'s forward pass), so evaluation needs no torch
module built from the file. ``make_policy("x.pt")`` loads one (registered in
:data:`ca_env.policies.registry.POLICY_LOADERS`). Needs torch (the ``rl`` extra).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ca_env.core.limits import MemoryBoundError, check_bytes
from ca_env.policies.checkpoint import (
    MAX_JSON_BYTES,
    MAX_WEIGHTS_BYTES,
    CheckpointError,
    check_policy_meta,
    load_torch_weights,
    read_json_text,
)
from ca_env.policies.learned import LearnedPolicy, RLlibActor, mlp_layers

#: the "format" key of a torch-native checkpoint
TORCH_FORMAT = "ca_env-torch-v1"
#: the "algo" key of its meta
TORCH_ALGO = "torch_ppo"


def read_torch_blob(path: str | Path) -> dict[str, Any]:
    """The checked dict of a ``.pt`` checkpoint (format, meta text, tensors), read without
    unpickling code and bounded before torch allocates (see
    :func:`ca_env.policies.checkpoint.load_torch_weights`)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    size = path.stat().st_size
    if size > MAX_WEIGHTS_BYTES:
        raise CheckpointError(f"{path}: larger than {MAX_WEIGHTS_BYTES} bytes")
    try:
        check_bytes(2 * size, f"{path}: checkpoint")
    except MemoryBoundError as err:
        raise CheckpointError(str(err)) from None
    with path.open("rb") as fh:
        blob = load_torch_weights(fh.read(size + 1), str(path))
    if not isinstance(blob, dict) or blob.get("format") != TORCH_FORMAT:
        raise CheckpointError(f"{path}: expected a dict with format {TORCH_FORMAT!r}")
    return blob


def read_torch_checkpoint(path: str | Path) -> tuple[dict[str, Any], RLlibActor]:
    """(meta, numpy actor) of a ``.pt`` checkpoint; anything malformed raises CheckpointError."""
    import torch

    path = Path(path)
    blob = read_torch_blob(path)
    text = blob.get("meta", "")
    if not isinstance(text, str) or len(text) > MAX_JSON_BYTES:
        raise CheckpointError(f"{path}: meta must be JSON text of at most {MAX_JSON_BYTES} bytes")
    meta = read_json_text(text, f"{path}: meta")
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: meta must be a JSON object")
    meta = check_policy_meta(meta, path)
    actor = blob.get("actor")
    if not isinstance(actor, dict) or not all(isinstance(v, torch.Tensor) for v in actor.values()):
        raise CheckpointError(f"{path}: 'actor' must be a dict of tensors")
    layers = mlp_layers({k: v.detach().numpy() for k, v in actor.items()}, "", str(path))
    if not layers:
        raise CheckpointError(f"{path}: the actor has no layers")
    net = RLlibActor(encoder=layers[:-1], head=layers[-1:], activation="tanh")
    net.check_fits(meta, str(path))
    return meta, net


def load_torch_policy(path: str, deterministic: bool | None = None, name: str | None = None) -> LearnedPolicy:
    """A ``.pt`` checkpoint as a :class:`~ca_env.policies.learned.LearnedPolicy`."""
    meta, net = read_torch_checkpoint(path)
    if deterministic is None:
        deterministic = bool(meta.get("deterministic", True))
    return LearnedPolicy(net, meta, deterministic=deterministic, name=name or Path(path).stem)
