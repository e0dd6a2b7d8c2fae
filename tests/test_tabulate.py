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


# ---------------------------------------------------------------- two-state tables (StateTable)


def test_the_two_state_space_is_indexed_by_its_codes():
    from ca_env.core.local import neighbourhood_codes

    space = neighbourhood_space(2)
    assert space.shape == (2 * 4**8, 3, 3)
    np.testing.assert_array_equal(neighbourhood_codes(space, 2), np.arange(len(space)))
    np.testing.assert_array_equal(neighbourhood_codes(neighbourhood_space(), 1), np.arange(3**8))
    assert set(np.unique(space[: 4**8, 1, 1])) == {2} and set(np.unique(space[4**8 :, 1, 1])) == {3}


def test_twentytwo_tabulates_and_its_rule_file_plays_the_same_everywhere():
    from ca_env.policies.table import StateTable
    from ca_env.rulelang import load_rules

    rules = load_rules("twentytwo")
    table = StateTable.from_rules(rules)
    exported = parse_rules(table.to_rules(name="twentytwo-table"), source="twentytwo-table.rules")
    assert exported.num_states == 2 and exported.exclusive and exported.states == rules.states
    windows = neighbourhood_space(2)
    legal = legal_masks_of(windows)
    rng = np.random.default_rng(0)
    want, got = RulePolicy(rules).act(windows, legal, rng), RulePolicy(exported).act(windows, legal, rng)
    np.testing.assert_array_equal(want.moves, got.moves)
    own = windows[:, 1, 1].astype(np.int64) - 2
    np.testing.assert_array_equal(
        np.where(want.new_states >= 0, want.new_states, own),
        np.where(got.new_states >= 0, got.new_states, own),
    )
    assert StateTable.from_rules(exported).entries == table.entries


def test_a_sparse_two_state_table_round_trips_through_its_rule_file():
    """Random entries (legal moves, random new states) -> rule file -> loader -> table again."""
    from ca_env.policies.table import StateTable

    rng = np.random.default_rng(1)
    windows = neighbourhood_space(2)
    legal = legal_masks_of(windows)
    entries = {}
    for code in rng.choice(len(windows), size=400, replace=False).tolist():
        moves = [d for d in range(9) if (int(legal[code]) >> d) & 1]
        move, new = int(rng.choice(moves)), int(rng.integers(2))
        if move or new != code // 4**8:
            entries[code] = (move, new)
    table = StateTable(entries, name="random")
    rules = parse_rules(table.to_rules(), source="random.rules")
    assert rules.exclusive and len(rules.rules) <= len(entries)
    assert StateTable.from_rules(rules).entries == entries
    moves, new = table.lookup(np.array(sorted(entries) + [0, 4**8]))
    assert moves[-2:].tolist() == [0, 0] and new[-2:].tolist() == [0, 1]  # no entry: stay, keep the state


def test_a_stateless_rule_set_tabulates_as_two_states_acting_alike():
    from ca_env.policies.table import StateTable

    table = StateTable.from_rules(parse_rules("rule E: move E\n    ? ? ?\n    . @ .\n    ? # #\n"))
    assert table.entries and all(new == code // 4**8 for code, (_, new) in table.entries.items())
    per_state = [{c % 4**8 for c in table.entries if c // 4**8 == s} for s in (0, 1)]
    assert per_state[0] == per_state[1]


def test_a_state_table_that_never_acts_is_refused():
    from ca_env.policies.table import StateTable

    with pytest.raises(ValueError, match="never moves or changes state"):
        StateTable({}, name="still").to_rules()
    with pytest.raises(ValueError, match="bad table entry"):
        StateTable({2 * 4**8: (0, 1)})
