"""Tabulated 3x3 policies and their export to the rule language."""

from __future__ import annotations

import numpy as np
import pytest

from ca_env.policies import Decision, Policy, RulePolicy
from ca_env.policies.table import LookupTablePolicy, legal_masks_of, neighbourhood_space
from ca_env.rulelang import parse_rules


class _PreferEast(Policy):
    """A hand-made 3x3 policy: the first legal of E, NE, SE, N, S; stay under a module to the NE."""

    name = "prefer-east"

    def act(self, neighbourhoods, legal, rng):
        moves = np.zeros(len(legal), dtype=np.int64)
        for d in (5, 1, 4, 2, 3):  # reversed preference, so the first legal one wins
            moves = np.where((legal >> d) & 1, d, moves)
        moves = np.where(neighbourhoods[:, 2, 2] >= 2, 0, moves)
        return Decision(moves, np.full(len(legal), -1, dtype=np.int64))


def test_exported_rules_load_and_agree_with_the_table_everywhere():
    table = LookupTablePolicy.from_policy(_PreferEast())
    rules = parse_rules(table.to_rules(name="prefer-east"), source="prefer-east.rules")
    assert rules.exclusive and 0 < len(rules.rules) < 100  # merged, not one rule per input
    windows = neighbourhood_space()
    legal = legal_masks_of(windows)
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(
        table.act(windows, legal, rng).moves, RulePolicy(rules).act(windows, legal, rng).moves
    )
    np.testing.assert_array_equal(
        table.act(windows, legal, rng).moves, _PreferEast().act(windows, legal, rng).moves
    )


def test_a_table_that_never_moves_is_refused_by_name():
    table = LookupTablePolicy(np.zeros(3**8, dtype=np.int64), name="frozen")
    with pytest.raises(ValueError, match="frozen never moves"):
        table.to_rules()


def test_a_table_of_the_wrong_size_is_refused():
    with pytest.raises(ValueError, match="6561 entries"):
        LookupTablePolicy(np.zeros(10, dtype=np.int64))
