"""Learned controllers as policies: an SB3 checkpoint behind the same interface as the rule sets.

A checkpoint is the stable-baselines3 zip written by ``train/`` with a member ``ca_env.json``
that records the algorithm and the env kwargs the network was trained on (observation range,
module states). :class:`LearnedPolicy` re-encodes the executor's neighbourhood categories with
the env's own one-hot encoder (:func:`ca_env.envs.observe.one_hot`), so the network sees in
evaluation exactly the inputs it saw in training, and masks illegal moves before it picks one.

``make_policy("path/model.zip")`` loads one (``.zip`` is registered in
:data:`ca_env.policies.POLICY_LOADERS`). Needs the ``rl`` extra (torch, stable-baselines3).
"""

from __future__ import annotations

import functools
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ca_env.core.geometry import DIRECTIONS, MODULE, NUM_ACTIONS
from ca_env.policies import Decision, Policy

#: name of the JSON member inside the SB3 zip
CONFIG_MEMBER = "ca_env.json"
#: value of its "format" key
CHECKPOINT_FORMAT = "ca_env-learned-v1"
#: algorithm name in the JSON -> (module, class)
ALGORITHMS = {
    "ppo": ("stable_baselines3", "PPO"),
    "maskable_ppo": ("sb3_contrib", "MaskablePPO"),
}


#: values of the config key "shield"
SHIELDS = ("none", "local")


@functools.lru_cache(maxsize=1)
def local_safety_table() -> np.ndarray:
    """(3**8,) int64 9-bit masks, in :func:`ca_env.tabulate.neighbourhood_space` order: bit d set
    when moving the centre module in direction d leaves every module of the 3x3 window (the mover
    at its destination included) face-connected *inside the window*.

    Such a move can never split a connected robot: any path through the vacated cell enters and
    leaves through window cells, which stay connected. It is a sufficient test, not a necessary
    one (it forbids some moves that are safe because of a path outside the window).
    """
    from ca_env.tabulate import neighbourhood_space

    windows = neighbourhood_space() >= MODULE  # (K, 3, 3) occupancy, row = dy + 1
    masks = np.ones(len(windows), dtype=np.int64)  # staying is always safe
    for d in range(1, NUM_ACTIONS):
        dx, dy = DIRECTIONS[d]
        occ = windows.copy()
        occ[:, 1, 1] = False
        occ[:, 1 + dy, 1 + dx] = True
        reach = np.zeros_like(occ)
        reach[:, 1 + dy, 1 + dx] = True  # flood from the mover's destination
        for _ in range(8):
            grown = reach.copy()
            grown[:, 1:, :] |= reach[:, :-1, :]
            grown[:, :-1, :] |= reach[:, 1:, :]
            grown[:, :, 1:] |= reach[:, :, :-1]
            grown[:, :, :-1] |= reach[:, :, 1:]
            reach = grown & occ
        connected = (reach == occ).all(axis=(1, 2))
        masks |= connected.astype(np.int64) << d
    return masks


def safe_move_masks(neighbourhoods: np.ndarray) -> np.ndarray:
    """(M,) 9-bit masks of the moves that pass :func:`local_safety_table` for (M, k, k) categories."""
    cats = np.asarray(neighbourhoods)
    r = (cats.shape[1] - 1) // 2
    code = np.zeros(len(cats), dtype=np.int64)
    for row in range(3):
        for col in range(3):
            if (row, col) != (1, 1):
                code = code * 3 + np.minimum(cats[:, r - 1 + row, r - 1 + col], MODULE)
    return local_safety_table()[code]


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: names the file and what is wrong."""


def read_checkpoint_config(path: str | Path) -> dict[str, Any]:
    """The ``ca_env.json`` of a checkpoint, checked for the keys a policy needs."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"{path}: not a zip archive (an SB3 checkpoint is a .zip written by model.save)"
        )
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            if CONFIG_MEMBER not in names:
                raise CheckpointError(
                    f"{path}: no {CONFIG_MEMBER} inside (missing config; save it with train/common.save_checkpoint)"
                )
            if "data" not in names or "policy.pth" not in names:
                raise CheckpointError(f"{path}: not an SB3 checkpoint (no 'data' / 'policy.pth' member)")
            meta = json.loads(archive.read(CONFIG_MEMBER).decode("utf-8"))
    except (zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path}: unreadable checkpoint ({err})") from None
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path}: {CONFIG_MEMBER} has format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}"
        )
    if meta.get("algo") not in ALGORITHMS:
        raise CheckpointError(
            f"{path}: unknown algorithm {meta.get('algo')!r} (one of {', '.join(ALGORITHMS)})"
        )
    kwargs = meta.get("env_kwargs")
    if (
        not isinstance(kwargs, dict)
        or not isinstance(kwargs.get("obs_range"), int)
        or kwargs["obs_range"] < 1
    ):
        raise CheckpointError(f"{path}: {CONFIG_MEMBER} lacks an integer env_kwargs.obs_range >= 1")
    if not isinstance(kwargs.get("num_states", 1), int) or kwargs.get("num_states", 1) < 1:
        raise CheckpointError(f"{path}: env_kwargs.num_states must be an integer >= 1")
    if not isinstance(meta.get("deterministic", True), bool):
        raise CheckpointError(
            f"{path}: deterministic must be true or false, got {meta.get('deterministic')!r}"
        )
    if not isinstance(meta.get("stay_margin", 0.0), int | float):
        raise CheckpointError(f"{path}: stay_margin must be a number, got {meta.get('stay_margin')!r}")
    if meta.get("shield", "none") not in SHIELDS:
        raise CheckpointError(f"{path}: unknown shield {meta.get('shield')!r} (one of {', '.join(SHIELDS)})")
    return meta


class LearnedPolicy(Policy):
    """A trained SB3 actor as a :class:`~ca_env.policies.Policy` (batched over all modules).

    ``deterministic=True`` takes the most probable legal action (tabulates into rules);
    ``False`` samples from the masked action distribution with the executor's rng. With the
    checkpoint's ``shield == "local"`` the moves that fail :func:`local_safety_table` are masked
    too, exactly as they were in training.
    """

    def __init__(
        self,
        model: Any,
        meta: dict[str, Any],
        deterministic: bool = True,
        name: str = "learned",
        stay_margin: float | None = None,
    ) -> None:
        from ca_env.envs.observe import num_channels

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

        from ca_env.envs.observe import one_hot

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


def load_learned_policy(path: str | Path) -> LearnedPolicy:
    """The ``POLICY_LOADERS[".zip"]`` entry: the policy as the checkpoint says to run it."""
    return LearnedPolicy.load(path)
