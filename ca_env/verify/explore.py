"""Explicit-state exploration of a rule set on one small robot, under every schedule.

A state is packed into one Python int: a bit board per module state (which frame cells hold a
module in that state), the round-robin *processed* board, and a code for where the frame sits
on the terrain. Rules are matched for every module at once with shifts and ANDs of those
boards (the same idea as ``RuleSet.forbid`` in ``kernels.match_rule``, but over the whole frame),
so the cost per state is a few dozen big-int operations plus one successor per enabled module.

Why the processed set may be a set of *cells*: the rules see categories only, never module ids,
and only the acting module moves (from an unprocessed cell to an empty one), so the map
(id -> cell, processed ids) |-> (occupied cells with states, processed cells) commutes with every
transition in both directions. It is a bisimulation, and every property checked here (one
piece, some rule applies, cycle displacement) is a function of the image.
"""

from __future__ import annotations

import time
from array import array
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ca_env.core.geometry import DIRECTIONS, EMPTY, MODULE, OBSTACLE
from ca_env.core.limits import max_bytes
from ca_env.core.terrain import Terrain
from ca_env.core.world import Shape
from ca_env.rulelang import RuleSet
from ca_env.verify.exploration import Exploration

SCHEDULERS = ("round-robin", "async")

#: Offset codes folded into a state key (see :meth:`Explorer.offset_code`).
_CODE_INVARIANT = 0  # flat (translation-invariant) terrain: position forgotten
_CODE_PAST = 1  # robot entirely east of the last terrain feature: position forgotten
IDLE = -1  # "rule" of a round-robin step that processes a module no rule fires for
#: Largest frame (cells) accepted: frame cells must fit the compiled search's int16 fields.
MAX_FRAME_CELLS = 2**15 - 1


#: Ceiling of the default state bound, and the bytes a state costs the compiled search and the
#: cycle analysis together at their peak (measured: 155 for 6x3 and 5x4 at 32-byte states,
#: ~10 edges a state; the figure leaves a margin), from which the bound is derived.
DEFAULT_MAX_STATES = 50_000_000
_BYTES_PER_STATE_BUDGET = 200


def default_max_states() -> int:
    """The state bound used when none is given: the memory bound over the peak bytes a state
    costs, at least 1M and at most 50M.

    The memory bound is the package's one (``CA_ENV_MAX_BYTES``, else its documented default of
    2 GiB: see ``core/limits.py``), not a share of the free memory, which would let a busy or a
    large machine size the search beyond what the bound promises. Why a bound at all: an
    unbounded search on a too-large robot would end in a MemoryError (or the OOM killer) after
    minutes; a bound ends it with the verdict "unknown (bound reached)" instead.
    """
    budget = max_bytes()
    return int(max(1_000_000, min(DEFAULT_MAX_STATES, budget // _BYTES_PER_STATE_BUDGET)))


class VerifyError(ValueError):
    """A request the verifier cannot honour (bad shape, robot inside the terrain, ...)."""


@dataclass(frozen=True)
class TerrainZones:
    """Where the terrain is translation-invariant.

    Columns west of ``west`` all equal the map's west edge column, columns from ``east`` on
    all equal its east edge column; ``invariant`` is True when every column is the same.
    """

    invariant: bool
    west: int
    east: int

    @classmethod
    def of(cls, terrain: Terrain) -> TerrainZones:
        solid = np.asarray(terrain.solid, dtype=bool)
        differs_w = (solid != solid[:, :1]).any(axis=0)
        differs_e = (solid != solid[:, -1:]).any(axis=0)
        if not differs_w.any():
            return cls(True, 0, 0)
        west = terrain.x_min + int(np.argmax(differs_w))
        east = terrain.x_min + 1 + int(len(differs_e) - 1 - np.argmax(differs_e[::-1]))
        return cls(False, west, east)


class Explorer:
    """Successor function and packing for one (rule set, shape, terrain, scheduler)."""

    def __init__(
        self, rules: RuleSet, shape: Shape, terrain: Terrain, scheduler: str, reduce: bool = True
    ) -> None:
        if scheduler not in SCHEDULERS:
            raise VerifyError(f"unknown scheduler {scheduler!r} (one of {', '.join(SCHEDULERS)})")
        if shape.depth != 1:
            raise VerifyError(f"shape {shape}: the verifier handles one layer (WxH) only")
        self.rules, self.shape, self.terrain, self.scheduler = rules, shape, terrain, scheduler
        self.round_robin = scheduler == "round-robin"
        #: partial-order reduction (round-robin only; see :meth:`certainly_idle`)
        self.reduce = bool(reduce) and self.round_robin
        n = shape.modules
        self.n_modules = n
        self.n_states = rules.num_states
        rx, ry = rules.radius_x, rules.radius_y
        self.rx = rx
        self.zones = TerrainZones.of(terrain)
        # Frame: the robot's westmost column sits at column `pad`; a connected robot is at most n
        # wide, a successor one column more on either side, and every test reaches rx further.
        self.pad = rx + 2
        self.fw = self.pad + n + rx + 3
        self.ylo = terrain.y_min - ry - 1
        top = max(terrain.y_top, 0)
        self.fh = top + n + ry + 3 - self.ylo
        # A module at y > top + n is above any robot that touches the terrain (its lowest module
        # is then above every obstacle), so the state is airborne; beyond it the frame would cut
        # windows off. Such states are recorded and not expanded (see Exploration.ceiling_states).
        self.ceiling_cell = (top + n + 1 - self.ylo) * self.fw
        self.fbits = self.fw * self.fh
        if self.fbits > MAX_FRAME_CELLS:
            raise VerifyError(
                f"shape {shape} ({n} modules) is too large to verify exhaustively: its frame would have "
                f"{self.fbits} cells, at most {MAX_FRAME_CELLS} (the reachable states grow about "
                "tenfold per module column; 5x4 already has tens of millions)"
            )
        self.frame_mask = (1 << self.fbits) - 1
        self.col_masks = self._column_masks()
        self._obstacles: dict[int, int] = {}
        self._compile_rules()
        start = [(x, y) for y in range(shape.height) for x in range(shape.width)]
        xs = np.array([p[0] for p in start])
        ys = np.array([p[1] for p in start])
        hit = terrain.obstacles(xs, ys)
        if hit.any():
            k = int(np.argmax(hit))
            raise VerifyError(f"robot {shape} overlaps terrain {terrain.spec!r} at ({xs[k]}, {ys[k]})")

    # -- packing ---------------------------------------------------------------------------
    def bit(self, x_rel: int, y: int) -> int:
        return (y - self.ylo) * self.fw + x_rel

    def cell_of(self, bit: int) -> tuple[int, int]:
        """(x relative to the frame, world y) of a frame bit."""
        return bit % self.fw, bit // self.fw + self.ylo

    def _column_masks(self) -> list[int]:
        col = 0
        for r in range(self.fh):
            col |= 1 << (r * self.fw)
        return [col << c for c in range(self.fw)]

    def offset_code(self, fx0: int) -> int:
        """Code of a frame whose column 0 is world x = fx0 (robot's westmost column at fx0+pad).

        Flat terrain: the position is forgotten (translation invariance). Otherwise the absolute
        position is kept, except once the robot and everything its rules can see lie east of
        the last terrain feature: then it is forgotten too (code PAST) and the frame is put at
        the westmost such position (see :meth:`canonical_fx0`).
        """
        if self.zones.invariant:
            return _CODE_INVARIANT
        if fx0 + self.pad - self.rx >= self.zones.east:
            return _CODE_PAST
        return 2 + (2 * fx0 if fx0 >= 0 else -2 * fx0 - 1)

    def fx0_of_code(self, code: int) -> int:
        if code == _CODE_INVARIANT:
            return 0
        if code == _CODE_PAST:
            return self.zones.east + self.rx - self.pad
        z = code - 2
        return z // 2 if z % 2 == 0 else -(z + 1) // 2

    def pack(self, boards: list[int], proc: int, code: int) -> int:
        key = code
        for b in (proc, *boards[::-1]):
            key = (key << self.fbits) | b
        return key

    def unpack(self, key: int) -> tuple[list[int], int, int]:
        m = self.frame_mask
        boards = []
        for _ in range(self.n_states):
            boards.append(key & m)
            key >>= self.fbits
        proc = key & m
        return boards, proc, key >> self.fbits

    def obstacle_board(self, fx0: int) -> int:
        board = self._obstacles.get(fx0)
        if board is None:
            xs = np.arange(fx0, fx0 + self.fw)[None, :]
            ys = np.arange(self.ylo, self.ylo + self.fh)[:, None]
            if self.zones.invariant:
                xs = np.full_like(xs, self.terrain.x_min)
            solid = self.terrain.obstacles(xs, ys).ravel()
            board = int.from_bytes(np.packbits(solid, bitorder="little").tobytes(), "little")
            self._obstacles[fx0] = board
        return board

    def start_key(self) -> int:
        boards = [0] * self.n_states
        for y in range(self.shape.height):
            for x in range(self.shape.width):
                boards[self.rules.initial_state] |= 1 << self.bit(self.pad + x, y)
        return self.pack(boards, 0, self.offset_code(-self.pad))

    def decode(self, key: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """(positions (M, 2) world coordinates, states (M,), processed (M,) bool, fx0)."""
        boards, proc, code = self.unpack(key)
        fx0 = self.fx0_of_code(code)
        cells, states, done = [], [], []
        for s, board in enumerate(boards):
            b = board
            while b:
                low = b & -b
                p = low.bit_length() - 1
                xr, y = self.cell_of(p)
                cells.append((fx0 + xr, y))
                states.append(s)
                done.append(bool(proc & low))
                b ^= low
        return np.array(cells, np.int64).reshape(-1, 2), np.array(states, np.uint8), np.array(done), fx0

    # -- rules -----------------------------------------------------------------------------
    def _compile_rules(self) -> None:
        """Per rule: (frame-bit offset, category set index) tests; the sets are shared."""
        n_cats = self.rules.num_categories
        sets: dict[frozenset[int], int] = {}
        self.rule_tests: list[list[tuple[int, int]]] = []
        for rule in self.rules.rules:
            tests = []
            for (dx, dy), allowed in sorted(rule.cells.items()):
                if len(allowed) == n_cats:
                    continue
                idx = sets.setdefault(frozenset(allowed), len(sets))
                tests.append((dy * self.fw + dx, idx))
            self.rule_tests.append(tests)
        self.cat_sets = [tuple(sorted(s)) for s in sorted(sets, key=sets.get)]
        self.rule_moves = []
        for rule in self.rules.rules:
            dx, dy = (int(v) for v in DIRECTIONS[rule.move])
            self.rule_moves.append((dy * self.fw + dx, dx, rule.move != 0, rule.set_state))

    def fire_boards(self, boards: list[int], obstacles: int) -> list[int]:
        """Bit board, per rule, of the modules it fires for (first match wins)."""
        occ = 0
        for b in boards:
            occ |= b
        cat = [0] * self.rules.num_categories
        cat[EMPTY] = self.frame_mask & ~(occ | obstacles)
        cat[OBSTACLE] = obstacles
        for s, b in enumerate(boards):
            cat[MODULE + s] = b
        unions = []
        for cs in self.cat_sets:
            u = 0
            for c in cs:
                u |= cat[c]
            unions.append(u)
        shifted: dict[tuple[int, int], int] = {}
        out = []
        taken = 0
        for tests in self.rule_tests:
            f = occ & ~taken
            for off, idx in tests:
                if not f:
                    break
                v = shifted.get((off, idx))
                if v is None:
                    u = unions[idx]
                    v = u >> off if off >= 0 else u << -off
                    shifted[(off, idx)] = v
                f &= v
            out.append(f)
            taken |= f
        return out

    def connected(self, occ: int) -> bool:
        comp = occ & -occ
        fw = self.fw
        while True:
            grown = (comp | (comp << 1) | (comp >> 1) | (comp << fw) | (comp >> fw)) & occ
            if grown == comp:
                return comp == occ
            comp = grown

    def _above_ceiling(self, key: int) -> bool:
        """Some module sits at frame cell >= ``ceiling_cell`` (y > top + n)."""
        boards, _, _ = self.unpack(key)
        return any(b >> self.ceiling_cell for b in boards)

    def _dilate(self, board: int) -> int:
        """The cells within one step (the 8 neighbours and the cell) of the board's cells."""
        fw = self.fw
        row = board | (board << 1) | (board >> 1)
        return (row | (row << fw) | (row >> fw)) & self.frame_mask

    def grounded(self, occ: int, obstacles: int) -> bool:
        """Some module has a face neighbour (4 of them) that is floor or obstacle."""
        fw = self.fw
        near = (obstacles << 1) | (obstacles >> 1) | (obstacles << fw) | (obstacles >> fw)
        return bool(occ & near)

    def certainly_idle(self, boards: list[int], obstacles: int, avail: int, matched: int) -> int:
        """Board of the unprocessed modules no rule can fire for before the round ends.

        A fixpoint over the categories each cell may take before the round ends (``poss``, one
        board per category: the cells that may hold it). At first every cell holds only its own.
        A module *may fire* when some rule's every test allows a category its cell may hold;
        then its cell may become empty (a moving rule) or hold the rule's new state, and the
        rule's destination may hold the module. Only unprocessed modules act before the round
        ends, each once, from the cell it holds now. Any order of their turns writes only what
        ``poss`` allows (induction over the turns: a turn that fires matched categories ``poss``
        allows), so a module that may not fire idles in every order, changes nothing but its
        processed bit, and commutes with every turn: the reduced search processes them all in one
        step (docs/verification.md, "Partial-order reduction").
        """
        occ = 0
        for b in boards:
            occ |= b
        n_cats = self.rules.num_categories
        poss = [0] * n_cats
        poss[EMPTY] = self.frame_mask & ~(occ | obstacles)
        poss[OBSTACLE] = obstacles
        for s, b in enumerate(boards):
            poss[MODULE + s] = b
        writers = 0
        while True:
            unions = []
            for cs in self.cat_sets:
                u = 0
                for c in cs:
                    u |= poss[c]
                unions.append(u)
            before = (writers, tuple(poss))
            for k, tests in enumerate(self.rule_tests):
                f = avail
                for off, idx in tests:
                    if not f:
                        break
                    u = unions[idx]
                    f &= u >> off if off >= 0 else u << -off
                if not f:
                    continue
                writers |= f
                off, _dx, moves, set_state = self.rule_moves[k]
                if moves:
                    poss[EMPTY] |= f
                    for s in range(self.n_states):
                        # the destinations of the modules that arrive in state s
                        src = f if set_state == s else (f & boards[s] if set_state < 0 else 0)
                        poss[MODULE + s] |= src << off if off >= 0 else src >> -off
                elif set_state >= 0:
                    poss[MODULE + set_state] |= f
            if (writers, tuple(poss)) == before:
                return avail & ~writers

    def successors(self, key: int):
        """Yield (successor key, dx, acting bit, rule or IDLE, split, exact); sets self.last_matched
        and self.last_grounded."""
        boards, proc, code = self.unpack(key)
        fx0 = self.fx0_of_code(code)
        obstacles = self.obstacle_board(fx0)
        fires = self.fire_boards(boards, obstacles)
        occ = 0
        for b in boards:
            occ |= b
        matched = 0
        for f in fires:
            matched |= f
        self.last_matched = matched
        self.last_grounded = self.grounded(occ, obstacles)
        rr = self.round_robin
        if rr:
            avail = occ & ~proc
            if proc == 0 and not matched:
                return  # a whole round in which no rule fires: deadlock
            if self.reduce:
                idle = self.certainly_idle(boards, obstacles, avail, matched)
                if idle:
                    # One step for every module that idles whatever the order (see certainly_idle).
                    new_proc = proc | idle
                    if new_proc == occ:
                        new_proc = 0
                    yield (
                        self.pack(boards, new_proc, code),
                        0,
                        (idle & -idle).bit_length() - 1,
                        IDLE,
                        False,
                        True,
                    )
                    return
        else:
            avail = occ
            proc = 0
        for k, f in enumerate(fires):
            f &= avail
            off, dx, moves, set_state = self.rule_moves[k]
            while f:
                low = f & -f
                f ^= low
                p = low.bit_length() - 1
                new_boards = list(boards)
                s_old = 0
                while not boards[s_old] & low:
                    s_old += 1
                s_new = s_old if set_state < 0 else set_state
                dest = low << off if off >= 0 else low >> -off
                new_boards[s_old] &= ~low
                new_boards[s_new] |= dest
                new_occ = (occ & ~low) | dest
                new_proc = 0
                if rr:
                    new_proc = proc | dest
                    if new_proc == new_occ:
                        new_proc = 0
                split = moves and not self.connected(new_occ)
                new_fx0 = fx0
                if moves:
                    masks = self.col_masks
                    pad = self.pad
                    shift = 0
                    if new_occ & masks[pad - 1]:
                        shift = -1
                    elif not new_occ & masks[pad]:
                        shift = 1
                        while not new_occ & masks[pad + shift]:
                            shift += 1  # only a split robot can lose more than one column
                    if shift:
                        new_fx0 = fx0 + shift
                        if shift > 0:
                            new_boards = [b >> shift for b in new_boards]
                            new_proc >>= shift
                        else:
                            new_boards = [b << -shift for b in new_boards]
                            new_proc <<= -shift
                new_code = self.offset_code(new_fx0)
                if code == _CODE_PAST and new_code != _CODE_PAST:
                    # A PAST state stands for the robot at any position east of the features; it
                    # sits at the westmost one. Its westmost column moved west: from the westmost
                    # position the robot now sees the terrain again, from any other it does not.
                    # Both successors are kept (an over-approximation, sound for "holds"), and
                    # marked inexact so that a counterexample through them is not trusted.
                    packed = self.pack(new_boards, new_proc, new_code)
                    yield packed, dx, p, k, split, False
                    yield self.pack(new_boards, new_proc, _CODE_PAST), dx, p, k, split, False
                    continue
                yield self.pack(new_boards, new_proc, new_code), dx, p, k, split, True
        if rr:
            idle = avail & ~matched
            while idle:
                low = idle & -idle
                idle ^= low
                new_proc = proc | low
                if new_proc == occ:
                    new_proc = 0
                yield self.pack(boards, new_proc, code), 0, low.bit_length() - 1, IDLE, False, True

    # -- search ----------------------------------------------------------------------------
    def explore(
        self,
        max_states: int | None = None,
        reference: bool = False,
        progress: Callable[[dict], None] | None = None,
    ) -> Exploration:
        """Breadth-first search from the start; split states are recorded and not expanded.
        With ``self.reduce`` (round-robin) the partial-order reduction applies, in both searches.

        Compiled (``compiled.py``) unless ``reference`` asks for the slow Python search, which
        gives the same states in the same order and is kept as the check on the compiled one.
        ``progress`` (compiled only) is called about once a second with the counts so far.
        """
        if not reference:
            from ca_env.verify.compiled import CompiledSpace, CompileUnsupported

            try:
                space = CompiledSpace(self)
            except CompileUnsupported:
                pass
            else:
                return space.explore(max_states, progress)
        return self.explore_reference(max_states)

    def explore_reference(self, max_states: int | None = None) -> Exploration:
        """The Python search over big-int keys (slow, obviously correct: the reference)."""
        t0 = time.perf_counter()
        start = self.start_key()
        index: dict[int, int] = {start: 0}
        keys = [start]
        parent, via_cell, via_rule = array("q", [-1]), array("q", [-1]), array("b", [IDLE])
        src, dst, wdx, exact_e, via_exact = array("q"), array("q"), array("b"), array("b"), array("b", [1])
        moved_e = array("b")
        splits: list[int] = []
        airborne: list[int] = []
        ceiling: list[int] = []
        deadlocks: list[int] = []
        queue = deque([0])
        complete = True
        expanded = 0
        limit = max_states if max_states is not None else float("inf")
        while queue:
            u = queue.popleft()
            key = keys[u]
            expanded += 1
            any_succ = False
            for succ, dx, p, k, split, exact in self.successors(key):
                any_succ = True
                v = index.get(succ)
                if v is None:
                    if len(keys) >= limit:
                        complete = False
                        break
                    v = len(keys)
                    index[succ] = v
                    keys.append(succ)
                    parent.append(u)
                    via_cell.append(p)
                    via_rule.append(k)
                    via_exact.append(exact)
                    above = self._above_ceiling(succ)
                    if above:
                        ceiling.append(v)
                    if split:
                        splits.append(v)
                    elif not above:
                        queue.append(v)
                src.append(u)
                dst.append(v)
                wdx.append(dx)
                exact_e.append(exact)
                moved_e.append(1 if k >= 0 and self.rule_moves[k][2] else 0)
            if not complete:
                break
            if not self.last_grounded:
                airborne.append(u)
            if not any_succ:
                deadlocks.append(u)
        seconds = time.perf_counter() - t0
        return Exploration(
            rules=self.rules,
            shape=self.shape,
            terrain=self.terrain,
            scheduler=self.scheduler,
            keys=keys,
            parent=parent,
            via_cell=via_cell,
            via_rule=via_rule,
            edge_src=src,
            edge_dst=dst,
            edge_dx=wdx,
            split_states=splits,
            deadlock_states=deadlocks,
            complete=complete,
            via_exact=via_exact,
            edge_exact=exact_e,
            seconds=seconds,
            bytes_per_state=_bytes_per_state(
                index, keys, parent, via_cell, via_rule, via_exact, src, dst, wdx, exact_e
            ),
            expanded=expanded,
            airborne_states=airborne,
            ceiling_states=ceiling,
            edge_moved=moved_e,
        )


def _bytes_per_state(index: dict, keys: list[int], *arrays: array) -> float:
    """Memory held by the search per state: hash set, key objects and the per-state arrays."""
    import sys

    n = max(1, len(keys))
    sample = keys[:: max(1, len(keys) // 1000)]
    per_key = sum(sys.getsizeof(k) for k in sample) / max(1, len(sample))
    total = sys.getsizeof(index) + sys.getsizeof(keys) + per_key * len(keys)
    total += sum(a.itemsize * len(a) for a in arrays)
    return total / n
