"""The result of an exploration: the reachable graph (or the part explored before the bound).

Filled by the Python reference search (:mod:`.explore`) and by the compiled one
(:mod:`.compiled`) alike, so it lives apart from both.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from ca_env.core.terrain import Terrain
from ca_env.core.world import Shape
from ca_env.rulelang import RuleSet


@dataclass
class Exploration:
    """The reachable graph (or the part explored before the bound) and what was found in it."""

    rules: RuleSet
    shape: Shape
    terrain: Terrain
    scheduler: str
    # The reference search fills these with Python lists and ``array``s, the compiled one with
    # numpy arrays (and ``keys`` converts its packed rows to the reference's keys on access).
    keys: Sequence[int]  # state index -> packed key
    parent: Sequence[int]  # state index -> BFS parent (-1 for the start)
    via_cell: Sequence[int]  # frame bit of the acting module in the parent's frame
    via_rule: Sequence[int]  # rule index fired, or IDLE
    edge_src: Sequence[int]
    edge_dst: Sequence[int]
    edge_dx: Sequence[int]  # x displacement of the move (sum of module x changes)
    split_states: Sequence[int]  # states reached in several pieces (not expanded), BFS order
    deadlock_states: Sequence[int]  # states where no rule applies (round boundaries for round-robin)
    complete: bool  # False when max_states stopped the search
    via_exact: Sequence[int]  # 1 when the BFS tree edge into the state is exact (see Explorer.successors)
    edge_exact: Sequence[int]  # 1 for an exact edge, 0 for one of the over-approximated pair
    seconds: float  # wall seconds of the search (compiled: less the kernel load, info["load_seconds"])
    bytes_per_state: float
    expanded: int = 0
    info: dict = field(default_factory=dict)
    # The compiled search's compact form of the edges (None from the reference): where each
    # state's edges start (``edge_indptr[u] .. edge_indptr[u + 1]``, edges grouped by source), and
    # the weights as (array, shift): ``edge_dx[e] == array[e] >> shift``.
    edge_indptr: Any = None  # a numpy int64 array, or None
    edge_weight: tuple | None = None
    all_exact: bool | None = None  # every edge exact (None: look at edge_exact)
    # unsplit states expanded in which no module touches the terrain (BFS order)
    airborne_states: Sequence[int] = ()
    # states with a module above every robot that touches the terrain (y > top + n): airborne,
    # recorded and not expanded (the frame ends there), BFS order
    ceiling_states: Sequence[int] = ()
    # 1 for an edge whose rule moves a module (0: a state change or idle turn); per edge
    edge_moved: Sequence[int] = ()

    @property
    def num_states(self) -> int:
        return len(self.keys)

    @property
    def num_transitions(self) -> int:
        return len(self.edge_src)

    def path_to(self, state: int) -> list[int]:
        """State indices of the shortest path from the start to ``state`` (BFS tree)."""
        path = [int(state)]
        while self.parent[path[-1]] >= 0:
            path.append(int(self.parent[path[-1]]))
        return path[::-1]
