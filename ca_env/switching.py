"""Rule-set switching (the paper's stated next step): each module picks the 8- or the 22-rule
behaviour from its own surroundings, at its own turn.

A module takes the **8-rule** behaviour only on open ground: its 5x5 window (the 8-rule set's
reach, radius 2; the module itself included) holds no active module, no *settled* module (one
that came to rest by a 22-rule move: state 2, with ``memory=True``) and no obstacle at or above
its own level (dy >= 0; the floor below never counts). Anywhere else it takes the **22-rule**
behaviour; a 22-rule rest sets state 2 instead of 0, so 8-rule moves never rework what the
22-rule set built (on towers and hanging columns they deadlock or split). 8-rule moves keep the
mover inactive (structure).

Why it cannot split. The 22-rule set keeps an invariant (``tests/test_twentytwo.py`` proves it
rule by rule): the inactive modules (states 0 and 2) form one face-connected piece and every
active module touches one. An 8-rule move is made only when it keeps the invariant too: no
active module is in the 5x5 (so none loses its support), and the mover's inactive face
neighbours and its target stay joined through inactive cells of its 3x3 ring after the move (a
local simple-point test, a 9 x 256 lookup table). When no 8-rule move passes, an open-ground
module takes the 22-rule decision if an edge of terrain is in its 5x5 (``fallback="rough"``, the
default: this breaks the 8-rule set's deadlocks on bumps and wall tops), always
(``"twentytwo"``: then the 22-rule set takes over almost at once, <1% 8-rule moves) or never
(``"stay"``). Every step of any sequential schedule keeps the invariant, so the
robot never splits, whatever the course (``tests/test_switching.py`` checks it round by round).
The old switcher, without the test and the settled state, split 3 of 16 runs on the mixed course.

This is a Python policy (run it with ``ca_env.executor.PolicyRunner``), not a rule file: "no
active or settled module and no raised obstacle in 5x5" and the ring test have no one-symbol
test in the rule language. ``act`` is vectorized over the batch (no loop over modules).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ca_env.core.geometry import DIRECTIONS, MODULE, OBSTACLE
from ca_env.policies import Decision, Policy, RulePolicy
from ca_env.rulelang import load_rules

INACTIVE = MODULE  # state 0: structure that has not been through a 22-rule move
ACTIVE = MODULE + 1  # state 1: in transit under the 22-rule set
SETTLED = MODULE + 2  # state 2 (memory=True): structure laid down by the 22-rule set
#: the 8 cells round a module, N clockwise, as (dx, dy); consecutive ones touch by a face
RING = ((0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1))
FALLBACKS = ("rough", "stay", "twentytwo")


def _ring_index(dx: int, dy: int) -> int:
    return RING.index((dx, dy))


def simple_move_table() -> np.ndarray:
    """(9, 256) bool: ``table[d, ring]`` is True when an inactive module whose inactive 3x3 ring
    is the bit mask ``ring`` (bit k = RING[k]) may move in direction d and keep the inactive
    modules one piece: its former inactive face neighbours and its target all lie in one
    component of the ring after the move."""
    table = np.zeros((len(DIRECTIONS), 256), dtype=np.bool_)
    for d in range(1, len(DIRECTIONS)):
        q = _ring_index(int(DIRECTIONS[d, 0]), int(DIRECTIONS[d, 1]))
        for ring in range(256):
            if ring >> q & 1:
                continue  # target occupied: never a legal move
            after = ring | (1 << q)
            needed = {k for k in (0, 2, 4, 6) if ring >> k & 1} | {q}
            seen, stack = {q}, [q]
            while stack:
                k = stack.pop()
                for j in ((k + 1) % 8, (k - 1) % 8):
                    if after >> j & 1 and j not in seen:
                        seen.add(j)
                        stack.append(j)
            table[d, ring] = needed <= seen
    return table


_RING_ROWS = np.array([1 + dy for _, dy in RING])  # row index grows north, centre (1, 1)
_RING_COLS = np.array([1 + dx for dx, _ in RING])
_RING_WEIGHTS = (1 << np.arange(8)).astype(np.int64)


@dataclass(frozen=True)
class SwitchRuleNames:
    """What PolicyRunner reads to count moves per rule: 8-rule rules first, then 22-rule ones."""

    rule_names: tuple[str, ...]


class SwitchingPolicy(Policy):
    """Per module: 8-rule set on open ground, 22-rule set near raised obstacles, walkers or
    22-built structure; 8-rule moves only where they keep the 22-rule set's no-split invariant.

    ``memory=True`` (default) gives modules a third state, *settled*: an inactive module that
    came to rest by a 22-rule move. Settled modules and their 5x5 take the 22-rule behaviour,
    so 8-rule moves never rework what the 22-rule set built (that is where they deadlock).
    ``fallback`` says when an open-ground module with no safe 8-rule move takes the 22-rule
    decision: with a terrain edge in view (``"rough"``), always (``"twentytwo"``), never (``"stay"``).
    """

    name = "switch"
    radius = 2
    initial_state = 0

    def __init__(self, memory: bool = True, fallback: str = "rough") -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"SwitchingPolicy fallback {fallback!r}: not one of {', '.join(FALLBACKS)}")
        self.memory = memory
        self.fallback = fallback
        self.num_states = 3 if memory else 2
        self.eight = RulePolicy(load_rules("eight"))
        self.twentytwo = RulePolicy(load_rules("twentytwo"))
        self.safe_table = simple_move_table()
        # executed decisions per rule, counted by PolicyRunner (``rule_counts``, summaries)
        self.rules = SwitchRuleNames(
            tuple(f"8:{n}" for n in self.eight.rules.rule_names)
            + tuple(f"22:{n}" for n in self.twentytwo.rules.rule_names)
        )

    @staticmethod
    def _window(neighbourhoods: np.ndarray) -> tuple[np.ndarray, int]:
        if neighbourhoods.ndim != 3 or neighbourhoods.shape[1] != neighbourhoods.shape[2]:
            raise ValueError(
                f"SwitchingPolicy needs (M, 2r+1, 2r+1) neighbourhoods, got {neighbourhoods.shape}"
            )
        r = (neighbourhoods.shape[1] - 1) // 2
        if r < 2:
            raise ValueError(f"SwitchingPolicy needs neighbourhoods of range 2, got {r}")
        return neighbourhoods[:, r - 2 : r + 3, r - 2 : r + 3], r

    def uses_twentytwo(self, neighbourhoods: np.ndarray) -> np.ndarray:
        """(M,) bool: which modules take the 22-rule behaviour (the rest: the 8-rule one)."""
        win, _ = self._window(neighbourhoods)
        walkers = (win == ACTIVE) | (win == SETTLED)  # the centre module included
        raised = (win[:, 2:, :] == OBSTACLE).any(axis=(1, 2))  # rows dy = 0..+2
        return walkers.any(axis=(1, 2)) | raised

    def rough_ground(self, neighbourhoods: np.ndarray) -> np.ndarray:
        """(M,) bool: some row of the 5x5 is part obstacle, part not (an edge of a bump, step,
        pit or wall top is in view, not just a floor or plateau)."""
        win, _ = self._window(neighbourhoods)
        solid = win == OBSTACLE
        return (solid.any(axis=2) & ~solid.all(axis=2)).any(axis=1)

    def safe_eight_move(self, neighbourhoods: np.ndarray, moves: np.ndarray) -> np.ndarray:
        """(M,) bool: does moving the (inactive) centre module by ``moves`` keep the inactive
        modules one piece? True for 'stay'. (No active module may be near: the caller's job.)"""
        _, r = self._window(neighbourhoods)
        ring = neighbourhoods[:, r - 1 + _RING_ROWS, r - 1 + _RING_COLS]  # (M, 8)
        mask = ((ring == INACTIVE) | (ring == SETTLED)).astype(np.int64) @ _RING_WEIGHTS
        return (moves == 0) | self.safe_table[moves, mask]

    def act(self, neighbourhoods: np.ndarray, legal: np.ndarray, rng: np.random.Generator) -> Decision:
        use22 = self.uses_twentytwo(neighbourhoods)
        # the 8-rule set knows one module category, the 22-rule set two (settled is inactive)
        is_module = neighbourhoods >= MODULE
        d8 = self.eight.act(np.where(is_module, np.uint8(MODULE), neighbourhoods), legal, rng)
        as22 = np.where(neighbourhoods == SETTLED, np.uint8(INACTIVE), neighbourhoods)
        d22 = self.twentytwo.act(as22, legal, rng)
        take8 = ~use22 & (d8.moves != 0) & self.safe_eight_move(neighbourhoods, d8.moves)
        if self.fallback == "twentytwo":
            take22 = ~take8
        elif self.fallback == "rough":
            take22 = (use22 | self.rough_ground(neighbourhoods)) & ~take8
        else:
            take22 = use22 & ~take8
        moves = np.where(take8, d8.moves, np.where(take22, d22.moves, 0))
        rest = SETTLED - MODULE if self.memory else 0
        states22 = np.where(d22.new_states == 0, rest, d22.new_states)
        states = np.where(take22, states22, -1)
        n8 = len(self.eight.rules.rule_names)
        rules = np.where(take8, d8.rules, np.where(take22 & (d22.rules >= 0), d22.rules + n8, -1))
        return Decision(moves.astype(np.int64), states.astype(np.int64), rules.astype(np.int64))
