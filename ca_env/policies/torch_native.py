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

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from ca_env.core.geometry import NUM_ACTIONS
from ca_env.policies.checkpoint import MAX_WEIGHTS_BYTES, CheckpointError, check_policy_meta
from ca_env.policies.learned import LearnedPolicy, RLlibActor

#: the "format" key of a torch-native checkpoint
TORCH_FORMAT = "ca_env-torch-v1"
#: the "algo" key of its meta
TORCH_ALGO = "torch_ppo"


def read_torch_checkpoint(path: str | Path) -> tuple[dict[str, Any], RLlibActor]:
    """(meta, numpy actor) of a ``.pt`` checkpoint; anything malformed raises CheckpointError."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if path.stat().st_size > MAX_WEIGHTS_BYTES:
        raise CheckpointError(f"{path}: larger than {MAX_WEIGHTS_BYTES} bytes")
    try:
        blob = torch.load(io.BytesIO(path.read_bytes()), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds for a bad or hostile file
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise CheckpointError(f"{path}: not a torch-native checkpoint ({first[:300]})") from None
    if not isinstance(blob, dict) or blob.get("format") != TORCH_FORMAT:
        raise CheckpointError(f"{path}: expected a dict with format {TORCH_FORMAT!r}")
    try:
        meta = json.loads(blob.get("meta", ""))
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: unreadable meta ({err})") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: meta must be a JSON object")
    meta = check_policy_meta(meta, path)
    actor = blob.get("actor")
    if not isinstance(actor, dict) or not all(isinstance(v, torch.Tensor) for v in actor.values()):
        raise CheckpointError(f"{path}: 'actor' must be a dict of tensors")
    idx = sorted(int(k[: -len(".weight")]) for k in actor if k.endswith(".weight") and k[:-7].isdigit())
    try:
        layers = tuple(
            (
                actor[f"{i}.weight"].detach().numpy().astype(np.float64),
                actor[f"{i}.bias"].detach().numpy().astype(np.float64),
            )
            for i in idx
        )
    except KeyError as err:
        raise CheckpointError(f"{path}: layer without a bias ({err})") from None
    if not layers:
        raise CheckpointError(f"{path}: the actor has no layers")
    shapes_ok = all(w.ndim == 2 and b.shape == (w.shape[0],) for w, b in layers)
    if not shapes_ok or any(
        nxt[0].shape[1] != w.shape[0] for (w, _), nxt in zip(layers, layers[1:], strict=False)
    ):
        raise CheckpointError(f"{path}: the actor's layers do not chain")
    net = RLlibActor(encoder=layers[:-1], head=layers[-1:], activation="tanh")
    from ca_env.core.observe import num_channels

    radius = int(meta["env_kwargs"]["obs_range"])
    states = int(meta["env_kwargs"].get("num_states", 1))
    obs_size = num_channels(states) * (2 * radius + 1) ** 2
    if net.obs_size != obs_size or net.n_actions != NUM_ACTIONS * states:
        raise CheckpointError(
            f"{path}: the actor maps {net.obs_size} inputs to {net.n_actions} actions; obs_range "
            f"{radius} with {states} state(s) needs {obs_size} -> {NUM_ACTIONS * states}"
        )
    return meta, net


def load_torch_policy(path: str, deterministic: bool | None = None, name: str | None = None) -> LearnedPolicy:
    """A ``.pt`` checkpoint as a :class:`~ca_env.policies.learned.LearnedPolicy`."""
    meta, net = read_torch_checkpoint(path)
    if deterministic is None:
        deterministic = bool(meta.get("deterministic", True))
    return LearnedPolicy(net, meta, deterministic=deterministic, name=name or Path(path).stem)
