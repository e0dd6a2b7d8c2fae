"""Rule-set switching (the paper's stated next step): each module picks the 8- or the 22-rule
behaviour from its own surroundings, at its own turn.

A module takes the **8-rule** behaviour only on flat open ground: its 5x5 window (the 8-rule
set's reach, radius 2; the module itself included) holds no active module, no *settled* module
(state 2), no obstacle at or above its own level (dy >= 0) and no edge of terrain (no row of the
window part obstacle, part not: a flat floor below never counts; a bump, step, pit or wall top
does). Anywhere else it takes the **22-rule** behaviour, and its first 22-rule decision leaves
it active or settled for good, even when it does not move. So the 22-rule mode spreads from the
first module that sees an obstacle through the whole robot within a few rounds, and never
leaves a module again (after a wall the robot stays tall: the 8-rule set is never safe again).

Why the mode must not come back. The earlier switcher let each module choose afresh: a module
out of view of walkers took 8-rule moves next to 22-rule structure. On the benchmark's 10x5
mixed course that livelocked (walkers circling a block lifted one row off the ground: 2 of 3
seeds), on bumps of height 3 the mix deadlocked (3 of 3), and on 5 stacked layers over bumps,
layers that went back to the slower 8-rule behaviour drifted apart from the others in x and
the robot split (2 of 3; layers touch only through overlapping cells).

Walkers caught in transit. When the mode arrives, 8-rule walkers on top of the robot are frozen
as structure; 22-rule walkers then rest behind such a lone module (R1) and build a new row, and
the robot stays a row taller and slower. So a structure module alone on top (held from below
only, no obstacle in its 3x3) turns active, and a walker does not rest against one
(:meth:`SwitchingPolicy.lone_top`). Where a walker leans on it, it cannot, and the row may
still grow (10x5 mixed, seed 2 of the benchmark: 586 rounds against ~500).

Why it cannot split. The 22-rule set keeps an invariant (``tests/test_twentytwo.py`` proves it
rule by rule): the inactive modules (states 0 and 2) form one face-connected piece and every
active module touches one. An 8-rule move is made only when it keeps the invariant too: no
active module is in the 5x5 (so none loses its support), and the mover's inactive face
neighbours and its target stay joined through inactive cells of its 3x3 ring after the move (a
local simple-point test, a 9 x 256 lookup table); a change of state 0 -> 2 changes nothing the
invariant sees; a lone module on top that turns active leaves the structure whole, still touches
it, and every active module beside it has another hold. Every step of any sequential schedule
keeps it, so a 2D robot never splits, whatever the course (``tests/test_switching.py`` checks it
round by round). Stacked layers are not covered: the argument is per layer, and layers that
move at different speeds drift apart (the 22-rule set alone splits 4x3x3 robots so, by chance).

This is a Python policy (run it with ``ca_env.policies.runner.PolicyRunner``), not a rule file: "no
active or settled module, no raised obstacle and no terrain edge in 5x5" and the ring test have
no one-symbol test in the rule language. ``act`` is vectorized over the batch (no loop over
modules).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ca_env.core.geometry import DIRECTIONS, MODULE, OBSTACLE
from ca_env.policies.base import Decision, Policy
from ca_env.policies.rulesets import RulePolicy
from ca_env.rulelang import load_rules

INACTIVE = MODULE  # state 0: structure that has only known the 8-rule behaviour
ACTIVE = MODULE + 1  # state 1: in transit under the 22-rule set
SETTLED = MODULE + 2  # state 2: structure that has been through a 22-rule decision
#: the 8 cells round a module, N clockwise, as (dx, dy); consecutive ones touch by a face
RING = ((0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1))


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
    """Per module: 8-rule set on flat open ground, 22-rule set once anything else is in view,
    and for good; 8-rule moves only where they keep the 22-rule set's no-split invariant.

    A module takes the 22-rule behaviour when its 5x5 holds an active or settled module (itself
    included), an obstacle at or above its own level, or an edge of terrain (a row part obstacle,
    part not: bumps, steps, pits, wall tops). Its first 22-rule decision makes it *settled*
    (state 2) even when it does not move, so the 22-rule mode spreads through the robot within
    a few rounds and never leaves it: the two sets never work on one robot for long (mixed, they
    livelock round a lifted block, deadlock on bumps, and stacked layers drift apart at their two
    speeds). On flat open ground, far from all of it, every module stays with the 8-rule set.
    A lone module on top of the structure turns active (see the module docstring).
    """

    name = "switch"
    radius = 2
    initial_state = 0
    num_states = 3
    pure = True  # act reads only its arguments: PolicyRunner may remember decisions

    def __init__(self) -> None:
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
        return walkers.any(axis=(1, 2)) | raised | self.rough_ground(neighbourhoods)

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

    def lone_top(self, neighbourhoods: np.ndarray, dx: int) -> np.ndarray:
        """(M,) bool: the structure module at (dx, 0) sits on top, held from below only: north,
        east and west of it is no module, or an active one with another hold in view; and no
        obstacle is in its 3x3. It may turn active and keep the invariant."""
        _, r = self._window(neighbourhoods)
        c = r + dx
        side = neighbourhoods.shape[1]

        def structure(x: int, y: int) -> np.ndarray:
            if not (0 <= c + x < side and 0 <= r + y < side):
                return np.zeros(len(neighbourhoods), dtype=np.bool_)  # out of view: no hold known
            v = neighbourhoods[:, r + y, c + x]
            return (v == INACTIVE) | (v == SETTLED)

        free = structure(0, 0) & structure(0, -1)
        for x, y in ((0, 1), (1, 0), (-1, 0)):  # north, east, west of it
            v = neighbourhoods[:, r + y, c + x]
            holds = [
                structure(x + hx, y + hy)
                for hx, hy in ((0, 1), (1, 0), (0, -1), (-1, 0))
                if (x + hx, y + hy) != (0, 0)
            ]
            free &= (v < MODULE) | ((v == ACTIVE) & np.logical_or.reduce(holds))
        return free & ~(neighbourhoods[:, r - 1 : r + 2, c - 1 : c + 2] == OBSTACLE).any(axis=(1, 2))

    def act(self, neighbourhoods: np.ndarray, legal: np.ndarray, rng: np.random.Generator) -> Decision:
        take22 = self.uses_twentytwo(neighbourhoods)
        # the 8-rule set knows one module category, the 22-rule set two (settled is inactive)
        is_module = neighbourhoods >= MODULE
        d8 = self.eight.act(np.where(is_module, np.uint8(MODULE), neighbourhoods), legal, rng)
        as22 = np.where(neighbourhoods == SETTLED, np.uint8(INACTIVE), neighbourhoods)
        d22 = self.twentytwo.act(as22, legal, rng)
        take8 = ~take22 & (d8.moves != 0) & self.safe_eight_move(neighbourhoods, d8.moves)
        moves = np.where(take8, d8.moves, np.where(take22, d22.moves, 0))
        # a 22-rule decision leaves the module active or settled: never state 0 again
        _, r = self._window(neighbourhoods)
        centre = neighbourhoods[:, r, r]
        states22 = np.where(d22.new_states == 0, SETTLED - MODULE, d22.new_states)
        first = take22 & (states22 < 0) & (centre == INACTIVE)
        states22 = np.where(first, SETTLED - MODULE, states22)
        # a lone module on top of the structure (8-rule walker caught in transit) wakes up, and a
        # walker does not rest against one: resting there would start a new row on top
        wake = take22 & (moves == 0) & (states22 != ACTIVE - MODULE) & self.lone_top(neighbourhoods, 0)
        states22 = np.where(wake, ACTIVE - MODULE, states22)
        hold = take22 & (centre == ACTIVE) & (d22.new_states == 0) & self.lone_top(neighbourhoods, -1)
        states22 = np.where(hold, -1, states22)
        states = np.where(take22, states22, -1)
        n8 = len(self.eight.rules.rule_names)
        assert d8.rules is not None and d22.rules is not None  # rule-set decisions name their rules
        rules = np.where(take8, d8.rules, np.where(take22 & ~hold & (d22.rules >= 0), d22.rules + n8, -1))
        return Decision(moves.astype(np.int64), states.astype(np.int64), rules.astype(np.int64))
