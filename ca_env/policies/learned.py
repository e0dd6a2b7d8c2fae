"""Learned controllers as policies: an SB3 checkpoint behind the same interface as the rule sets.

A checkpoint is the stable-baselines3 zip written by ``train/`` with a member ``ca_env.json``
that records the algorithm and the env kwargs the network was trained on (observation range,
module states). :class:`LearnedPolicy` re-encodes the executor's neighbourhood categories with
the env's own one-hot encoder (:func:`ca_env.core.observe.one_hot`), so the network sees in
evaluation exactly the inputs it saw in training, and masks illegal moves before it picks one.

``make_policy("path/model.zip")`` loads one (``.zip`` is registered in
:data:`ca_env.policies.registry.POLICY_LOADERS`). Needs the ``rl`` extra (torch, stable-baselines3).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ca_env.core.geometry import MODULE, NUM_ACTIONS
from ca_env.core.limits import MemoryBoundError, check_bytes
from ca_env.core.local import safe_move_masks
from ca_env.policies.base import Decision, Policy
from ca_env.policies.checkpoint import (
    CheckpointError,
    RLlibNetwork,
    Sb3Network,
    read_checkpoint_config,
    read_rllib_checkpoint,
    read_sb3_zip,
)


@dataclass(frozen=True)
class LoadedModel:
    """The parts of an SB3 model a policy uses: its torch policy module and spaces."""

    policy: Any  # an SB3 ActorCriticPolicy (torch.nn.Module) with the checkpoint's weights
    observation_space: Any
    action_space: Any

    def logits(self, obs: np.ndarray) -> np.ndarray:
        """(M, A) float64 action logits for (M, obs_size) float32 observations."""
        import torch

        with torch.no_grad():
            dist = self.policy.get_distribution(torch.as_tensor(obs))
            return dist.distribution.logits.numpy().astype(np.float64)


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0)


def _linear(x: np.ndarray) -> np.ndarray:
    return x


_RLLIB_ACTIVATION: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "tanh": np.tanh,
    "relu": _relu,
    "linear": _linear,
}


def mlp_layers(
    weights: Mapping[str, np.ndarray], prefix: str, where: str
) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """The linear layers ``prefix0``, ``prefix2``, ... of a torch MLP's state as (weight (out, in),
    bias (out,)) float64 pairs, checked to chain (each layer's input is the previous output)."""
    idx = sorted(
        int(k[len(prefix) : -len(".weight")])
        for k in weights
        if k.startswith(prefix) and k.endswith(".weight") and k[len(prefix) : -len(".weight")].isdigit()
    )
    for i in idx:
        for part in ("weight", "bias"):
            array = weights.get(f"{prefix}{i}.{part}")
            if array is not None and (
                not isinstance(array, np.ndarray)
                or array.dtype.kind not in "biuf"
                or not array.flags.c_contiguous
            ):
                raise CheckpointError(f"{where}: {prefix}{i}.{part} is not a plain numeric array")
    try:
        check_bytes(
            sum(8 * np.size(weights[k]) for k in weights if k.startswith(prefix)), f"{where}: the layers"
        )
    except MemoryBoundError as err:
        raise CheckpointError(str(err)) from None
    try:
        layers = tuple(
            (
                np.asarray(weights[f"{prefix}{i}.weight"], np.float64),
                np.asarray(weights[f"{prefix}{i}.bias"], np.float64),
            )
            for i in idx
        )
    except KeyError as err:
        raise CheckpointError(f"{where}: layer without a bias ({err})") from None
    if not all(np.isfinite(w).all() and np.isfinite(b).all() for w, b in layers):
        raise CheckpointError(
            f"{where}: the weights of {prefix.rstrip('.') or 'the actor'} hold NaN or infinite values"
        )
    shapes_ok = all(w.ndim == 2 and b.shape == (w.shape[0],) for w, b in layers)
    if not shapes_ok or any(
        nxt[0].shape[1] != w.shape[0] for (w, _), nxt in zip(layers, layers[1:], strict=False)
    ):
        raise CheckpointError(f"{where}: the layers of {prefix.rstrip('.') or 'the actor'} do not chain")
    return layers


@dataclass(frozen=True)
class RLlibActor:
    """An RLlib PPO module's actor as a numpy forward pass: the actor encoder's MLP (activation
    after every layer), then the policy head's layers (activation between them, none after the
    last), as RLlib's default PPO catalog builds them. Masking is applied by the policy."""

    encoder: tuple[tuple[np.ndarray, np.ndarray], ...]  # (weight (out, in), bias (out,)) per layer
    head: tuple[tuple[np.ndarray, np.ndarray], ...]
    activation: str

    @classmethod
    def from_network(cls, net: RLlibNetwork, where: str) -> RLlibActor:
        encoder = mlp_layers(net.weights, "encoder.actor_encoder.net.mlp.", where)
        head = mlp_layers(net.weights, "pi.net.mlp.", where)
        if not head:
            raise CheckpointError(f"{where}: no policy head (pi.net.mlp.*) in the module's weights")
        if encoder and encoder[-1][0].shape[0] != head[0][0].shape[1]:
            raise CheckpointError(f"{where}: the policy head does not fit the encoder")
        return cls(encoder, head, net.activation)

    def check_fits(self, meta: dict[str, Any], where: str) -> None:
        """Refuse a network whose input and output sizes are not what the checkpoint's
        observation range and module states give."""
        from ca_env.core.observe import num_channels

        radius = int(meta["env_kwargs"]["obs_range"])
        states = int(meta["env_kwargs"].get("num_states", 1))
        obs_size = num_channels(states) * (2 * radius + 1) ** 2
        if self.obs_size != obs_size or self.n_actions != NUM_ACTIONS * states:
            raise CheckpointError(
                f"{where}: the network maps {self.obs_size} inputs to {self.n_actions} actions; obs_range "
                f"{radius} with {states} state(s) needs {obs_size} -> {NUM_ACTIONS * states}"
            )

    @property
    def obs_size(self) -> int:
        return int((self.encoder or self.head)[0][0].shape[1])

    @property
    def n_actions(self) -> int:
        return int(self.head[-1][0].shape[0])

    def logits(self, obs: np.ndarray) -> np.ndarray:
        act = _RLLIB_ACTIVATION[self.activation]
        h = np.asarray(obs, dtype=np.float64)
        for w, b in self.encoder:
            h = act(h @ w.T + b)
        for k, (w, b) in enumerate(self.head):
            h = h @ w.T + b
            if k + 1 < len(self.head):
                h = act(h)
        return h


def _layer_widths(state: dict[str, Any], prefix: str) -> list[int]:
    """Hidden widths of an SB3 MLP branch from its weights (``prefix.0.weight``, ``.2.``, ...)."""
    found = {}
    for key, tensor in state.items():
        if key.startswith(prefix) and key.endswith(".weight"):
            index = key[len(prefix) : -len(".weight")]
            if index.isdigit():
                found[int(index)] = int(tensor.shape[0])
    return [found[i] for i in sorted(found)]


def build_sb3_policy(net: Sb3Network, where: str) -> LoadedModel:
    """The SB3 actor-critic module that ``net`` describes, its weights loaded (no unpickling:
    the class is one of :data:`ca_env.policies.checkpoint.POLICY_CLASSES`, built here)."""
    import importlib

    import numpy as np
    import torch
    from gymnasium import spaces

    klass = getattr(importlib.import_module(net.policy_module), net.policy_class)
    # the dtype only feeds SB3's preprocessing, which casts a Box observation to float anyway
    obs_space = spaces.Box(0.0, 1.0, net.obs_shape, dtype=np.float32)
    act_space: spaces.Discrete = spaces.Discrete(int(net.n_actions))
    state = net.state_dict
    arch = {
        "pi": _layer_widths(state, "mlp_extractor.policy_net."),
        "vf": _layer_widths(state, "mlp_extractor.value_net."),
    }
    try:
        policy = klass(
            obs_space,
            act_space,
            lambda _progress: 0.0,
            net_arch=arch,
            activation_fn=getattr(torch.nn, net.activation),
        )
        policy.load_state_dict(state, strict=True)
    except (RuntimeError, ValueError, TypeError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{where}: weights do not fit a {net.policy_class} ({first[:300]})") from None
    policy.set_training_mode(False)
    return LoadedModel(policy, obs_space, act_space)


class LearnedPolicy(Policy):
    """A trained SB3 actor as a :class:`~ca_env.policies.Policy` (batched over all modules).

    ``deterministic=True`` takes the most probable legal action (tabulates into rules);
    ``False`` samples from the masked action distribution with the executor's rng. With the
    checkpoint's ``shield == "local"`` the moves that fail :func:`ca_env.core.local.local_safety_table` are masked
    too, exactly as they were in training.
    """

    pure = True  # the network's output depends on the neighbourhood alone

    def __init__(
        self,
        model: Any,
        meta: dict[str, Any],
        deterministic: bool = True,
        name: str = "learned",
        stay_margin: float | None = None,
    ) -> None:
        from ca_env.core.observe import num_channels

        self.model = model
        self.meta = meta
        self.name = name
        self.deterministic = bool(deterministic)
        self.radius = int(meta["env_kwargs"]["obs_range"])
        self.num_states = int(meta["env_kwargs"].get("num_states", 1))
        self.initial_state = 0
        self.obs_size = num_channels(self.num_states) * (2 * self.radius + 1) ** 2
        self.num_actions = NUM_ACTIONS * self.num_states
        self.shield = meta.get("shield", "none")
        #: subtracted from the logit of "stay" before the choice (default: the checkpoint's
        #: ``stay_margin``, else 0): a deterministic policy then moves wherever the network's
        #: best move has at least exp(-margin) times the probability of staying
        self.stay_margin = float(meta.get("stay_margin", 0.0) if stay_margin is None else stay_margin)

    @classmethod
    def load(
        cls,
        path: str | Path,
        deterministic: bool | None = None,
        name: str | None = None,
        stay_margin: float | None = None,
    ) -> LearnedPolicy:
        """Load and validate a checkpoint written by ``train/``; a bad one raises CheckpointError.

        ``deterministic=None`` takes the checkpoint's ``deterministic`` key (default True), so a
        checkpoint shipped as a sampled controller is evaluated as one by ``make_policy``."""
        from ca_env.core.observe import num_channels

        path = Path(path)
        meta = read_checkpoint_config(path)
        net = read_sb3_zip(path)  # nothing in the zip is unpickled: it may come from anyone
        radius = int(meta["env_kwargs"]["obs_range"])
        states = int(meta["env_kwargs"].get("num_states", 1))
        obs_size = num_channels(states) * (2 * radius + 1) ** 2
        if net.obs_shape != (obs_size,):
            raise CheckpointError(
                f"{path}: network observes {net.obs_shape}, but obs_range {radius} with {states} "
                f"state(s) gives ({obs_size},): wrong observation range"
            )
        if net.n_actions != NUM_ACTIONS * states:
            actions = net.n_actions if net.n_actions >= 1 else net.action_space_type
            raise CheckpointError(
                f"{path}: network has {actions} actions, expected {NUM_ACTIONS * states} "
                f"(9 moves x {states} state(s))"
            )
        model = build_sb3_policy(net, str(path))
        if deterministic is None:
            deterministic = bool(meta.get("deterministic", True))
        return cls(model, meta, deterministic=deterministic, name=name or path.stem, stay_margin=stay_margin)

    @classmethod
    def load_rllib(
        cls, path: str | Path, deterministic: bool | None = None, name: str | None = None
    ) -> LearnedPolicy:
        """An RLlib checkpoint directory written by ``train/rllib_ppo.py`` (no torch, no Ray, no
        unpickled code: see :func:`ca_env.policies.checkpoint.read_rllib_checkpoint`)."""
        path = Path(path)
        meta, net = read_rllib_checkpoint(path)
        actor = RLlibActor.from_network(net, str(path))
        actor.check_fits(meta, str(path))
        if deterministic is None:
            deterministic = bool(meta.get("deterministic", True))
        return cls(actor, meta, deterministic=deterministic, name=name or path.name)

    def logits(self, neighbourhoods: np.ndarray) -> np.ndarray:
        """(M, 9S) action logits of the network for (M, k, k) categories, k >= 2r+1 (centre-cropped)."""
        from ca_env.core.observe import one_hot

        cats = np.asarray(neighbourhoods)
        r = (cats.shape[1] - 1) // 2
        if r < self.radius:
            raise ValueError(f"policy {self.name} needs neighbourhoods of range {self.radius}, got {r}")
        cats = cats[:, r - self.radius : r + self.radius + 1, r - self.radius : r + self.radius + 1]
        obs = one_hot(cats, self.num_states).reshape(len(cats), -1).astype(np.float32)
        return self.model.logits(obs)

    def act(self, neighbourhoods: np.ndarray, legal: np.ndarray, rng: np.random.Generator) -> Decision:
        m = len(legal)
        if m == 0:
            empty = np.zeros(0, dtype=np.int64)
            return Decision(empty, empty.copy())
        logits = self.logits(neighbourhoods)
        legal = np.asarray(legal, dtype=np.int64)
        if self.shield == "local":
            legal = legal & safe_move_masks(neighbourhoods)
        bits = ((legal[:, None] >> np.arange(NUM_ACTIONS)) & 1).astype(bool)
        allowed = np.tile(bits, (1, self.num_states))  # (M, 9S): a state change is legal with any legal move
        if self.stay_margin:
            logits[:, 0::NUM_ACTIONS] -= self.stay_margin
        masked = np.where(allowed, logits, -np.inf)
        if self.deterministic:
            actions = masked.argmax(axis=1)
        else:  # Gumbel-max: a sample of softmax(masked) from the executor's stream
            actions = (masked + rng.gumbel(size=masked.shape)).argmax(axis=1)
        moves = actions % NUM_ACTIONS
        if self.num_states == 1:
            new_states = np.full(m, -1, dtype=np.int64)
        else:
            centre = np.asarray(neighbourhoods)[:, neighbourhoods.shape[1] // 2, neighbourhoods.shape[2] // 2]
            target = actions // NUM_ACTIONS
            new_states = np.where(target == centre.astype(np.int64) - MODULE, -1, target)
        return Decision(moves.astype(np.int64), new_states.astype(np.int64))
