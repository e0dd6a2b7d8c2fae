"""The message types of the runtime protocol (every one is exercised by tests/test_runtime.py).

A message is a tuple ``(kind, sender, payload...)`` so the event loop stays cheap; the kinds:

* ``SENSE (origin, query, origin_xy, hops)`` -- flood over face neighbours inside the origin's
  window: "tell me who you are". Each receiver answers with ``REPORT`` and forwards once.
* ``REPORT (query, id, xy, state, turns, sensed, hops, known_dead)`` -- a module's own state,
  its sensing (8 cells, 4 face connectors and whether each docked module is powered) and the
  dead modules it knows of, relayed back to the origin (``hops`` messages).
* ``WATCH (turns)`` / ``TICK (xy, state, turns, sensed, known_dead)`` -- the local synchronizer: "tell me
  when you have done ``turns`` turns"; answered when it is true, with what a ``REPORT`` says (a
  WATCH also stands in for a lost report).
* ``LOCK_REQ (request)`` / ``LOCK_GRANT (request, xy, state, sensed)`` / ``UNLOCK (request)``
  -- local mutual exclusion; a grant carries the owner's state so the mover re-checks its rule
  on locked data; a grant is a lease that expires unless released.
* ``HELP_REQ (request, direction, deadline)`` / ``HELP_DONE (request, ok)`` -- a corner (NE,
  SE, SW, NW) move is actuated by the pivot module, only while the mover's request still holds
  the pivot's lock and before ``deadline`` (the mover's act time-out, after which it lets its locks go).
* ``SUPPORT_REQ (request)`` / ``SUPPORT_ACK (request)`` -- a slide asks the two modules of the
  surface it slides along to confirm they hold still.
* ``PLAN`` / ``READY`` / ``GO`` / ``DONE`` -- inside a meta-module (``ca_env.runtime.meta``):
  the cell's leader plans the sub-moves, the members confirm, act and report.
"""

from __future__ import annotations

SENSE = 0
REPORT = 1
WATCH = 2
TICK = 3
LOCK_REQ = 4
LOCK_GRANT = 5
UNLOCK = 6
HELP_REQ = 7
HELP_DONE = 8
SUPPORT_REQ = 9
SUPPORT_ACK = 10
#: meta-module cell protocol (ca_env.runtime.meta)
PLAN = 11
READY = 12
GO = 13
DONE = 14

NAMES: tuple[str, ...] = (
    "SENSE",
    "REPORT",
    "WATCH",
    "TICK",
    "LOCK_REQ",
    "LOCK_GRANT",
    "UNLOCK",
    "HELP_REQ",
    "HELP_DONE",
    "SUPPORT_REQ",
    "SUPPORT_ACK",
    "PLAN",
    "READY",
    "GO",
    "DONE",
)
