"""Compiled kernels over a batch of lattice worlds (numba, parallel over the batch axis).

Every kernel takes the raw arrays of a :class:`ca_env.core.world.WorldBatch`:

* ``cells``  ``(B, D, Hg, Wg) uint8``: category of every cell of each world's window
  (EMPTY, OBSTACLE, MODULE + state); bit 7 is scratch for flood fills.
* ``pos``    ``(B, N, 3) int64``: world (x, y, z) of every module.
* ``state``  ``(B, N) uint8``: module state.
* ``x0``     ``(B,) int64``: world x of window column 0; ``y0`` (int) world y of row 0.
* ``stats``  ``(B, NUM_STATS) int64``: per-world counters, columns named by the ``S_*``
  constants below.

A world is processed by one thread from start to finish; modules within a world are updated
one at a time in the scheduler's order, as the paper's model requires.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ca_env.core.geometry import DIRECTIONS, EMPTY, MODULE
from ca_env.core.rng import rng_bounded, rng_next, rng_permute

# stats columns
S_ROUNDS = 0  # rounds completed
S_SUM_X = 1  # sum of module x (centroid * N), kept up to date move by move
S_MOVES = 2  # moves executed
S_WEST = 3  # westward moves (dx < 0)
S_DEADLOCK = 4  # first round (1-based) at whose end no rule applied anywhere, -1 if none
S_SPLIT = 5  # first round (1-based) that ended with the robot in several pieces, -1 if none
S_CONNECTED_ROUNDS = 6  # rounds that ended in one piece
S_SPLITS = 7  # times the robot went from one piece to several
S_COMPONENTS = 8  # components at the end of the last checked round
S_LARGEST = 9  # modules in the largest component then
S_STATUS = 10  # 0 ok, 1 window must grow east-west, 2 window must grow north
S_SKIPPED = 11  # chosen moves not executed because they had become illegal
S_LOGGED = 12  # entries written to the move log
S_STATE_CHANGES = 13  # state changes without a move
S_DIRTY = 14  # 1 when a move this round may have split the robot (a full flood fill decides)
S_TOUCHING = 15  # modules that touch the terrain now (a face neighbour is floor or obstacle)
S_AIRBORNE_ROUNDS = 16  # rounds that ended with no module touching the terrain
S_FIRST_AIRBORNE = 17  # first round (1-based) that ended airborne, -1 if none
S_SUPPORT = 18  # the world's support rule, a setting kept with its counters: SUPPORT_NONE | SUPPORT_GROUND
S_REFUSED = 19  # moves refused by the support rule (they would have left the robot airborne)
S_LAST_MOVE_ROUND = 20  # last round (1-based) in which a module moved, 0 if none yet
S_LAST_CHANGE_ROUND = 21  # last round (1-based) in which a module changed state without moving, 0 if none
S_LIVELOCK = (
    22  # first round at whose end no module had moved for LIVELOCK_ROUNDS rounds while states changed
)
S_MIN_X = 23  # westmost module x after the last round
S_MAX_X = 24  # eastmost module x then
S_MIN_Y = 25  # lowest module y then
S_MAX_Y = 26  # highest module y then
NUM_STATS = 27

STATUS_OK = 0
STATUS_GROW_X = 1
STATUS_GROW_Y = 2

#: support rules (``S_SUPPORT``): "none" is the paper's model (no gravity); under "ground" a move
#: that would leave no module of the robot touching the terrain is refused
SUPPORT_NONE = 0
SUPPORT_GROUND = 1

#: a world in which no module has moved for this many rounds while module states still change is
#: in a livelock (``S_LIVELOCK``); the choice is justified in docs/model (livelock)
LIVELOCK_ROUNDS = 50

SCHED_ROUND_ROBIN = 0
SCHED_ASYNC = 1
SCHED_SYNC = 2

_DIRS = DIRECTIONS.copy()


@nb.njit(inline="always")
def _is_module(c):
    return (c & 0x7F) >= MODULE


@nb.njit(cache=True)
def is_legal(cells, b, z, gx, gy, d):
    """Whether direction ``d`` is a legal move for the module at window cell (gx, gy)."""
    return _is_legal(cells, b, z, gx, gy, d)


@nb.njit(inline="always")
def _is_legal(cells, b, z, gx, gy, d):
    """:func:`is_legal`, inlined into the callers that run it once a move."""
    if d == 0:
        return True
    dx = _DIRS[d, 0]
    dy = _DIRS[d, 1]
    if cells[b, z, gy + dy, gx + dx] != EMPTY:
        return False
    if dx == 0:
        return (_is_module(cells[b, z, gy, gx + 1]) and _is_module(cells[b, z, gy + dy, gx + 1])) or (
            _is_module(cells[b, z, gy, gx - 1]) and _is_module(cells[b, z, gy + dy, gx - 1])
        )
    if dy == 0:
        return (_is_module(cells[b, z, gy + 1, gx]) and _is_module(cells[b, z, gy + 1, gx + dx])) or (
            _is_module(cells[b, z, gy - 1, gx]) and _is_module(cells[b, z, gy - 1, gx + dx])
        )
    # convex transition: pivot at p+a, way past the corner p+b empty
    if _is_module(cells[b, z, gy, gx + dx]) and cells[b, z, gy + dy, gx] == EMPTY:
        return True
    return _is_module(cells[b, z, gy + dy, gx]) and cells[b, z, gy, gx + dx] == EMPTY


@nb.njit(cache=True)
def legal_mask(cells, b, z, gx, gy):
    """9-bit mask of legal directions (bit 0, stay, always set)."""
    m = 1
    for d in range(1, 9):
        if is_legal(cells, b, z, gx, gy, d):
            m |= 1 << d
    return m


@nb.njit(cache=True)
def _build_ring_table():
    """Legal-move mask of a module for each of the 3^8 contents of its ring of 8 cells.

    Ring cell j (``_RING[j]``) counts ``3^j`` times 0 (empty), 1 (obstacle) or 2 (module): the
    legality rules only ever ask "empty?" and "module?" of those cells, so the table is exact.
    """
    table = np.empty(3**8, dtype=np.int64)
    cells = np.zeros((1, 1, 3, 3), dtype=np.uint8)
    for code in range(3**8):
        rest = code
        for j in range(8):
            t = rest % 3
            rest //= 3
            cells[0, 0, 1 + _RING[j, 1], 1 + _RING[j, 0]] = EMPTY if t == 0 else (1 if t == 1 else MODULE)
        cells[0, 0, 1, 1] = MODULE
        table[code] = legal_mask(cells, 0, 0, 1, 1)
    return table


#: the ring round a module as (dx, dy), the order of the digits of a ring code
_RING = np.array([(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)], dtype=np.int64)
_POW3 = np.array([3**j for j in range(8)], dtype=np.int64)
#: legal-move mask by ring code (:func:`ring_legal_mask`)
RING_LEGAL = _build_ring_table()


@nb.njit(inline="always")
def ring_legal_mask(cells, b, z, gx, gy):
    """:func:`legal_mask` by one table lookup on the ring's contents (8 reads, no branching)."""
    code = 0
    for j in range(8):
        c = cells[b, z, gy + _RING[j, 1], gx + _RING[j, 0]] & 0x7F
        code += _POW3[j] * ((c >= MODULE) * 2 + (c == 1))
    return RING_LEGAL[code]


@nb.njit(inline="always")
def ring_legal_flat(flat, centre, width):
    """:func:`ring_legal_mask` on the flattened cells: ``centre`` the module's flat index,
    ``width`` the window's row length (unsigned reads, as the observation kernels do)."""
    code = 0
    for j in range(8):
        c = flat[np.uint64(centre + _RING[j, 1] * width + _RING[j, 0])] & 0x7F
        code += _POW3[j] * ((c >= MODULE) * 2 + (c == 1))
    return RING_LEGAL[code]


@nb.njit(cache=True, inline="always")
def match_rule(cells, b, z, gx, gy, forbid, rx, ry):
    """Index of the first rule whose tests hold at (gx, gy), or -1.

    The window is read once, without branches, into bit boards (modules, obstacles, and one
    per non-zero state); a rule holds when no category has a bit where the rule forbids it.
    """
    n_cats = forbid.shape[1]
    mod = np.uint64(0)
    obs = np.uint64(0)
    st1 = np.uint64(0)
    st2 = np.uint64(0)
    st3 = np.uint64(0)
    k = np.uint64(0)
    one = np.uint64(1)
    for dy in range(-ry, ry + 1):
        for dx in range(-rx, rx + 1):
            c = cells[b, z, gy + dy, gx + dx]
            mod |= np.uint64(c >= 2) << k
            obs |= np.uint64(c == 1) << k
            st1 |= np.uint64(c == 3) << k
            st2 |= np.uint64(c == 4) << k
            st3 |= np.uint64(c == 5) << k
            k += one
    full = (one << k) - one
    empty = full & ~(mod | obs)
    st0 = mod & ~(st1 | st2 | st3)
    for r in range(forbid.shape[0]):
        hit = (empty & forbid[r, 0]) | (obs & forbid[r, 1]) | (st0 & forbid[r, 2])
        if n_cats > 3:
            hit |= st1 & forbid[r, 3]
            if n_cats > 4:
                hit |= st2 & forbid[r, 4]
                if n_cats > 5:
                    hit |= st3 & forbid[r, 5]
        if hit == 0:
            return r
    return -1


@nb.njit(cache=True, inline="always")
def match_plan(cells, b, z, gx, gy, offsets, kill, all_rules):
    """:func:`match_rule` by a :class:`~ca_env.core.rules.MatchPlan`: same answer, cell by cell.

    Each cell read drops the rules its category rules out; the first cells are those every
    rule needs free, so a boxed-in module (most of a robot) costs a few reads, not the window.
    """
    alive = all_rules
    zero = np.uint64(0)
    for j in range(offsets.shape[0]):
        alive &= ~kill[j, cells[b, z, gy + offsets[j, 1], gx + offsets[j, 0]] & 7]
        if alive == zero:
            return -1
    return _lowest_bit(alive)


@nb.njit(inline="always")
def _lowest_bit(mask):
    r = 0
    while (mask >> np.uint64(r)) & np.uint64(1) == np.uint64(0):
        r += 1
    return r


@nb.njit(inline="always")
def _match_flat(flat, base, deltas, kill, all_rules):
    """:func:`match_plan` on the flattened cells: ``base`` the module's flat index, ``deltas``
    the plan's offsets as flat steps (one add and one load a cell: the hot loop)."""
    alive = all_rules
    zero = np.uint64(0)
    for j in range(deltas.shape[0]):
        alive &= ~kill[j, flat[base + deltas[j]] & 7]
        if alive == zero:
            return -1
    return _lowest_bit(alive)


_ALL27 = (1 << 27) - 1
_NOT_COL0 = _ALL27 ^ 0x1249249
_NOT_COL2 = _ALL27 ^ 0x4924924
_NOT_ROW0 = _ALL27 ^ 0x1C0E07
_NOT_ROW2 = _ALL27 ^ 0x70381C0


@nb.njit(cache=True)
def locally_connected(cells, b, z, gx, gy, dx, dy):
    """After a move from window cell p=(gx, gy) by (dx, dy): are p's former face neighbours
    and the mover joined to each other inside the 3x3x3 box around p?

    A sufficient condition for the robot to stay in one piece (any path through p can be
    rerouted inside the box), so a full flood fill is needed only when it fails.
    """
    depth = cells.shape[1]
    occupied = 0
    for dz in range(-1, 2):
        zz = z + dz
        if zz < 0 or zz >= depth:
            continue
        for yy in range(-1, 2):
            for xx in range(-1, 2):
                if (cells[b, zz, gy + yy, gx + xx] & 0x7F) >= MODULE:
                    occupied |= 1 << ((dz + 1) * 9 + (yy + 1) * 3 + (xx + 1))
    faces = (1 << 12) | (1 << 14) | (1 << 10) | (1 << 16) | (1 << 4) | (1 << 22)
    need = occupied & faces
    reach = 1 << (13 + dy * 3 + dx)
    while True:
        grow = (
            reach
            | ((reach & _NOT_COL2) << 1)
            | ((reach & _NOT_COL0) >> 1)
            | ((reach & _NOT_ROW2) << 3)
            | ((reach & _NOT_ROW0) >> 3)
            | ((reach << 9) & _ALL27)
            | (reach >> 9)
        ) & occupied
        if grow == reach:
            break
        reach = grow
    return (need & ~reach) == 0


@nb.njit(inline="always")
def touches_terrain(cells, b, z, gx, gy):
    """Whether a module at window cell (gx, gy) has floor or an obstacle as a face neighbour.

    Terrain is the same in every layer, so a neighbour in z is never terrain: four reads."""
    return (
        cells[b, z, gy - 1, gx] == 1
        or cells[b, z, gy + 1, gx] == 1
        or cells[b, z, gy, gx - 1] == 1
        or cells[b, z, gy, gx + 1] == 1
    )


@nb.njit(cache=True, inline="always")
def apply_move(cells, pos, state, stats, x0, y0, b, i, d, new_state):
    """Move module i one step in direction d (already known legal) and/or set its state.

    Returns False, changing nothing, when the world's support rule refuses the move (under
    ``SUPPORT_GROUND``, a move that would leave no module touching the terrain); True otherwise.
    """
    x = pos[b, i, 0]
    y = pos[b, i, 1]
    z = pos[b, i, 2]
    gx = x - x0[b]
    gy = y - y0
    rnd = stats[b, S_ROUNDS] + 1
    if d != 0:
        dx = _DIRS[d, 0]
        dy = _DIRS[d, 1]
        touched = touches_terrain(cells, b, z, gx, gy)
        touches = touches_terrain(cells, b, z, gx + dx, gy + dy)
        touching = stats[b, S_TOUCHING] - touched + touches
        if touching == 0 and stats[b, S_SUPPORT] == SUPPORT_GROUND:
            stats[b, S_REFUSED] += 1
            return False
        stats[b, S_TOUCHING] = touching
        if new_state >= 0:
            state[b, i] = new_state
        cells[b, z, gy, gx] = EMPTY
        pos[b, i, 0] = x + dx
        pos[b, i, 1] = y + dy
        gx += dx
        gy += dy
        stats[b, S_SUM_X] += dx
        stats[b, S_MOVES] += 1
        stats[b, S_LAST_MOVE_ROUND] = rnd
        if dx < 0:
            stats[b, S_WEST] += 1
        cells[b, z, gy, gx] = MODULE + state[b, i]
        # the local check matters only for a robot in one piece: one in pieces is flood-filled
        # at the next check anyway (end_of_round, check_after_move), which clears S_DIRTY
        if (
            stats[b, S_DIRTY] == 0
            and stats[b, S_COMPONENTS] == 1
            and not locally_connected(cells, b, z, gx - dx, gy - dy, dx, dy)
        ):
            stats[b, S_DIRTY] = 1
        return True
    if new_state >= 0:
        state[b, i] = new_state
        stats[b, S_STATE_CHANGES] += 1
        stats[b, S_LAST_CHANGE_ROUND] = rnd
    cells[b, z, gy, gx] = MODULE + state[b, i]
    return True


@nb.njit(inline="always")
def _enclosed(cells, b, z, gx, gy):
    """All four faces covered: no move is legal, so no moving rule can fire (a shortcut that
    is exact because the loader proves every rule's move legal in every matching window)."""
    return (
        cells[b, z, gy + 1, gx] != EMPTY
        and cells[b, z, gy - 1, gx] != EMPTY
        and cells[b, z, gy, gx + 1] != EMPTY
        and cells[b, z, gy, gx - 1] != EMPTY
    )


@nb.njit(cache=True, inline="always")
def _fire(cells, pos, state, stats, x0, y0, b, i, forbid, moves, set_states, rx, ry, rule_counts, moves_only):
    """Apply the first matching rule to module i; return the rule index, or -1 when none matched
    or the support rule refused its move (the module then stays as it is)."""
    z = pos[b, i, 2]
    gx = pos[b, i, 0] - x0[b]
    gy = pos[b, i, 1] - y0
    if moves_only and _enclosed(cells, b, z, gx, gy):
        return -1
    k = match_rule(cells, b, z, gx, gy, forbid, rx, ry)
    if k >= 0:
        if not apply_move(cells, pos, state, stats, x0, y0, b, i, moves[k], set_states[k]):
            return -1
        rule_counts[b, k] += 1
    return k


@nb.njit(cache=True, inline="always")
def _log(log, stats, b, rnd, step, i, k):
    n = stats[b, S_LOGGED]
    if n < log.shape[1]:
        log[b, n, 0] = rnd
        log[b, n, 1] = step
        log[b, n, 2] = i
        log[b, n, 3] = k
        stats[b, S_LOGGED] = n + 1


@nb.njit(cache=True)
def world_components(cells, pos, x0, y0, b, scratch_pos, stack):
    """components() for world b, translating module positions into window coordinates."""
    n = pos.shape[1]
    for i in range(n):
        scratch_pos[0, i, 0] = pos[b, i, 0] - x0[b]
        scratch_pos[0, i, 1] = pos[b, i, 1] - y0
        scratch_pos[0, i, 2] = pos[b, i, 2]
    return _components_window(cells, scratch_pos, b, stack)


@nb.njit(cache=True)
def _components_window(cells, wpos, b, stack):
    # wpos is (1, N, 3) of window coordinates for world b; cells is C-contiguous. Cells are
    # visited by flat index (no division per visit); x and y neighbours of a module are
    # always inside the window (its margin), only z needs a bounds check.
    n = wpos.shape[1]
    depth = cells.shape[1]
    height = cells.shape[2]
    width = cells.shape[3]
    plane = height * width
    base = b * depth * plane
    flat = cells.reshape(-1)
    count = 0
    largest = 0
    for start in range(n):
        first = base + (wpos[0, start, 2] * height + wpos[0, start, 1]) * width + wpos[0, start, 0]
        if flat[np.uint64(first)] & 0x80:
            continue
        count += 1
        flat[np.uint64(first)] |= 0x80
        stack[0] = first
        top = 1
        size = 0
        while top > 0:
            top -= 1
            code = stack[top]
            size += 1
            gz = (code - base) // plane if depth > 1 else 0
            for nb_i in range(6):
                if nb_i == 0:
                    nxt = code + 1
                elif nb_i == 1:
                    nxt = code - 1
                elif nb_i == 2:
                    nxt = code + width
                elif nb_i == 3:
                    nxt = code - width
                elif nb_i == 4:
                    if gz + 1 >= depth:
                        continue
                    nxt = code + plane
                else:
                    if gz < 1:
                        continue
                    nxt = code - plane
                c = flat[np.uint64(nxt)]
                if (c & 0x80) == 0 and c >= MODULE:
                    flat[np.uint64(nxt)] = c | 0x80
                    stack[top] = nxt
                    top += 1
        if size > largest:
            largest = size
    for i in range(n):
        cells[b, wpos[0, i, 2], wpos[0, i, 1], wpos[0, i, 0]] &= 0x7F
    return count, largest


@nb.njit(cache=True)
def check_after_move(cells, pos, x0, y0, stats, b, rnd, wpos, stack):
    """Async: after a move, settle connectivity at once (splits healed within the round count).

    A flood fill runs only when the move failed the local check (``S_DIRTY``) or the robot is
    already in pieces; a split is booked in the round of the move, like an end-of-round split.
    """
    if stats[b, S_DIRTY] == 0 and stats[b, S_COMPONENTS] == 1:
        return
    count, largest = world_components(cells, pos, x0, y0, b, wpos, stack)
    book_pieces(stats, b, count, largest, rnd)


@nb.njit(inline="always")
def book_pieces(stats, b, count, largest, rnd):
    """Record world b's piece count after a connectivity check in round ``rnd``: a change from
    one piece to several is a split; the first split's round is kept."""
    stats[b, S_DIRTY] = 0
    if count != 1:
        if stats[b, S_COMPONENTS] == 1:
            stats[b, S_SPLITS] += 1
        if stats[b, S_SPLIT] < 0:
            stats[b, S_SPLIT] = rnd
    stats[b, S_COMPONENTS] = count
    stats[b, S_LARGEST] = largest


@nb.njit(cache=True)
def fill_window(cells, pos, state, x0, y0, b, tmap, tx0, ty0):
    """Redraw world b's window from the terrain map and the module positions.

    Below the map is solid, above it empty; columns beyond its west and east edges repeat the
    edge column. Each window row is written as three runs (west of the map, over it, east of
    it) into layer 0 and copied to the other layers: the window is redrawn whenever it moves."""
    depth = cells.shape[1]
    height = cells.shape[2]
    width = cells.shape[3]
    t_h = tmap.shape[0]
    t_w = tmap.shape[1]
    left = tx0 - x0[b]  # window columns gx < left lie west of the map
    west_end = min(max(left, 0), width)
    east_start = min(max(left + t_w, west_end), width)
    for gy in range(height):
        ty = y0 + gy - ty0
        row = cells[b, 0, gy]
        if ty < 0 or ty >= t_h:
            v = 1 if ty < 0 else 0
            for gx in range(width):
                row[gx] = v
        else:
            src = tmap[ty]
            for gx in range(west_end):
                row[gx] = src[0]
            for gx in range(west_end, east_start):
                row[gx] = src[gx - left]
            for gx in range(east_start, width):
                row[gx] = src[t_w - 1]
        for z in range(1, depth):
            cells[b, z, gy, :] = row
    for i in range(pos.shape[1]):
        cells[b, pos[b, i, 2], pos[b, i, 1] - y0, pos[b, i, 0] - x0[b]] = MODULE + state[b, i]


@nb.njit(cache=True)
def end_of_round(cells, pos, state, x0, y0, stats, b, tmap, tx0, ty0, rx, ry, check_conn, wpos, stack):
    """Book-keeping after a round: connectivity, contact with the terrain, a livelock, the
    robot's bounding box, then keep the window around the robot."""
    stats[b, S_ROUNDS] += 1
    rnd = stats[b, S_ROUNDS]
    if stats[b, S_TOUCHING] == 0:
        stats[b, S_AIRBORNE_ROUNDS] += 1
        if stats[b, S_FIRST_AIRBORNE] < 0:
            stats[b, S_FIRST_AIRBORNE] = rnd
    if (
        stats[b, S_LIVELOCK] < 0
        and stats[b, S_LAST_CHANGE_ROUND] == rnd
        and rnd - stats[b, S_LAST_MOVE_ROUND] >= LIVELOCK_ROUNDS
    ):
        stats[b, S_LIVELOCK] = rnd
    if check_conn:
        if stats[b, S_DIRTY] or stats[b, S_COMPONENTS] != 1:
            count, largest = world_components(cells, pos, x0, y0, b, wpos, stack)
        else:
            count, largest = 1, pos.shape[1]
        if count == 1:
            stats[b, S_CONNECTED_ROUNDS] += 1
        book_pieces(stats, b, count, largest, rnd)
    n = pos.shape[1]
    width = cells.shape[3]
    height = cells.shape[2]
    min_x = pos[b, 0, 0]
    max_x = min_x
    min_y = pos[b, 0, 1]
    max_y = min_y
    for i in range(1, n):
        x = pos[b, i, 0]
        y = pos[b, i, 1]
        if x < min_x:
            min_x = x
        if x > max_x:
            max_x = x
        if y < min_y:
            min_y = y
        if y > max_y:
            max_y = y
    stats[b, S_MIN_X] = min_x
    stats[b, S_MAX_X] = max_x
    stats[b, S_MIN_Y] = min_y
    stats[b, S_MAX_Y] = max_y
    margin = max(rx, ry) + 2
    if max_y - y0 > height - 1 - margin:
        stats[b, S_STATUS] = STATUS_GROW_Y
        return
    if min_x - x0[b] < margin or max_x - x0[b] > width - 1 - margin:
        if max_x - min_x + 2 * margin + 2 > width:
            stats[b, S_STATUS] = STATUS_GROW_X
            return
        x0[b] = (min_x + max_x) // 2 - width // 2
        fill_window(cells, pos, state, x0, y0, b, tmap, tx0, ty0)


@nb.njit(cache=True)
def _any_rule_applies(cells, pos, x0, y0, b, forbid, rx, ry):
    for i in range(pos.shape[1]):
        if match_rule(cells, b, pos[b, i, 2], pos[b, i, 0] - x0[b], pos[b, i, 1] - y0, forbid, rx, ry) >= 0:
            return True
    return False


@nb.njit(cache=True)
def execute_in_order(cells, pos, state, stats, x0, y0, b, order, actions, new_states, log, rnd):
    """Execute world b's chosen actions in ``order``, re-checking legality at each turn.

    ``actions[i]`` is a direction, ``new_states[i]`` a state or -1 (both rows of world b). A move that is no
    longer legal when its turn comes is skipped (and counted), and so is one the support rule
    refuses (counted in ``S_REFUSED``); a state change still applies.
    Returns the number of executed moves or state changes.
    """
    logging = log.shape[1] > 0  # the RL step passes an empty log: no call per move then
    done = 0
    for step in range(order.shape[0]):
        i = order[step]
        d = actions[i]
        s = new_states[i]
        if d == 0 and s < 0:
            continue
        if d != 0:
            gx = pos[b, i, 0] - x0[b]
            gy = pos[b, i, 1] - y0
            if not _is_legal(cells, b, pos[b, i, 2], gx, gy, d):
                stats[b, S_SKIPPED] += 1
                d = 0
                if s < 0:
                    continue
        if not apply_move(cells, pos, state, stats, x0, y0, b, i, d, s):
            if s < 0:
                continue
            d = 0
            apply_move(cells, pos, state, stats, x0, y0, b, i, d, s)
        if logging:
            _log(log, stats, b, rnd, step, i, d)
        done += 1
    return done


@nb.njit(parallel=True, cache=True)
def run_rule_rounds(
    cells,
    pos,
    state,
    x0,
    y0,
    rng,
    stats,
    rule_counts,
    log,
    target_rounds,
    forbid,
    moves,
    set_states,
    rx,
    ry,
    scheduler,
    check_conn,
    tmap,
    tx0,
    ty0,
    offsets,
    kill,
    all_rules,
    use_plan,
):
    """Run every world until ``stats[b, S_ROUNDS] == target_rounds`` or its window must grow.

    ``offsets``, ``kill``, ``all_rules`` are the rule set's :class:`~ca_env.core.rules.MatchPlan`
    (turns under round-robin and async match by it when ``use_plan``); ``forbid`` serves the rest.
    """
    n_worlds = pos.shape[0]
    n = pos.shape[1]
    moves_only = True
    for k in range(moves.shape[0]):
        if moves[k] == 0:
            moves_only = False
    depth = cells.shape[1]
    height = cells.shape[2]
    width = cells.shape[3]
    flat = cells.reshape(-1)  # a view: the plan path reads cells by flat index
    deltas = np.empty(offsets.shape[0], dtype=np.int64)
    for j in range(offsets.shape[0]):
        deltas[j] = offsets[j, 1] * width + offsets[j, 0]
    async_conn = check_conn and scheduler == SCHED_ASYNC
    for b in nb.prange(n_worlds):
        if stats[b, S_STATUS] != STATUS_OK:
            continue
        order = np.empty(n, dtype=np.int64)
        where = np.empty(n, dtype=np.int64)  # plan path: flat index of each module's cell
        where_x0 = x0[b] - 1  # the window column ``where`` was computed for (none yet)
        wpos = np.empty((1, n, 3), dtype=np.int64)
        stack = np.empty(n, dtype=np.int64)
        actions = np.zeros(n, dtype=np.int64)
        new_states = np.zeros(n, dtype=np.int64)
        s = rng[b]
        while stats[b, S_ROUNDS] < target_rounds:
            rnd = stats[b, S_ROUNDS] + 1
            matched = 0
            if scheduler != SCHED_SYNC:
                # the round's turns: a fresh permutation, or n uniform draws (async); drawing
                # them up front gives the same stream as drawing turn by turn
                if scheduler == SCHED_ROUND_ROBIN:
                    for i in range(n):
                        order[i] = i
                    rng_permute(s, order)
                else:
                    for step in range(n):
                        order[step] = rng_bounded(s, n)
                if use_plan:
                    if where_x0 != x0[b]:  # first round of the call, or the window moved
                        where_x0 = x0[b]
                        for i in range(n):
                            where[i] = ((b * depth + pos[b, i, 2]) * height + pos[b, i, 1] - y0) * width + (
                                pos[b, i, 0] - where_x0
                            )
                    for step in range(n):
                        i = order[step]
                        k = _match_flat(flat, where[i], deltas, kill, all_rules)
                        if k >= 0:
                            d = moves[k]
                            if not apply_move(cells, pos, state, stats, x0, y0, b, i, d, set_states[k]):
                                continue  # refused by the support rule: the module stays
                            where[i] += _DIRS[d, 1] * width + _DIRS[d, 0]
                            rule_counts[b, k] += 1
                            matched += 1
                            _log(log, stats, b, rnd, step, i, k)
                            if async_conn and d != 0:
                                check_after_move(cells, pos, x0, y0, stats, b, rnd, wpos, stack)
                else:
                    for step in range(n):
                        i = order[step]
                        k = _fire(
                            cells, pos, state, stats, x0, y0, b, i, forbid, moves, set_states, rx, ry,
                            rule_counts, moves_only,
                        )  # fmt: skip
                        if k >= 0:
                            matched += 1
                            _log(log, stats, b, rnd, step, i, k)
                            if async_conn and moves[k] != 0:
                                check_after_move(cells, pos, x0, y0, stats, b, rnd, wpos, stack)
                # under round-robin every module was tried on the current state; async may
                # have missed the modules that could still act
                deadlocked = matched == 0 and (
                    scheduler == SCHED_ROUND_ROBIN
                    or not _any_rule_applies(cells, pos, x0, y0, b, forbid, rx, ry)
                )
            else:
                # synchronous: every module decides on the same snapshot, then moves run in a
                # random order and a move that has become illegal is skipped
                for i in range(n):
                    k = match_rule(
                        cells, b, pos[b, i, 2], pos[b, i, 0] - x0[b], pos[b, i, 1] - y0, forbid, rx, ry
                    )
                    if k >= 0:
                        matched += 1
                        actions[i] = moves[k]
                        new_states[i] = set_states[k]
                        rule_counts[b, k] += 1
                    else:
                        actions[i] = 0
                        new_states[i] = -1
                    order[i] = i
                rng_permute(s, order)
                execute_in_order(cells, pos, state, stats, x0, y0, b, order, actions, new_states, log, rnd)
                deadlocked = matched == 0
            if deadlocked and stats[b, S_DEADLOCK] < 0:
                stats[b, S_DEADLOCK] = rnd
            end_of_round(cells, pos, state, x0, y0, stats, b, tmap, tx0, ty0, rx, ry, check_conn, wpos, stack)
            if stats[b, S_STATUS] != STATUS_OK:
                break


@nb.njit(parallel=True, cache=True)
def legal_masks(cells, pos, x0, y0, out):
    """``out[b, i]`` = 9-bit legal-move mask of every module."""
    for b in nb.prange(pos.shape[0]):
        for i in range(pos.shape[1]):
            out[b, i] = legal_mask(cells, b, pos[b, i, 2], pos[b, i, 0] - x0[b], pos[b, i, 1] - y0)


@nb.njit(parallel=True, cache=True)
def count_components(cells, pos, x0, y0, out):
    """``out[b] = (components, largest)`` for every world."""
    n = pos.shape[1]
    for b in nb.prange(pos.shape[0]):
        wpos = np.empty((1, n, 3), dtype=np.int64)
        stack = np.empty(n, dtype=np.int64)
        c, big = world_components(cells, pos, x0, y0, b, wpos, stack)
        out[b, 0] = c
        out[b, 1] = big


@nb.njit(parallel=True, cache=True)
def count_touching(cells, pos, x0, y0, out):
    """``out[b]`` = modules of world b that touch the terrain (``S_TOUCHING`` from scratch)."""
    for b in nb.prange(pos.shape[0]):
        t = 0
        for i in range(pos.shape[1]):
            t += touches_terrain(cells, b, pos[b, i, 2], pos[b, i, 0] - x0[b], pos[b, i, 1] - y0)
        out[b] = t


@nb.njit(cache=True)
def draw_permutation(rng_state, n):
    """A round-robin order from one world's stream (exposed for tests and executors)."""
    order = np.arange(n)
    rng_permute(rng_state, order)
    return order


@nb.njit(cache=True)
def draw_next(rng_state):
    return rng_next(rng_state)
