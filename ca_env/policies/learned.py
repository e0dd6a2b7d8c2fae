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

from pathlib import Path
from typing import Any

import numpy as np

from ca_env.core.geometry import MODULE, NUM_ACTIONS
from ca_env.core.local import safe_move_masks
from ca_env.policies.base import Decision, Policy
from ca_env.policies.checkpoint import ALGORITHMS, CheckpointError, read_checkpoint_config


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
        import importlib

        from gymnasium import spaces

        path = Path(path)
        meta = read_checkpoint_config(path)
        module, klass = ALGORITHMS[meta["algo"]]
        algo = getattr(importlib.import_module(module), klass)
        try:
            model = algo.load(path, device="cpu")
        except Exception as err:  # SB3 raises many kinds on a damaged archive
            raise CheckpointError(
                f"{path}: SB3 could not load it as {klass} ({type(err).__name__}: {err})"
            ) from None
        if deterministic is None:
            deterministic = bool(meta.get("deterministic", True))
        policy = cls(
            model, meta, deterministic=deterministic, name=name or path.stem, stay_margin=stay_margin
        )
        obs_space, act_space = model.observation_space, model.action_space
        if not isinstance(obs_space, spaces.Box) or obs_space.shape != (policy.obs_size,):
            raise CheckpointError(
                f"{path}: network observes {getattr(obs_space, 'shape', obs_space)}, but obs_range "
                f"{policy.radius} with {policy.num_states} state(s) gives ({policy.obs_size},): wrong observation range"
            )
        if not isinstance(act_space, spaces.Discrete) or int(act_space.n) != policy.num_actions:
            raise CheckpointError(
                f"{path}: network has {getattr(act_space, 'n', act_space)} actions, expected "
                f"{policy.num_actions} (9 moves x {policy.num_states} state(s))"
            )
        return policy

    def logits(self, neighbourhoods: np.ndarray) -> np.ndarray:
        """(M, 9S) action logits of the network for (M, k, k) categories, k >= 2r+1 (centre-cropped)."""
        import torch

        from ca_env.core.observe import one_hot

        cats = np.asarray(neighbourhoods)
        r = (cats.shape[1] - 1) // 2
        if r < self.radius:
            raise ValueError(f"policy {self.name} needs neighbourhoods of range {self.radius}, got {r}")
        cats = cats[:, r - self.radius : r + self.radius + 1, r - self.radius : r + self.radius + 1]
        obs = one_hot(cats, self.num_states).reshape(len(cats), -1).astype(np.float32)
        with torch.no_grad():
            dist = self.model.policy.get_distribution(torch.as_tensor(obs))
            return dist.distribution.logits.numpy().astype(np.float64)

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
