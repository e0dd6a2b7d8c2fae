"""One module as an actor: its own state, a mailbox, and the turn protocol.

A turn (``docs/runtime.md`` has the diagram):

1. **sense** -- flood ``SENSE`` over face neighbours inside the window; every module reached
   answers ``REPORT`` with its id, place, state, turn count and 8-cell sensing. The flood
   ends by a time-out (a module cannot know how many will answer).
2. **synchronize** (optional, on by default) -- if a module in the window has done fewer turns
   than this one, or is docked to a reporting module but its own report was lost, ``WATCH`` it
   and wait for its ``TICK`` (which carries its report): neighbouring turn counts never differ
   by more than one, which is what random round-robin guarantees and full asynchrony lacks. The
   wait has no time limit (a time-out only asks again); a module that cannot finish a turn
   (``stuck_after`` tries in a row given up) counts a turn in which it does nothing, so its
   neighbours are never passed over.
3. **match** the rule set on the view it was told; no match ends the turn.
4. **lock** every module of the window (itself included) in increasing id order, each
   ``LOCK_GRANT`` a lease that carries the owner's current state; re-match on the locked
   view (a module seen but not locked aborts the turn). A request not answered is sent again
   twice within the lock time-out (idempotent at its owner).
5. **act** -- a corner move asks the pivot (``HELP_REQ``), which actuates through the physics;
   a slide asks the two surface modules (``SUPPORT_REQ``) and then slides; a state change just
   happens (its neighbours are locked, so none reads it half-way).
6. **release** (``UNLOCK``), count the turn, answer waiting watchers, sleep a random time.

Every wait for a lock or a helper has a time-out, so a lost message costs time, never a
deadlock. A crashed module is known to the modules docked to it by their connectors (the
``sense`` of ``physics``): it is never locked or waited for, and is a body that never moves
(``dead_as="module"``) or terrain (``dead_as="obstacle"``) to the rules.
"""

from __future__ import annotations

from typing import Any

from ca_env.core.geometry import EMPTY, MODULE, OBSTACLE
from ca_env.runtime import protocol as P
from ca_env.runtime.physics import FACES, MOORE, STEP

#: what a module reaches everything through (``self.rt``): the in-process runtime.runner.Runtime,
#: or, with every module its own Ray actor, runtime.ray_actors.ModuleRuntime (same attributes);
#: typed loosely so module.py need not import the runner, which imports it
Runtime = Any

UNKNOWN = -2  # a cell no reached module senses: it holds no reached module (empty or obstacle)
UNSEEN_MODULE = -1  # a body is sensed there but did not report (its state is unknown)

IDLE, SENSING, WAITING, LOCKING, ACTING = range(5)
#: rt.stats keys of the virtual time spent in each phase, summed over modules (IDLE: sleeping)
PHASE_TIME = ("time_idle", "time_sensing", "time_waiting", "time_locking", "time_acting")
RESENSE_EVERY = 3  # watch time-outs in a row before a waiting module senses again
LOCK_ASKS = 3  # a lock request is sent this many times, evenly within lock_timeout


def _is_body(category: int) -> bool:
    return category >= MODULE or category == UNSEEN_MODULE


def match_first(compiled: list, category_at) -> int:
    """First rule whose tests all hold on a partial view (see UNKNOWN / UNSEEN_MODULE)."""
    for k, tests in enumerate(compiled):
        for dx, dy, ok, unknown_ok in tests:
            c = category_at(dx, dy)
            if c == UNKNOWN:
                if not unknown_ok:
                    break
            elif c not in ok:
                break
        else:
            return k
    return -1


def compile_rules(rules) -> list:
    """Per rule: (dx, dy, allowed categories, whether an unobserved cell passes)."""
    out = []
    for rule in rules.rules:
        out.append(
            [(dx, dy, ok, EMPTY in ok and OBSTACLE in ok) for (dx, dy), ok in sorted(rule.cells.items())]
        )
    return out


class Module:
    """An actor. It reads nothing global: only its mailbox, its own sensors and its odometry."""

    __slots__ = (
        "rt",
        "id",
        "pos",
        "state",
        "turns",
        "phase",
        "q",
        "reports",
        "last_seen",
        "watchers",
        "pending_watch",
        "holder",
        "queue",
        "req",
        "lockset",
        "idx",
        "granted",
        "rule",
        "acks",
        "crashed",
        "aborts",
        "blocked_by_dead",
        "dead_near",
        "known_dead",
        "behind",
        "watch_misses",
        "t_phase",
        "places",
        "lease_from",
        "receive",
    )

    def __init__(self, rt: Runtime, ident: int, pos: tuple[int, int], state: int) -> None:
        self.rt = rt
        self.id = ident
        self.pos = pos
        self.state = state
        self.turns = 0
        self.phase = IDLE
        self.q = 0  # query number of the current sense flood
        self.reports: dict[int, tuple] = {}
        self.last_seen: dict[int, int] = {}  # origin -> last query forwarded
        self.watchers: list[tuple[int, int, int, int]] = []  # (origin, query, turns wanted, hops)
        self.pending_watch: set[int] = set()
        self.holder: tuple[int, int] | None = None  # (module, request) holding my lock
        self.queue: list[tuple[int, int, int]] = []  # (module, request, hops) waiting for my lock
        self.req = 0
        self.lockset: list[int] = []
        self.idx = 0
        self.granted: dict[int, tuple] = {}
        self.rule = -1
        self.acks: set[int] = set()
        self.crashed = False
        self.aborts = 0  # tries blocked by a dead module since the last counted turn
        self.blocked_by_dead = False  # whether the last _owners None was a body cut off by the dead
        self.dead_near = False  # whether this try's view holds a dead module
        self.known_dead: dict[tuple[int, int], int] = {}  # place -> id of the dead it knows of
        self.behind: set[int] = set()  # watched because they had done fewer turns (not lost reports)
        self.watch_misses = 0  # watch time-outs in a row of this wait
        self.t_phase = 0.0  # when the current phase began (for the PHASE_TIME stats)
        self.places: dict[int, tuple[int, int]] = {}  # where the modules to lock were seen
        self.lease_from = 0.0  # when this turn's first lock was asked for
        handlers = (
            self._on_sense,
            self._on_report,
            self._on_watch,
            self._on_tick,
            self._on_lock_req,
            self._on_lock_grant,
            self._on_unlock,
            self._on_help_req,
            self._on_help_done,
            self._on_support_req,
            self._on_support_ack,
        )

        def receive(msg: tuple) -> None:
            if not self.crashed:
                handlers[msg[0]](msg)

        self.receive = receive

    def _enter(self, phase: int) -> None:
        """Change phase, adding the time spent in the one left to its PHASE_TIME counter."""
        now = self.rt.loop.now
        self.rt.stats[PHASE_TIME[self.phase]] += now - self.t_phase
        self.phase = phase
        self.t_phase = now

    # -- sending ---------------------------------------------------------------------------
    def _hops(self, other: tuple[int, int]) -> int:
        return abs(other[0] - self.pos[0]) + abs(other[1] - self.pos[1])

    def _send(self, to: int, msg: tuple, hops: int) -> None:
        if to == self.id:  # a module's own lock: no message
            self.rt.loop.call_later(0.0, self.receive, msg)
        else:
            self.rt.loop.send(self.rt.modules[to].receive, msg, hops)

    def _in_window(self, origin: tuple[int, int], x: int, y: int, margin: int = 0) -> bool:
        wx, wy = self.rt.window
        return abs(x - origin[0]) <= wx + margin and abs(y - origin[1]) <= wy + margin

    def _forward(self, origin: int, q: int, oxy: tuple[int, int], hops: int, skip: int) -> None:
        at = self.rt.physics.at  # the face connectors: who is docked on each face (local sensing)
        margin = self.rt.cfg.relay_margin
        x, y = self.pos
        for fx, fy in FACES:
            nx, ny = x + fx, y + fy
            n = at.get((nx, ny))
            if n is not None and n != skip and n != origin and self._in_window(oxy, nx, ny, margin):
                self.rt.loop.send(self.rt.modules[n].receive, (P.SENSE, self.id, origin, q, oxy, hops + 1))

    # -- 1. sense ----------------------------------------------------------------------------
    def wake(self) -> None:
        if self.crashed or self.phase != IDLE:
            return
        self._start_sense()

    def _start_sense(self) -> None:
        self.q += 1
        self._enter(SENSING)
        own = (self.pos, self.state, self.turns, self.rt.physics.sense(self.id), 0, self.known_dead)
        self.reports = {self.id: own}
        if self.rt.cfg.flood == "hops":
            self.last_seen[self.id] = self.q
            self._forward(self.id, self.q, self.pos, 0, -1)
        else:
            self._flood_at_once()
        self.rt.loop.call_later(self.rt.cfg.sense_timeout, self._sense_done, self.q)

    def _flood_at_once(self) -> None:
        """The sense flood in one compiled step (``flood="collapsed"``, ``runtime.flood``): the
        same hops, delays, losses and message counts as ``flood="hops"``, read from the lattice
        as it is when the flood starts."""
        rt = self.rt
        loop = rt.loop
        flood = rt.flood
        n, sent, returned, lost = flood.run(
            rt.physics, self.id, rt.cfg.sense_timeout, loop.delay_mean, loop.loss
        )
        modules = rt.modules
        sense = rt.physics.sense
        reports = self.reports
        for m, d in zip(flood.ids[:n].tolist(), flood.depths[:n].tolist(), strict=True):
            other = modules[m]
            reports[m] = (other.pos, other.state, other.turns, sense(m), d, other.known_dead)
        loop.count(P.SENSE, sent)
        loop.count(P.REPORT, returned)
        loop.lost += lost

    def _on_sense(self, msg: tuple) -> None:
        _, src, origin, q, oxy, hops = msg
        if self.last_seen.get(origin, -1) >= q:
            return
        self.last_seen[origin] = q
        if self._in_window(oxy, *self.pos):  # modules in the relay margin only pass the flood on
            sensed = self.rt.physics.sense(self.id)
            report = (P.REPORT, self.id, q, self.pos, self.state, self.turns, sensed, hops, self.known_dead)
            self._send(origin, report, hops)  # relayed back along the way it came
        self._forward(origin, q, oxy, hops, src)

    def _on_report(self, msg: tuple) -> None:
        _, src, q, xy, state, turns, sensed, hops, dead = msg
        if self.phase == SENSING and q == self.q:
            self.reports[src] = (xy, state, turns, sensed, hops, dead)

    def _view(self, entries: dict[int, tuple]):
        """``(category_at(dx, dy), ids)`` on what ``entries`` (id -> (xy, state, turns, sensed,
        hops)) said: a reporting module's own word for its cell, else the sensing of a reporting
        module next to it, else UNKNOWN; ``ids`` maps offsets to the modules that reported there.
        Cells are worked out when a rule first tests them (most rules fail on their first cells)."""
        x0, y0 = self.pos
        ids: dict[tuple[int, int], int] = {}
        at: dict[tuple[int, int], tuple] = {}
        for j, e in entries.items():
            off = (e[0][0] - x0, e[0][1] - y0)
            ids[off] = j
            at[off] = e
        sensed_module = MODULE if self.rt.rules.num_states == 1 else UNSEEN_MODULE
        cats: dict[tuple[int, int], int] = {}
        dead = self._dead(entries)
        if self.rt.cfg.dead_as == "obstacle":  # a dead body is terrain to the rules
            for off in dead:
                cats[off] = OBSTACLE

        def category_at(dx: int, dy: int) -> int:
            c = cats.get((dx, dy))
            if c is not None:
                return c
            e = at.get((dx, dy))
            if e is not None:
                c = MODULE + e[1]
            else:
                c = UNKNOWN
                for k, (mx, my) in enumerate(MOORE):
                    e = at.get((dx - mx, dy - my))
                    if e is not None:
                        c = e[3][k]
                        if c >= MODULE:
                            c = sensed_module
                        break
            cats[(dx, dy)] = c
            return c

        def id_at(dx: int, dy: int) -> int | None:
            """Who is in that cell: its own report, else the connector of a reporting module
            docked to it (a body that did not report is still known by its neighbours)."""
            j = ids.get((dx, dy))
            if j is not None:
                return j
            for f, (fx, fy) in enumerate(FACES):
                e = at.get((dx - fx, dy - fy))
                if e is not None and e[3][8 + f] >= 0:
                    return e[3][8 + f]
            return None

        return category_at, id_at, dead

    def _dead(self, entries: dict[int, tuple]) -> dict[tuple[int, int], int]:
        """Offset -> id of every dead module this module knows of: docked to a module in
        ``entries`` (the connector says so, ``Physics.sense``; no time-out involved), or known
        to one of them or to itself before. A dead module never moves or revives, so what is
        known of it stays true: it is remembered (``known_dead``) and passed on in reports, and
        a dead body left behind with no module docked to it is still known for what it is."""
        x0, y0 = self.pos
        known = self.known_dead
        for e in entries.values():
            sensed = e[3]
            if 0 in sensed[12:16]:
                for f, (fx, fy) in enumerate(FACES):
                    if sensed[12 + f] == 0:
                        known[(e[0][0] + fx, e[0][1] + fy)] = sensed[8 + f]
            if e[5] and e[5] is not known:
                known.update(e[5])
        return {(x - x0, y - y0): j for (x, y), j in known.items()}

    def _to_watch(self) -> dict[int, tuple[int, int]]:
        """Who this turn must hear from before it may run (id -> place): every module of the
        window that reported fewer turns than this one, and every live module of the window
        that is docked to a reporting module but whose own report did not come (lost)."""
        sx, sy = self.rt.window
        x0, y0 = self.pos
        reports = self.reports
        mine = self.turns
        out: dict[int, tuple[int, int]] = {}
        docked: set[int] = set()
        for j, e in reports.items():
            xy = e[0]
            if e[2] < mine and abs(xy[0] - x0) <= sx and abs(xy[1] - y0) <= sy:
                out[j] = xy
            docked.update(e[3][8:12])
        docked.difference_update(reports)
        docked.discard(-1)
        if docked:  # modules named by a connector that did not report: lost, dead, or far
            for e in reports.values():
                sensed = e[3]
                if docked.isdisjoint(sensed[8:12]):
                    continue
                for f in range(4):
                    n = sensed[8 + f]
                    if n in docked and sensed[12 + f] == 1:
                        fx, fy = FACES[f]
                        px, py = e[0][0] + fx, e[0][1] + fy
                        if abs(px - x0) <= sx and abs(py - y0) <= sy:
                            out[n] = (px, py)
        return out

    def _sense_done(self, q: int) -> None:
        if q != self.q or self.phase != SENSING:
            return
        self._synchronized()

    def _synchronized(self) -> None:
        """-- 2. synchronize, then 3. match and 4. lock."""
        rt = self.rt
        if rt.cfg.sync:
            ask = self._to_watch()
            if ask:  # wait for them: no time limit, a time-out only asks again
                if self.phase != WAITING:
                    self._enter(WAITING)
                    self.watch_misses = 0
                self.pending_watch = set(ask)
                self.behind = {j for j in ask if j in self.reports}
                for j, place in ask.items():
                    self._watch(j, place)
                rt.loop.call_later(self._watch_wait(), self._watch_timeout, self.q)
                return
        # -- 3. match
        category_at, id_at, dead = self._view(self.reports)
        self.dead_near = bool(dead)
        k = match_first(rt.compiled, category_at)
        if k < 0 or (rt.rules.rules[k].move == 0 and rt.rules.rules[k].set_state < 0):
            rt.stats["noop_turns"] += 1
            self._finish()
            return
        # -- 4. lock the cells the rule tested, with their owners, in increasing id order
        need = self._owners(k, category_at, id_at, dead)
        if need is None:
            rt.stats["intruders"] += 1
            self._finish(aborted=True, by_dead=self.blocked_by_dead)
            return
        self.rule = k
        self.req += 1
        self.lockset = sorted(need)
        self.idx = 0
        self.granted = {}
        self._enter(LOCKING)
        self._acquire_next()

    def _watch(self, j: int, place: tuple[int, int]) -> None:
        hops = self.reports[j][4] if j in self.reports else self._hops(place)
        self.places[j] = place
        self._send(j, (P.WATCH, self.id, self.q, self.turns, hops), hops)

    def _owners(self, k: int, category_at, id_at, dead: dict[tuple[int, int], int]) -> set[int] | None:
        """The modules to lock for rule k: the occupant of every tested cell, and for a tested
        cell with no module every module that could move into it (its 3x3); None when one of
        them is a body whose id nobody told (no report, no reporting module docked to it).
        A body that did not report but is known by a docked neighbour is asked for its lock
        like the others; a dead one (its connectors say so) is not: it never moves."""
        x0, y0 = self.pos
        need = {self.id}
        self.places[self.id] = self.pos  # its own lock can time out too (held by another turn)
        for dx, dy in self.rt.tested[k]:
            if _is_body(category_at(dx, dy)):  # the tested cell's occupant
                cells: tuple[tuple[int, int], ...] = ((dx, dy),)
            else:  # whoever could move into it
                cells = tuple((dx + mx, dy + my) for mx, my in MOORE)
            for c in cells:
                if c in dead or not _is_body(category_at(*c)):
                    continue
                j = id_at(*c)
                if j is None:  # blocked for good if it is docked to a dead one (cut off by it)
                    self.blocked_by_dead = any((c[0] + fx, c[1] + fy) in dead for fx, fy in FACES)
                    return None
                need.add(j)
                self.places[j] = (c[0] + x0, c[1] + y0)
        return need

    # -- 2'. the synchronizer ------------------------------------------------------------------
    def _tick(self, to: int, q: int, hops: int) -> None:
        """``TICK``: my turn count and my report (what a lost ``REPORT`` would have said)."""
        sensed = self.rt.physics.sense(self.id)
        tick = (P.TICK, self.id, q, self.pos, self.state, self.turns, sensed, hops, self.known_dead)
        self._send(to, tick, hops)

    def _on_watch(self, msg: tuple) -> None:
        _, src, q, wanted, hops = msg
        if self.turns >= wanted:
            self._tick(src, q, hops)
        elif not any(w[0] == src and w[1] == q for w in self.watchers):  # asked again: one is enough
            self.watchers.append((src, q, wanted, hops))

    def _on_tick(self, msg: tuple) -> None:
        _, src, q, xy, state, turns, sensed, hops, dead = msg
        if self.phase == WAITING and q == self.q and src in self.pending_watch:
            self.reports[src] = (xy, state, turns, sensed, hops, dead)
            self.pending_watch.discard(src)
            if not self.pending_watch:
                self.watch_misses = 0
                if self.behind:  # they have moved on since the flood: look again
                    self._start_sense()
                else:  # lost reports made good: the flood's view stands, ask whoever it names now
                    self._synchronized()

    def _watch_timeout(self, q: int) -> None:
        if self.phase == WAITING and q == self.q:
            self.rt.stats["watch_timeouts"] += 1
            self.watch_misses += 1
            if self.watch_misses % RESENSE_EVERY == 0:  # the watched one may have moved or died
                self._start_sense()
                return
            for j in self.pending_watch:  # nobody is passed over: ask again
                self._watch(j, self.places[j])
            self.rt.loop.call_later(self._watch_wait(), self._watch_timeout, self.q)

    def _watch_wait(self) -> float:
        """How long before asking again: a module a turn behind answers when its turn is done
        (``watch_timeout``); one whose report was lost answers at once (``sense_timeout``)."""
        cfg = self.rt.cfg
        return cfg.watch_timeout if self.behind & self.pending_watch else cfg.sense_timeout

    # -- 4. locks (owner side) -------------------------------------------------------------
    def _on_lock_req(self, msg: tuple) -> None:
        _, src, req, hops = msg
        if self.holder == (src, req):  # asked again (the grant was lost): grant again
            grant = (P.LOCK_GRANT, self.id, req, self.pos, self.state, self.rt.physics.sense(self.id))
            self._send(src, grant, hops)
        elif any(e[0] == src and e[1] == req for e in self.queue):  # asked again while queued
            return
        elif self.holder is None:
            self._grant(src, req, hops)
        else:
            self.queue.append((src, req, hops))
            self.rt.stats["lock_waits"] += 1

    def _grant(self, holder: int, req: int, hops: int) -> None:
        self.holder = (holder, req)
        self.rt.loop.call_later(self.rt.cfg.lease, self._lease_expired, holder, req)
        grant = (P.LOCK_GRANT, self.id, req, self.pos, self.state, self.rt.physics.sense(self.id))
        self._send(holder, grant, hops)

    def _on_unlock(self, msg: tuple) -> None:
        _, src, req = msg
        if self.holder == (src, req):
            self._release_own()
        else:
            self.queue = [e for e in self.queue if (e[0], e[1]) != (src, req)]

    def _release_own(self) -> None:
        self.holder = None
        if self.queue:
            self._grant(*self.queue.pop(0))

    def _lease_expired(self, holder: int, req: int) -> None:
        if self.holder == (holder, req) and not self.crashed:
            self.rt.stats["lease_expiries"] += 1
            self._release_own()

    # -- 4. locks (requester side) -----------------------------------------------------------
    def _acquire_next(self) -> None:
        if self.idx == len(self.lockset):
            self._all_locked()
            return
        j = self.lockset[self.idx]
        if self.idx == 0:  # no lease of this turn can have started before its first request
            self.lease_from = self.rt.loop.now
        self._ask_lock(j)
        self.rt.loop.call_later(self.rt.cfg.lock_timeout, self._lock_timeout, self.req, self.idx)
        for k in range(1, LOCK_ASKS):  # ask again in between: a lost request or grant costs a
            # fraction of the time-out, not the turn (a request is idempotent at its owner)
            when = k * self.rt.cfg.lock_timeout / LOCK_ASKS
            self.rt.loop.call_later(when, self._ask_lock_again, self.req, self.idx)

    def _ask_lock(self, j: int) -> None:
        hops = self.reports[j][4] if j in self.reports else self._hops(self.places[j])
        self._send(j, (P.LOCK_REQ, self.id, self.req, hops), hops)

    def _ask_lock_again(self, req: int, idx: int) -> None:
        if self.phase == LOCKING and req == self.req and self.idx == idx:
            self.rt.stats["lock_asks_again"] += 1
            self._ask_lock(self.lockset[idx])

    def _on_lock_grant(self, msg: tuple) -> None:
        _, src, req, xy, state, sensed = msg
        if req == self.req and src in self.granted:  # a second grant of a request asked again
            return
        if self.phase != LOCKING or req != self.req or self.lockset[self.idx] != src:
            # a grant for an abandoned request: hand it straight back
            self._send(src, (P.UNLOCK, self.id, req), self._hops(xy))
            return
        self.granted[src] = (xy, state, sensed)
        self.idx += 1
        self._acquire_next()

    def _lock_timeout(self, req: int, idx: int) -> None:
        if self.phase != LOCKING or req != self.req or self.idx != idx:
            return
        rt = self.rt
        rt.stats["lock_timeouts"] += 1
        j = self.lockset[idx]
        # give up this turn: return what is held, cancel the pending request, back off
        self._send(j, (P.UNLOCK, self.id, req), self._hops(self.places[j]))
        self._release_all()
        self._finish(aborted=True)

    def _release_all(self) -> None:
        for j, (xy, _s, _sn) in self.granted.items():
            self._send(j, (P.UNLOCK, self.id, self.req), self._hops(xy))
        self.granted = {}

    def _all_locked(self) -> None:
        rt = self.rt
        # the locked modules' own word overrides what the flood said about them
        merged = {j: e for j, e in self.reports.items() if j not in self.granted}
        moved_away = {xy for xy, _s, _sn in self.granted.values()}
        merged = {j: e for j, e in merged.items() if e[0] not in moved_away}
        merged.update({j: (xy, st, 0, sn, 0, {}) for j, (xy, st, sn) in self.granted.items()})
        category_at, id_at, dead = self._view(merged)
        self.dead_near = bool(dead)
        need = self._owners(self.rule, category_at, id_at, dead)
        if need is None or not need <= set(self.granted):
            rt.stats["intruders"] += 1  # the neighbourhood changed before it was locked
            self._release_all()
            self._finish(aborted=True)
            return
        k = match_first(rt.compiled, category_at)
        if k != self.rule:
            rt.stats["stale_views"] += 1
        rule = rt.rules.rules[k] if k >= 0 else None
        if rule is None or (rule.move == 0 and rule.set_state < 0):
            rt.stats["noop_turns"] += 1
            self._release_all()
            self._finish()
            return
        if rt.loop.now - self.lease_from + rt.cfg.lock_timeout >= rt.cfg.lease:
            # a lease could run out before the act's own time-out: its owner would grant it to
            # someone else while this module moves, so give the turn up instead
            rt.stats["lease_aborts"] += 1
            self._release_all()
            self._finish(aborted=True)
            return
        self.rule = k
        self._enter(ACTING)
        d = rule.move
        if d == 0:  # a state change, made while every neighbour that could read it is locked
            rt.physics.set_state(self.id, rule.set_state)
            self.state = rule.set_state
            rt.record(self, k)
            self._release_all()
            self._finish()
            return
        dx, dy = STEP[d]
        ids = {(xy[0] - self.pos[0], xy[1] - self.pos[1]): j for j, (xy, _s, _sn) in self.granted.items()}
        if dx and dy:  # -- 5. a corner: the pivot actuates
            pivot = None
            for (ax, ay), (bx, by) in (((dx, 0), (0, dy)), ((0, dy), (dx, 0))):
                if (ax, ay) in ids and category_at(bx, by) == EMPTY:
                    pivot = ids[(ax, ay)]
                    break
            if pivot is None:  # for good if the pivot cell holds a dead module (it cannot actuate)
                rt.stats["no_helper"] += 1
                self._release_all()
                self._finish(aborted=True, by_dead=(dx, 0) in dead or (0, dy) in dead)
                return
            self.acks = {pivot}
            req = self.req
            # the pivot actuates only while this request still holds its lock and before this
            # module's act time-out (after which it releases its locks): clocks, not message times
            help_req = (P.HELP_REQ, self.id, req, d, rt.loop.now + rt.cfg.lock_timeout)
            if rt.meta is not None:  # the cell's own modules get ready first
                rt.meta.coordinate(self, "corner", lambda: self._send(pivot, help_req, 1))
            else:
                self._send(pivot, help_req, 1)
        else:  # -- 5. a slide: the surface modules confirm (a dead one holds still anyway)
            perp = ((1, 0), (-1, 0)) if dx == 0 else ((0, 1), (0, -1))
            pair = None
            for nx, ny in perp:
                a, b = (nx, ny), (dx + nx, dy + ny)
                if (a in ids or a in dead) and (b in ids or b in dead):
                    pair = tuple(ids[c] for c in (a, b) if c in ids)
                    break
            if pair is None:
                rt.stats["no_helper"] += 1
                self._release_all()
                self._finish(aborted=True)
                return
            self.acks = set(pair)
            req = self.req
            if not pair:  # both surface modules are dead: nothing to ask
                self._slide()
                return

            def ask() -> None:
                for j in pair:
                    self._send(j, (P.SUPPORT_REQ, self.id, req), self._hops(self.granted[j][0]))

            if rt.meta is not None:
                rt.meta.coordinate(self, "slide", ask)
            else:
                ask()
        rt.loop.call_later(rt.cfg.lock_timeout, self._act_timeout, self.req)

    # -- 5. acting ------------------------------------------------------------------------
    def _on_help_req(self, msg: tuple) -> None:
        _, src, req, d, deadline = msg
        if self.holder != (src, req) or self.rt.loop.now >= deadline:  # too late: locks may be gone
            self.rt.stats["late_acts"] += 1
            self._send(src, (P.HELP_DONE, self.id, req, False), 1)
            return
        ok = self.rt.physics.move(src, d, actuator=self.id)
        self._send(src, (P.HELP_DONE, self.id, req, ok), 1)

    def _on_help_done(self, msg: tuple) -> None:
        _, src, req, ok = msg
        if self.phase == ACTING and req == self.req and src in self.acks:
            self._moved(ok)

    def _on_support_req(self, msg: tuple) -> None:
        _, src, req = msg
        self._send(src, (P.SUPPORT_ACK, self.id, req), 1)

    def _on_support_ack(self, msg: tuple) -> None:
        _, src, req = msg
        if self.phase == ACTING and req == self.req:
            self.acks.discard(src)
            if not self.acks:
                self._slide()

    def _slide(self) -> None:
        """Slide, unless a lease of this turn could have run out (its owner may have granted it
        to another turn): then the turn is given up, whatever the messages' timing was."""
        rt = self.rt
        if rt.loop.now >= self.lease_from + rt.cfg.lease:
            rt.stats["late_acts"] += 1
            self._release_all()
            self._finish(aborted=True)
            return
        self._moved(rt.physics.move(self.id, rt.rules.rules[self.rule].move))

    def _act_timeout(self, req: int) -> None:
        if self.phase == ACTING and req == self.req:
            self.rt.stats["act_timeouts"] += 1
            # the actuator's encoder says whether the helper moved us before its answer was lost
            self._moved(self.rt.physics.pos[self.id] != self.pos)

    def _moved(self, ok: bool) -> None:
        """The act is over: on a move, the turn counts; otherwise (the pivot refused, the act
        timed out on a lost message) the try is given up and retried, never counted as a turn
        without its move (that dropped a matched move, and split the robot at 5% loss)."""
        rt = self.rt
        rule = rt.rules.rules[self.rule]
        if not ok:
            self._release_all()
            self._finish(aborted=True)
            return
        if ok:  # odometry: where the move it made takes it (no encoder read to wait for)
            dx, dy = STEP[rule.move]
            self.pos = (self.pos[0] + dx, self.pos[1] + dy)
            if rule.set_state >= 0:
                rt.physics.set_state(self.id, rule.set_state)
                self.state = rule.set_state
            rt.record(self, self.rule)
        self._release_all()
        self._finish()

    # -- 6. end of turn ---------------------------------------------------------------------
    def _finish(self, aborted: bool = False, by_dead: bool = False) -> None:
        """End the turn. An aborted try is retried after a back-off. A try blocked by a dead
        module (``by_dead``: its pivot is dead, or a body it must lock is cut off behind a dead
        one), or any try given up with a dead module in its view, that is the
        ``stuck_after``-th such counts instead as a turn in which the module did nothing: the
        core's reading of a rule whose move cannot be made (a move refused as illegal does
        nothing), so its neighbours are never passed over. With no dead module in view (every
        try of a run without crashes) a given-up try is only retried: a matched rule is never
        dropped on a time-out (dropping them split robots under loss)."""
        rt = self.rt
        self._enter(IDLE)
        if aborted:
            rt.stats["aborted_turns"] += 1
            self.aborts += by_dead or self.dead_near
            if self.aborts < rt.cfg.stuck_after:
                rt.next_wake(self, backoff=True)
                return
            rt.stats["stuck_turns"] += 1
        self.aborts = 0
        self.turns += 1
        if self.watchers:
            keep = []
            for origin, q, wanted, hops in self.watchers:
                if self.turns >= wanted:
                    self._tick(origin, q, hops)
                else:
                    keep.append((origin, q, wanted, hops))
            self.watchers = keep
        rt.turn_done(self)
