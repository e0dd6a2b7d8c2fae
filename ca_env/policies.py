"""The one policy interface every controller uses: rule sets, baselines and learned networks.

A policy sees, for a batch of M modules, each module's neighbourhood as cell categories and
its legal moves, and returns a move and (for rule sets with module states) a new state::

    neighbourhoods  (M, 2r+1, 2r+1) uint8   category at [m, dy + r, dx + r]  (row index grows north)
    legal           (M,) int64              9-bit mask, bit d set when direction d is legal
    ->  moves       (M,) int64              direction index 0..8 (0 = stay)
        new_states  (M,) int64              state to take, -1 to keep the current one

Categories are those of :mod:`ca_env.core.geometry` (EMPTY, OBSTACLE, MODULE + state), with
the current module at the centre. How the modules' turns are scheduled is the executor's
business (:mod:`ca_env.executor`), so every policy is evaluated the same way.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ca_env.core.geometry import NUM_ACTIONS
from ca_env.rulelang import RuleSet, load_rules


@dataclass(frozen=True)
class Decision:
    moves: np.ndarray  # (M,) int64 direction index
    new_states: np.ndarray  # (M,) int64, -1 keeps the state
    rules: np.ndarray | None = None  # (M,) int64 index of the rule that fired (-1 none), rule sets only


class Policy(ABC):
    """Maps a batch of module neighbourhoods to moves."""

    #: name shown on the leaderboard
    name: str = "policy"
    #: Chebyshev range of the neighbourhood the policy reads
    radius: int = 1
    #: module states the policy uses (1 = stateless) and the state modules start in
    num_states: int = 1
    initial_state: int = 0
    #: True when act() ignores its rng (the same input always gives the same output)
    deterministic: bool = True

    @abstractmethod
    def act(self, neighbourhoods: np.ndarray, legal: np.ndarray, rng: np.random.Generator) -> Decision:
        """Decide for every module in the batch."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Called when the executor starts a new episode."""


class RulePolicy(Policy):
    """A rule set as a policy: the first rule whose pattern matches gives the move."""

    def __init__(self, rules: RuleSet | str | Path) -> None:
        self.rules = rules if isinstance(rules, RuleSet) else load_rules(rules)
        self.name = self.rules.name
        self.radius = max(self.rules.radius_x, self.rules.radius_y)
        self.num_states = self.rules.num_states
        self.initial_state = self.rules.initial_state

    def act(self, neighbourhoods: np.ndarray, legal: np.ndarray, rng: np.random.Generator) -> Decision:
        rs = self.rules
        r = (neighbourhoods.shape[1] - 1) // 2
        if r < self.radius:
            raise ValueError(f"rule set {rs.name} needs neighbourhoods of range {self.radius}, got {r}")
        window = neighbourhoods[
            :, r - rs.radius_y : r + rs.radius_y + 1, r - rs.radius_x : r + rs.radius_x + 1
        ]
        flat = window.reshape(len(window), -1).astype(np.int64)
        weights = np.uint64(1) << np.arange(flat.shape[1], dtype=np.uint64)
        bits = np.stack(
            [((flat == c) * weights).sum(axis=1, dtype=np.uint64) for c in range(rs.num_categories)], axis=1
        )  # (M, C)
        fires = ((bits[:, None, :] & rs.forbid[None, :, :]) == 0).all(axis=2)  # (M, K)
        any_fire = fires.any(axis=1)
        first = np.where(any_fire, fires.argmax(axis=1), -1)
        moves = np.where(any_fire, rs.moves[first], 0)
        new_states = np.where(any_fire, rs.set_states[first], -1)
        return Decision(moves.astype(np.int64), new_states.astype(np.int64), first.astype(np.int64))


class StayPolicy(Policy):
    """Never moves: the floor of the leaderboard (connected, but goes nowhere)."""

    name = "stay"

    def act(self, neighbourhoods: np.ndarray, legal: np.ndarray, rng: np.random.Generator) -> Decision:
        m = len(legal)
        return Decision(np.zeros(m, dtype=np.int64), np.full(m, -1, dtype=np.int64))


class RandomLegalPolicy(Policy):
    """Picks uniformly among the legal moves, staying included."""

    name = "random"
    deterministic = False

    def act(self, neighbourhoods: np.ndarray, legal: np.ndarray, rng: np.random.Generator) -> Decision:
        bits = (legal[:, None] >> np.arange(NUM_ACTIONS)) & 1  # (M, 9)
        scores = rng.random(bits.shape) * bits  # legal moves get a random score, illegal 0
        scores[:, 0] = np.maximum(scores[:, 0], 1e-12)  # stay is always legal
        moves = scores.argmax(axis=1)
        return Decision(moves.astype(np.int64), np.full(len(legal), -1, dtype=np.int64))


def make_policy(spec: str) -> Policy:
    """A policy from a name (``five``, ``eight``, ``twentytwo``, ``stay``, ``random``) or a
    rule-file path. Learned checkpoints register further loaders in ``POLICY_LOADERS``."""
    if spec == "stay":
        return StayPolicy()
    if spec == "random":
        return RandomLegalPolicy()
    for suffix, loader in POLICY_LOADERS.items():
        if spec.endswith(suffix):
            return loader(spec)
    return RulePolicy(spec)


#: file suffix -> loader, for policies stored in files other than ``.rules`` (checkpoints)
POLICY_LOADERS: dict[str, object] = {}


def _load_learned(path: str) -> Policy:
    """Learned checkpoints (``train/``): imported on first use, torch is an optional extra."""
    from ca_env.learned import load_learned_policy

    return load_learned_policy(path)


POLICY_LOADERS[".zip"] = _load_learned
