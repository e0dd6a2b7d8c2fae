"""The one policy interface every controller uses: rule sets, baselines and learned networks.

A policy sees, for a batch of M modules, each module's neighbourhood as cell categories and
its legal moves, and returns a move and (for rule sets with module states) a new state::

    neighbourhoods  (M, 2r+1, 2r+1) uint8   category at [m, dy + r, dx + r]  (row index grows north)
    legal           (M,) int64              9-bit mask, bit d set when direction d is legal
    ->  moves       (M,) int64              direction index 0..8 (0 = stay)
        new_states  (M,) int64              state to take, -1 to keep the current one

Categories are those of :mod:`ca_env.core.geometry` (EMPTY, OBSTACLE, MODULE + state), with
the current module at the centre. How the modules' turns are scheduled is the executor's
business (:mod:`ca_env.policies.runner`), so every policy is evaluated the same way.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from ca_env.core.geometry import NUM_ACTIONS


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
    #: True when act() keeps nothing between calls either, so a decision is a function of the
    #: module's neighbourhood alone: the runner may then remember decisions and ask the policy
    #: only about neighbourhoods it has not seen (a learned network's forward pass shrinks to
    #: the few new windows of a round)
    pure: bool = False

    @abstractmethod
    def act(self, neighbourhoods: np.ndarray, legal: np.ndarray, rng: np.random.Generator) -> Decision:
        """Decide for every module in the batch."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Called when the executor starts a new episode."""


class StayPolicy(Policy):
    """Never moves: the floor of the leaderboard (connected, but goes nowhere)."""

    name = "stay"
    pure = True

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
