"""A rule set as a policy: the paper's controllers behind the interface every policy shares."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ca_env.policies.base import Decision, Policy
from ca_env.rulelang import RuleSet, load_rules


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
