"""Meta-modules: each lattice cell is a 2x2 group of modules (the Molecule tile idea).

The rule set runs between cells exactly as between single modules (the cell's leader, its
south-west module, speaks for it), and:

* a message between neighbouring cells crosses two module faces (leader -> facing module of
  the neighbour cell -> its leader), so each cell-level hop costs ``HOPS_PER_CELL_HOP``
  module messages;
* before a cell moves, its leader coordinates its own actuation inside the cell: ``PLAN`` to
  the three members, ``READY`` back, ``GO``, ``DONE`` back (members are 1, 1 and 2 module
  hops from the leader).

The modules inside a cell are separate actors with their own mailbox (``Member``); their
sub-moves are counted from the sliding-cube decomposition of a 2x2 tile moving one cell
(``SUB_MOVES``), not simulated on a finer lattice.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ca_env.runtime import protocol as P

#: a runtime.module.Module; typed loosely so meta.py need not import module.py, which the runner wires to it
Module = Any

MODULES_PER_CELL = 4
HOPS_PER_CELL_HOP = 2
MEMBER_HOPS = (1, 1, 2)  # from the leader (SW) to the SE, NW and NE members
#: module-level sliding-cube moves for one cell move: a slide moves each of the 4 modules 2
#: cells along the surface (8); a corner move takes each module 2 cells along and 2 across (16)
SUB_MOVES = {"slide": 8, "corner": 16}


class Member:
    """One of the three non-leader modules of a cell: it answers its leader's plan."""

    def __init__(self, cell: Module, hops: int) -> None:
        self.cell = cell
        self.hops = hops
        self.sub_moves = 0

    def receive(self, msg: tuple) -> None:
        kind, _src, req, *rest = msg
        loop = self.cell.rt.loop
        if self.cell.crashed:
            return
        if kind == P.PLAN:
            loop.send(self.cell.rt.meta.leader_receive(self.cell), (P.READY, -1, req), self.hops)
        elif kind == P.GO:
            self.sub_moves += rest[0]
            loop.send(self.cell.rt.meta.leader_receive(self.cell), (P.DONE, -1, req), self.hops)


class MetaCells:
    """The members of every cell, and the leaders' side of the cell protocol."""

    def __init__(self, modules: list[Module]) -> None:
        self.members = {m.id: [Member(m, h) for h in MEMBER_HOPS] for m in modules}
        self.waiting: dict[int, tuple[int, int, str, Callable[[], None]]] = {}
        self.cell_moves = 0
        self.messages = 0

    def leader_receive(self, cell: Module) -> Callable[[tuple], None]:
        def receive(msg: tuple) -> None:
            if cell.crashed or cell.id not in self.waiting:
                return
            req, left, kind, then = self.waiting[cell.id]
            if msg[2] != req:
                return
            left -= 1
            if left:
                self.waiting[cell.id] = (req, left, kind, then)
                return
            if msg[0] == P.READY:
                self.waiting[cell.id] = (req, len(MEMBER_HOPS), kind, then)
                share = SUB_MOVES[kind] // MODULES_PER_CELL
                for member in self.members[cell.id]:
                    cell.rt.loop.send(member.receive, (P.GO, cell.id, req, share), member.hops)
            else:
                del self.waiting[cell.id]
                self.cell_moves += 1
                then()

        return receive

    def coordinate(self, cell: Module, kind: str, then: Callable[[], None]) -> None:
        """Run PLAN / READY / GO / DONE inside ``cell``, then ``then()`` (the cell's move)."""
        self.waiting[cell.id] = (cell.req, len(MEMBER_HOPS), kind, then)
        for member in self.members[cell.id]:
            cell.rt.loop.send(member.receive, (P.PLAN, cell.id, cell.req), member.hops)

    def sub_moves(self) -> int:
        return sum(m.sub_moves for ms in self.members.values() for m in ms)
