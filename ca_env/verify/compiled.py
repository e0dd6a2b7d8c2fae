"""Compiled breadth-first search: the successor function of ``explore.py`` in numba.

Same model, same successor order, so the same state numbering, edges, verdicts and shortest
counterexamples as :meth:`Explorer.explore_reference` (the slow, obviously-correct Python
version, kept as the reference and cross-checked in the tests).

A state is a fixed row of ``uint64`` words instead of a big Python int: its modules sorted by
frame cell, each packed as ``cell | state << cell_bits | processed << (cell_bits + state_bits)``
(a few modules per word, fields never straddle a word), plus one word for the terrain-offset
code when the terrain is not flat. A 5x4 robot of the 5-rule set is 4 words (32 bytes). The
visited set is an open-addressing hash table of state indices (with hash fingerprints) over those rows; parents,
actions and flags are per-state arrays and edges are ``int32``/``int8`` arrays in BFS order.
The search runs in chunks so Python can grow the arrays and print progress between them.
What depends on a state's configuration alone (its row less the processed bits: the category
grid, the rule matches, each move's split test and shift) is kept from the state expanded just
before and reused when the configuration is the same, as it is for most round-robin states.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from ca_env.core.geometry import DIRECTIONS, EMPTY, MODULE
from ca_env.verify.exploration import Exploration

# Status codes of one chunk of the search.
_DONE, _GROW, _BOUND, _PAUSE = 0, 1, 2, 3
#: States whose successors are generated (and their table slots prefetched) before lookups.
_BATCH = 16

# Indices into the integer parameter vector handed to the kernel.
(
    P_W,
    P_N,
    P_FBW,
    P_CELL_BITS,
    P_STATE_BITS,
    P_RR,
    P_FW,
    P_FBITS,
    P_PAD,
    P_INVARIANT,
    P_EAST,
    P_RX,
    P_FX_LO,
    P_N_FX,
    P_CODE_WORD,
    P_PER_WORD,
    P_LIMIT,
    P_SIZE,
    P_PREFETCH,
    P_WINDOW,
    P_MARGIN,
    P_REDUCE,
    P_CEIL,
) = range(23)

_U1 = np.uint64(1)
_HASH_C1 = np.uint64(0xFF51AFD7ED558CCD)
_HASH_C2 = np.uint64(0xC4CEB9FE1A85EC53)
_HASH_SEED = np.uint64(0x9E3779B97F4A7C15)


class CompileUnsupported(Exception):
    """The rule set uses something the compiled path does not model; use the reference."""


@nb.njit(cache=True, inline="always")
def _hash_row(row, w):
    h = _HASH_SEED
    for j in range(w):
        h ^= row[j]
        h *= _HASH_C1
        h ^= h >> np.uint64(33)
    h *= _HASH_C2
    h ^= h >> np.uint64(29)
    return h


@nb.njit(cache=True, inline="always")
def _find(states, table, row, w, h):
    """(index of the state equal to row or -1, slot where it is or would go); h its hash.

    A slot holds ``fingerprint << 32 | index`` (-1 when empty): the row itself, a cache miss
    away, is only read when the fingerprint (high hash bits) matches.
    """
    mask = np.uint64(table.shape[0] - 1)
    fp = np.int64(h >> np.uint64(33))
    slot = np.int64(h & mask)
    while True:
        entry = table[slot]
        if entry < 0:
            return -1, slot
        if (entry >> 32) == fp:
            idx = entry & 0xFFFFFFFF
            same = True
            for j in range(w):
                if states[idx, j] != row[j]:
                    same = False
                    break
            if same:
                return idx, slot
        slot = (slot + 1) & (table.shape[0] - 1)


@intrinsic
def _prefetch(typingctx, arr, idx):
    """A hint to fetch ``arr[idx]`` (its cache line) ahead of use: ``llvm.prefetch``, no effect
    on results."""

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
        builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])  # read, keep, data
        return context.get_dummy_value()

    return types.void(arr, types.intp), codegen


@nb.njit(cache=True)
def _rehash(states, n_states, size):
    """A fresh table of ``size`` slots (a power of two) holding states 0 .. n_states - 1."""
    table = np.full(size, -1, np.int64)
    w = states.shape[1]
    mask = np.uint64(size - 1)
    for i in range(n_states):
        h = _hash_row(states[i], w)
        slot = np.int64(h & mask)
        while table[slot] >= 0:
            slot = (slot + 1) & (size - 1)
        table[slot] = (np.int64(h >> np.uint64(33)) << 32) | i
    return table


@nb.njit(cache=True)
def bfs_depths(parent):
    """BFS depth of every state (a parent always has a smaller index than its child)."""
    n = parent.shape[0]
    depth = np.zeros(n, np.int32)
    for i in range(1, n):
        depth[i] = depth[parent[i]] + 1
    return depth


@nb.njit(cache=True, inline="always")
def _offset_code(fx0, prm):
    if prm[P_INVARIANT]:
        return 0
    if fx0 + prm[P_PAD] - prm[P_RX] >= prm[P_EAST]:
        return 1
    return 2 + (2 * fx0 if fx0 >= 0 else -2 * fx0 - 1)


@nb.njit(cache=True, inline="always")
def _fx0_of_code(code, prm):
    if code == 0:
        return 0
    if code == 1:
        return prm[P_EAST] + prm[P_RX] - prm[P_PAD]
    z = code - 2
    return z // 2 if z % 2 == 0 else -(z + 1) // 2


@nb.njit(cache=True, inline="always")
def _encode(fld, code, row, prm):
    """Pack the module fields (sorted by cell) and the offset code into one row."""
    w = prm[P_W]
    for j in range(w):
        row[j] = np.uint64(0)
    per = prm[P_PER_WORD]
    fbw = np.uint64(prm[P_FBW])
    wi = 0
    k = 0
    sh = np.uint64(0)
    for i in range(prm[P_N]):
        row[wi] |= np.uint64(fld[i]) << sh
        k += 1
        sh += fbw
        if k == per:
            wi += 1
            k = 0
            sh = np.uint64(0)
    if prm[P_CODE_WORD]:
        row[w - 1] = np.uint64(code)


@nb.njit(cache=True, inline="always")
def _decode(row, fld, prm):
    """Module fields ``cell << (state_bits + p) | state << p | processed`` of a row; its code."""
    per = prm[P_PER_WORD]
    fbw = np.uint64(prm[P_FBW])
    fmask = (_U1 << fbw) - _U1
    wi = 0
    k = 0
    sh = np.uint64(0)
    for i in range(prm[P_N]):
        fld[i] = np.int64((row[wi] >> sh) & fmask)
        k += 1
        sh += fbw
        if k == per:
            wi += 1
            k = 0
            sh = np.uint64(0)
    if prm[P_CODE_WORD]:
        return np.int64(row[prm[P_W] - 1])
    return 0


@nb.njit(cache=True)
def _rows_to_modules(row, prm):
    """(cells, states, processed, code) of one row, for conversions outside the search."""
    n = prm[P_N]
    fld = np.empty(n, np.int64)
    code = _decode(row, fld, prm)
    pb = prm[P_RR]
    cs = prm[P_STATE_BITS] + pb
    return fld >> cs, (fld >> pb) & ((1 << prm[P_STATE_BITS]) - 1), fld & pb, code


@nb.njit(cache=True, inline="always")
def _add_cat(ex_stamp, ex_bits, q, cat, stamp):
    """Cell q may take category cat (before the round ends); True when that is new."""
    if ex_stamp[q] != stamp:
        ex_stamp[q] = stamp
        ex_bits[q] = 0
    bit = np.uint8(1 << cat)
    if ex_bits[q] & bit:
        return False
    ex_bits[q] |= bit
    return True


@nb.njit(cache=True)
def _connected(grid, start, n, fw, fbits, seen, stamp, stack):
    """Whether the modules (grid values >= MODULE) are one face-connected piece."""
    sp = 0
    stack[0] = start
    seen[start] = stamp
    sp = 1
    count = 0
    while sp > 0:
        sp -= 1
        q = stack[sp]
        count += 1
        for d in range(4):
            if d == 0:
                r = q + 1
            elif d == 1:
                r = q - 1
            elif d == 2:
                r = q + fw
            else:
                r = q - fw
            if 0 <= r < fbits and grid[r] >= MODULE and seen[r] != stamp:
                seen[r] = stamp
                stack[sp] = r
                sp += 1
    return count == n


@nb.njit(cache=True, inline="always")
def _locally_connected(grid, c_old, dest, ring, fbits):
    """Sufficient test that a connected robot stays connected when c_old's module moves to dest.

    The modules 4-adjacent to c_old (after the move, dest included) all lie in one run of
    occupied cells of c_old's 8-ring (consecutive ring cells are 4-adjacent), so every piece
    that touched c_old is still joined through the ring. False means "flood-fill to decide".
    """
    occ = 0
    need = 0
    for r in range(8):
        q = c_old + ring[r]
        if 0 <= q < fbits and grid[q] >= MODULE:
            occ |= 1 << r
            if r % 2 == 0 or q == dest:
                need |= 1 << r
    found_dest = False
    for r in range(8):
        if c_old + ring[r] == dest:
            found_dest = True
    if not found_dest:
        return False
    if occ == 255:
        return True
    start = 0
    while occ & (1 << start):
        start += 1
    run = 0
    need_run = -1
    for t in range(1, 9):
        r = (start + t) % 8
        if occ & (1 << r):
            if not occ & (1 << ((r + 7) % 8)):
                run += 1
            if need & (1 << r):
                if need_run < 0:
                    need_run = run
                elif need_run != run:
                    return False
    return True


@nb.njit(cache=True)
def _search(
    prm,
    ctr,
    budget,
    states,
    table,
    parent,
    via_cell,
    via_rule,
    via_exact,
    flags,
    edge_start,
    edge_dst,
    edge_info,
    test_start,
    test_off,
    test_mask,
    rule_off,
    rule_dx,
    rule_moves,
    rule_set,
    bases,
    win_off,
    win_reject,
):
    """Expand states from ctr[2] in index order (split states are skipped) until done or paused.

    ctr: [n_states, n_edges, head, expanded, stamp, inexact edges]. flags: bit 0 split, bit 1
    deadlock, bit 2 airborne (no module touches the terrain), bit 3 above the ceiling (a module
    at frame cell >= ``prm[P_CEIL]``, see ``Explorer.ceiling_cell``; not expanded). edge_start[u]: index of u's first
    edge (edges are grouped by source in BFS order); edge_info: ``dx << 2 | moved << 1 | exact``.

    ``prm[P_REDUCE]`` (round-robin): the partial-order reduction of ``Explorer.certainly_idle``,
    the unprocessed modules no rule can fire for before the round ends all processed in one
    step, computed the same way (a fixpoint over cells within one step of a possible writer). Returns _DONE, _GROW (arrays too small for one more batch),
    _BOUND or _PAUSE.

    Rule matching, when the rules' tested cells fit (``prm[P_WINDOW]``): the cells a module's
    rules test, ``win_off``, as one word of one-hot categories (a field of ``num_categories + 1``
    bits per cell, the last bit "outside the frame"); rule k matches when that word has no bit
    of ``win_reject[k]`` (the categories its tests refuse), one AND per rule instead of a loop of
    tests with a branch each. Otherwise the tests are looped over (``test_*``).

    States are expanded a batch at a time: the successors of up to _BATCH states are generated
    with their hashes, their table slots (and the rows the fingerprints point at) are prefetched,
    and then they are looked up and inserted one by one in the original order, so the numbering
    is exactly that of expanding one state at a time.
    """
    n = prm[P_N]
    w = prm[P_W]
    fw = prm[P_FW]
    fbits = prm[P_FBITS]
    pad = prm[P_PAD]
    rr = prm[P_RR] != 0
    pb = prm[P_RR]  # bits of the processed flag in a field (0 for async)
    cs = prm[P_STATE_BITS] + pb  # where the cell sits in a field
    smask = (1 << prm[P_STATE_BITS]) - 1
    limit = prm[P_LIMIT]
    prefetch = prm[P_PREFETCH] != 0
    n_rules = rule_off.shape[0]
    max_new = 3 * n
    bmax = _BATCH * max_new
    fld = np.empty(n, np.int64)
    cells = np.empty(n, np.int64)
    sts = np.empty(n, np.int64)
    nf = np.empty(n, np.int64)
    fire = np.empty(n, np.int64)
    cols = np.empty(n, np.int64)
    margin = prm[P_MARGIN]  # cells around the frame, category "outside", for the window word
    grid_pad = np.full(fbits + 2 * margin, (prm[P_WINDOW] >> 8) & 255, np.uint8)
    grid = grid_pad[margin : margin + fbits]
    window = (prm[P_WINDOW] & 255) != 0
    n_win = win_off.shape[0]
    fbw_win = np.uint64(prm[P_WINDOW] >> 16)
    grid_base = -1
    # the configuration last decoded (the row less processed bits) and what depends on it alone
    have_cfg = False
    cfg_row = np.zeros(w, np.uint64)
    fire_all = np.full(n, -1, np.int64)
    mv_known = np.zeros(n, np.int64)
    mv_split = np.zeros(n, np.int64)
    mv_shift = np.zeros(n, np.int64)
    fx0 = 0
    b = 0
    code = 0
    prc = np.zeros(n, np.int64)  # 1: module i is processed (round-robin)
    min1 = 0
    cnt1 = 0
    min2 = 0
    seen = np.zeros(fbits, np.int64)
    stack = np.empty(n + 1, np.int64)
    # the batch: successor rows, hashes, acting cell, rule (-1 idle), exact, split, dx
    b_rows = np.empty((bmax, w), np.uint64)
    b_hash = np.empty(bmax, np.uint64)
    b_cell = np.empty(bmax, np.int64)
    b_rule = np.empty(bmax, np.int64)
    b_exact = np.empty(bmax, np.int64)
    b_split = np.empty(bmax, np.int64)
    b_dx = np.empty(bmax, np.int64)
    b_moved = np.empty(bmax, np.int64)
    b_air = np.empty(_BATCH, np.int64)  # 1: no module of the batch's state touches the terrain
    reduce_on = rr and prm[P_REDUCE] != 0
    ceil_cell = prm[P_CEIL]
    ex_stamp = np.zeros(fbits, np.int64)  # ex_bits[q] holds for this state when == mstamp
    ex_bits = np.zeros(fbits, np.uint8)
    mstamp = 0
    inw = np.zeros(n, np.int64)  # 1: module i may fire before the round ends
    win_all = np.unique(test_off)  # every cell some rule tests (offsets)
    n_win_all = win_all.shape[0]
    cfg_air = 0
    b_count = np.empty(_BATCH + 1, np.int64)  # successors of the batch's states: b_count[j]..[j+1]
    b_dead = np.empty(_BATCH, np.int64)  # 1: a round in which no rule fires (no successors)
    tmask = np.uint64(table.shape[0] - 1)
    per = prm[P_PER_WORD]
    fbw = prm[P_FBW]
    proc_bits = np.zeros(w, np.uint64)  # the processed bits of every field, per word
    proc_word = np.empty(n, np.int64)  # module i's processed bit: word and mask (no divisions
    proc_mask = np.empty(n, np.uint64)  # per idle turn: per is not a compile-time constant)
    for i in range(n):
        proc_word[i] = i // per
        proc_mask[i] = _U1 << np.uint64((i % per) * fbw)
        if rr:
            proc_bits[i // per] |= proc_mask[i]
    col_of = np.empty(fbits, np.int64)  # column of a frame cell, without a division per module
    for c in range(fbits):
        col_of[c] = c % fw
    stamp = ctr[4]
    done_budget = 0
    ring = np.array([fw, fw + 1, 1, 1 - fw, -fw, -fw - 1, -1, fw - 1], np.int64)  # N NE E SE S SW W NW
    while ctr[2] < ctr[0]:
        if (
            min(ctr[0] + bmax, limit) > states.shape[0]
            or ctr[1] + bmax > edge_dst.shape[0]
            or 4 * (ctr[0] + bmax) > 3 * table.shape[0]
        ):
            ctr[4] = stamp
            return _GROW
        if done_budget >= budget:
            ctr[4] = stamp
            return _PAUSE
        # -- generate the successors of the next (up to) _BATCH unsplit states ---------------
        nb_ = 0
        ns_ = 0
        u = ctr[2]
        while nb_ < _BATCH and u < ctr[0]:
            if flags[u] & 9:  # split, or above the ceiling: not expanded
                u += 1
                continue
            cur = u
            b_count[nb_] = ns_
            b_dead[nb_] = 0
            decoded = False  # fld holds this row's fields (decoded when needed)
            # The configuration (the row less its processed bits) is most often the previous
            # state's (round-robin siblings that idled): its grid, columns, matches and moves
            # are then reused as they are.
            hit = have_cfg
            if hit:
                for t in range(w):
                    if (states[cur, t] & ~proc_bits[t]) != cfg_row[t]:
                        hit = False
                        break
            if not hit:
                code = _decode(states[cur], fld, prm)
                decoded = True
                fx0 = _fx0_of_code(code, prm)
                b = 0
                if not prm[P_INVARIANT]:
                    b = min(max(fx0 - prm[P_FX_LO], 0), prm[P_N_FX] - 1)
                if b != grid_base:  # the grid holds bases[grid_base] outside the modules' cells
                    grid[:] = bases[b]
                    grid_base = b
                elif have_cfg:
                    for i in range(n):
                        grid[cells[i]] = bases[b, cells[i]]
                min1 = fbits  # smallest module column, how many modules have it, next smallest
                cnt1 = 0
                min2 = fbits
                for i in range(n):
                    c = fld[i] >> cs
                    cells[i] = c
                    sts[i] = (fld[i] >> pb) & smask
                    grid[c] = MODULE + sts[i]
                    col = col_of[c]
                    cols[i] = col
                    if col < min1:
                        min2 = min1
                        min1 = col
                        cnt1 = 1
                    elif col == min1:
                        cnt1 += 1
                    elif col < min2:
                        min2 = col
                for i in range(n):  # every module, processed or not: the match is the config's
                    fire_all[i] = -1
                    mv_known[i] = 0
                    c = cells[i]
                    if window:
                        x = np.uint64(0)
                        q0 = c + margin
                        sh_w = np.uint64(0)
                        for j in range(n_win):
                            x |= (_U1 << np.uint64(grid_pad[q0 + win_off[j]])) << sh_w
                            sh_w += fbw_win
                        for k in range(n_rules):
                            if (x & win_reject[k]) == 0:
                                fire_all[i] = k
                                break
                        continue
                    for k in range(n_rules):
                        ok = True
                        for j in range(test_start[k], test_start[k + 1]):
                            q = c + test_off[j]
                            if q < 0 or q >= fbits or not ((test_mask[j] >> np.uint64(grid[q])) & _U1):
                                ok = False
                                break
                        if ok:
                            fire_all[i] = k
                            break
                cfg_air = 1
                for i in range(n):
                    c = cells[i]
                    if grid[c + 1] == 1 or grid[c - 1] == 1 or grid[c + fw] == 1 or grid[c - fw] == 1:
                        cfg_air = 0  # a face neighbour is floor or obstacle (OBSTACLE == 1)
                        break
                for t in range(w):
                    cfg_row[t] = states[cur, t] & ~proc_bits[t]
                have_cfg = True
            n_proc = 0
            matched = False
            for i in range(n):
                prc[i] = 1 if rr and (states[cur, proc_word[i]] & proc_mask[i]) else 0
                if prc[i]:
                    n_proc += 1
                    fire[i] = -1  # processed: it cannot act before the round ends
                else:
                    fire[i] = fire_all[i]
                    if fire[i] >= 0:
                        matched = True
            nb_ += 1
            u += 1
            b_air[nb_ - 1] = cfg_air
            if rr and n_proc == 0 and not matched:
                b_dead[nb_ - 1] = 1  # a whole round in which no rule fires
                continue
            if reduce_on:
                # the fixpoint of Explorer.certainly_idle: ex_bits[q] (when ex_stamp[q] ==
                # mstamp) are the categories cell q may take besides its own before the round
                # ends; inw[i]: module i may fire
                mstamp += 1
                for i in range(n):
                    inw[i] = 0
                changed = True
                first_pass = True
                while changed:
                    changed = False
                    for i in range(n):
                        if prc[i]:
                            continue
                        c = cells[i]
                        if not (first_pass and fire[i] >= 0):
                            dirty = False
                            for j in range(n_win_all):
                                q = c + win_all[j]
                                if 0 <= q < fbits and ex_stamp[q] == mstamp:
                                    dirty = True
                                    break
                            if not dirty and fire[i] < 0:
                                continue  # its window is as now, and no rule matches it now
                        for k in range(n_rules):
                            ok = True
                            for j in range(test_start[k], test_start[k + 1]):
                                q = c + test_off[j]
                                if q < 0 or q >= fbits:
                                    ok = False
                                    break
                                pm = np.uint64(1) << np.uint64(grid[q])
                                if ex_stamp[q] == mstamp:
                                    pm |= np.uint64(ex_bits[q])
                                if (test_mask[j] & pm) == 0:
                                    ok = False
                                    break
                            if not ok:
                                continue
                            inw[i] = 1
                            if rule_moves[k] != 0:
                                st_d = sts[i] if rule_set[k] < 0 else rule_set[k]
                                changed |= _add_cat(ex_stamp, ex_bits, c, EMPTY, mstamp)
                                changed |= _add_cat(ex_stamp, ex_bits, c + rule_off[k], MODULE + st_d, mstamp)
                            elif rule_set[k] >= 0:
                                changed |= _add_cat(ex_stamp, ex_bits, c, MODULE + rule_set[k], mstamp)
                    first_pass = False
                n_idle = 0
                first = -1
                for i in range(n):
                    if not prc[i] and not inw[i]:
                        n_idle += 1
                        if first < 0:
                            first = i
                if n_idle > 0:  # one step processes every module that idles whatever the order
                    out = b_rows[ns_]
                    for t in range(w):
                        out[t] = states[cur, t]
                    if n_proc + n_idle == n:
                        for t in range(w):
                            out[t] &= ~proc_bits[t]
                    else:
                        for i in range(n):
                            if not prc[i] and not inw[i]:
                                out[proc_word[i]] |= proc_mask[i]
                    b_cell[ns_] = cells[first]
                    b_rule[ns_] = -1
                    b_exact[ns_] = 1
                    b_split[ns_] = 0
                    b_dx[ns_] = 0
                    b_moved[ns_] = 0
                    ns_ += 1
                    continue
            for k in range(n_rules):
                moves = rule_moves[k] != 0
                for i in range(n):
                    if fire[i] != k:
                        continue
                    dest = cells[i] + rule_off[k]
                    if not decoded:
                        _decode(states[cur], fld, prm)
                        decoded = True
                    for m in range(n):
                        nf[m] = fld[m]
                    st_new = sts[i] if rule_set[k] < 0 else rule_set[k]
                    nf[i] = (dest << cs) | (st_new << pb) | pb
                    if rr and n_proc + 1 == n:
                        for m in range(n):
                            nf[m] &= ~1  # the round is over
                    split = False
                    shift = 0
                    if moves:
                        if not mv_known[i]:  # the move's split and shift: the config's too
                            grid[cells[i]] = bases[b, cells[i]]
                            grid[dest] = MODULE
                            sp_ = False
                            if not _locally_connected(grid, cells[i], dest, ring, fbits):
                                stamp += 1
                                sp_ = not _connected(grid, dest, n, fw, fbits, seen, stamp, stack)
                            grid[dest] = bases[b, dest]
                            grid[cells[i]] = MODULE + sts[i]
                            mincol = min2 if (cols[i] == min1 and cnt1 == 1) else min1
                            mincol = min(mincol, cols[i] + rule_dx[k])
                            mv_split[i] = 1 if sp_ else 0
                            mv_shift[i] = mincol - pad
                            mv_known[i] = 1
                        split = mv_split[i] != 0
                        shift = mv_shift[i]
                        # keep the modules sorted by cell: move entry i to its place
                        j = i
                        while j > 0 and nf[j - 1] > nf[j]:
                            nf[j - 1], nf[j] = nf[j], nf[j - 1]
                            j -= 1
                        while j < n - 1 and nf[j + 1] < nf[j]:
                            nf[j + 1], nf[j] = nf[j], nf[j + 1]
                            j += 1
                        if shift != 0:
                            delta = shift << cs
                            for m in range(n):
                                nf[m] -= delta
                    new_code = _offset_code(fx0 + shift, prm)
                    n_emit = 1
                    exact = 1
                    if code == 1 and new_code != 1:
                        n_emit = 2  # see Explorer.successors: both successors, marked inexact
                        exact = 0
                    for e in range(n_emit):
                        _encode(nf, new_code if e == 0 else 1, b_rows[ns_], prm)
                        b_cell[ns_] = cells[i]
                        b_rule[ns_] = k
                        b_exact[ns_] = exact
                        b_split[ns_] = (1 if split else 0) | (8 if moves and dest >= ceil_cell else 0)
                        b_dx[ns_] = rule_dx[k]
                        b_moved[ns_] = 1 if moves else 0
                        ns_ += 1
            if rr:
                # A module no rule fires for: only its processed bit changes (or, when it is the
                # round's last, every processed bit clears), so the row is edited word-wise.
                ends = n_proc + 1 == n
                for i in range(n):
                    if prc[i] or fire[i] >= 0:
                        continue
                    out = b_rows[ns_]
                    for t in range(w):
                        out[t] = states[cur, t]
                    if ends:
                        for t in range(w):
                            out[t] &= ~proc_bits[t]
                    else:
                        out[proc_word[i]] |= proc_mask[i]
                    b_cell[ns_] = cells[i]
                    b_rule[ns_] = -1
                    b_exact[ns_] = 1
                    b_split[ns_] = 0
                    b_dx[ns_] = 0
                    b_moved[ns_] = 0
                    ns_ += 1
        b_count[nb_] = ns_
        u_end = u
        # -- hashes, and prefetches of the slots and of the rows they point at --------------
        for s in range(ns_):
            b_hash[s] = _hash_row(b_rows[s], w)
        if prefetch:
            for s in range(ns_):
                _prefetch(table, np.int64(b_hash[s] & tmask))
            for s in range(ns_):
                entry = table[np.int64(b_hash[s] & tmask)]
                if entry >= 0 and (entry >> 32) == np.int64(b_hash[s] >> np.uint64(33)):
                    _prefetch(states, entry & 0xFFFFFFFF)
        # -- look up and insert in order -------------------------------------------------------
        j = 0
        for u in range(ctr[2], u_end):
            if flags[u] & 9:
                edge_start[u] = ctr[1]
                ctr[2] += 1
                continue
            edge_start[u] = ctr[1]
            done_budget += 1
            ctr[3] += 1
            if b_air[j]:
                flags[u] |= 4
            if b_dead[j]:
                flags[u] |= 2
                ctr[2] += 1
                j += 1
                continue
            for s in range(b_count[j], b_count[j + 1]):
                v, slot = _find(states, table, b_rows[s], w, b_hash[s])
                if v < 0:
                    if ctr[0] >= limit:
                        ctr[4] = stamp
                        return _BOUND
                    v = ctr[0]
                    ctr[0] += 1
                    for t in range(w):
                        states[v, t] = b_rows[s, t]
                    table[slot] = (np.int64(b_hash[s] >> np.uint64(33)) << 32) | v
                    parent[v] = u
                    via_cell[v] = b_cell[s]
                    via_rule[v] = b_rule[s]
                    via_exact[v] = b_exact[s]
                    flags[v] = b_split[s]
                ed = ctr[1]
                edge_dst[ed] = v
                edge_info[ed] = (b_dx[s] << 2) | (b_moved[s] << 1) | b_exact[s]
                ctr[5] += 1 - b_exact[s]
                ctr[1] += 1
            if b_count[j] == b_count[j + 1]:
                flags[u] |= 2
            ctr[2] += 1
            j += 1
    ctr[4] = stamp
    return _DONE


class CompiledSpace:
    """Packing and kernel inputs for one :class:`Explorer` (same frame, codes and rule order)."""

    def __init__(self, explorer: Any) -> None:  # an explore.Explorer (which imports this module)
        ex = explorer
        rules = ex.rules
        self.explorer = ex
        n = ex.n_modules
        cell_bits = max(1, int(ex.fbits - 1).bit_length())
        state_bits = int(ex.n_states - 1).bit_length()
        fbw = cell_bits + state_bits + (1 if ex.round_robin else 0)
        per = 64 // fbw
        code_word = 0 if ex.zones.invariant else 1
        self.n_words = -(-n // per) + code_word
        self.fbw, self.cell_bits, self.state_bits, self.per = fbw, cell_bits, state_bits, per
        # Rules: flattened tests (frame-bit offset, allowed-category bit mask), first match wins.
        starts, offs, masks = [0], [], []
        n_cats = rules.num_categories
        if n_cats > 64:
            raise CompileUnsupported("more than 64 cell categories")
        for tests_k, rule in zip(ex.rule_tests, rules.rules, strict=True):
            # Tests that reject modules first: inside the robot they fail at once (the tests
            # are ANDed, so their order changes the speed only).
            tests = [
                (len(allowed & set(range(MODULE, n_cats))), dy * ex.fw + dx, sum(1 << c for c in allowed))
                for (dx, dy), allowed in sorted(rule.cells.items())
                if len(allowed) != n_cats
            ]
            for _, off, mask in sorted(tests, key=lambda t: t[0]):
                offs.append(off)
                masks.append(mask)
            starts.append(len(offs))
            assert starts[-1] - starts[-2] == len(tests_k)
            if rule.move != 0:
                dx, dy = (int(v) for v in DIRECTIONS[rule.move])
                if rule.cells.get((dx, dy)) != frozenset({EMPTY}):
                    raise CompileUnsupported(f"rule {rule.name} moves into a cell not tested empty")
        # The window word (see _search): every cell some rule tests, one-hot category fields.
        win = sorted({o for o in offs})
        field = n_cats + 1  # the categories and "outside the frame"
        if len(win) * field <= 64:
            reject = []
            for k in range(len(starts) - 1):
                bad = 0
                for j in range(starts[k], starts[k + 1]):
                    pos = win.index(offs[j]) * field
                    bad |= (((1 << field) - 1) & ~masks[j]) << pos
                reject.append(bad)
            self.win_off = np.array(win, np.int64)
            self.win_reject = np.array(reject, np.uint64)
            window = 1 | n_cats << 8 | field << 16
        else:
            self.win_off = np.zeros(0, np.int64)
            self.win_reject = np.zeros(0, np.uint64)
            window = n_cats << 8
        self.test_start = np.array(starts, np.int64)
        self.test_off = np.array(offs, np.int64)
        self.test_mask = np.array(masks, np.uint64)
        self.rule_off = np.array([m[0] for m in ex.rule_moves], np.int64)
        self.rule_dx = np.array([m[1] for m in ex.rule_moves], np.int8)
        self.rule_moves = np.array([m[2] for m in ex.rule_moves], np.int8)
        self.rule_set = np.array([m[3] for m in ex.rule_moves], np.int64)
        # Obstacle grids, one per frame position that can differ (the map's edge columns repeat).
        if ex.zones.invariant:
            fx_lo, fx_range = 0, [0]
        else:
            fx_lo = ex.terrain.x_min - ex.fw
            fx_range = list(range(fx_lo, ex.terrain.x_min + ex.terrain.width + 1))
        bases = np.zeros((len(fx_range), ex.fbits), np.uint8)
        for r, fx0 in enumerate(fx_range):
            board = ex.obstacle_board(fx0)
            bits = np.frombuffer(board.to_bytes(-(-ex.fbits // 8) + 1, "little"), np.uint8)
            solid = np.unpackbits(bits, bitorder="little")[: ex.fbits].astype(bool)
            bases[r, solid] = 1  # OBSTACLE
        self.bases = bases
        self.prm = np.zeros(23, np.int64)
        p = self.prm
        p[P_W], p[P_N], p[P_FBW], p[P_CELL_BITS], p[P_STATE_BITS] = (
            self.n_words,
            n,
            fbw,
            cell_bits,
            state_bits,
        )
        p[P_RR], p[P_FW], p[P_FBITS], p[P_PAD] = int(ex.round_robin), ex.fw, ex.fbits, ex.pad
        p[P_INVARIANT], p[P_EAST], p[P_RX] = int(ex.zones.invariant), ex.zones.east, ex.rx
        p[P_FX_LO], p[P_N_FX], p[P_CODE_WORD], p[P_PER_WORD] = fx_lo, len(fx_range), code_word, per
        p[P_PREFETCH] = 1
        p[P_WINDOW] = window
        p[P_MARGIN] = max([abs(o) for o in offs], default=0)
        p[P_REDUCE] = int(ex.reduce)
        p[P_CEIL] = ex.ceiling_cell

    @property
    def key_bytes(self) -> int:
        """Bytes of one packed state."""
        return 8 * self.n_words

    # -- conversion to and from the reference's Python-int keys ------------------------------
    def row_of_key(self, key: int) -> np.ndarray:
        boards, proc, code = self.explorer.unpack(key)
        items = []
        for s, board in enumerate(boards):
            bb = board
            while bb:
                low = bb & -bb
                items.append((low.bit_length() - 1, s, 1 if proc & low else 0))
                bb ^= low
        items.sort()
        pb = int(self.explorer.round_robin)
        cs = self.state_bits + pb
        fld = np.array([(c << cs) | (st << pb) | (q & pb) for c, st, q in items], np.int64)
        row = np.zeros(self.n_words, np.uint64)
        _encode(fld, code, row, self.prm)
        return row

    def key_of_row(self, row: np.ndarray) -> int:
        cells, sts, prs, code = _rows_to_modules(np.asarray(row, np.uint64), self.prm)
        boards = [0] * self.explorer.n_states
        proc = 0
        for c, s, q in zip(cells.tolist(), sts.tolist(), prs.tolist(), strict=True):
            boards[s] |= 1 << c
            if q:
                proc |= 1 << c
        return self.explorer.pack(boards, proc, int(code))

    # -- search ------------------------------------------------------------------------------
    def explore(
        self, max_states: int | None = None, progress: Callable[[dict], None] | None = None
    ) -> Exploration:
        """Breadth-first search from the start, compiled; split states are not expanded."""
        t0 = time.perf_counter()
        n = self.explorer.n_modules
        w = self.n_words
        limit = max_states if max_states is not None else 2**31 - 1
        limit = min(limit, 2**31 - 1)
        self.prm[P_LIMIT] = limit
        bmax = _BATCH * 3 * n  # the most states and edges one batch of expansions adds
        cap = min(limit, (1 << 12) + bmax)
        ecap = 4 * cap + bmax
        states = np.zeros((cap, w), np.uint64)
        parent = np.empty(cap, np.int32)
        via_cell = np.empty(cap, np.int16)  # frame cells < 2**15 (Explorer checks)
        via_rule = np.empty(cap, np.int8)
        via_exact = np.empty(cap, np.int8)
        flags = np.zeros(cap, np.uint8)
        edge_start = np.empty(cap + 1, np.int64)
        edge_dst = np.empty(ecap, np.int32)
        edge_info = np.empty(ecap, np.int8)
        states[0] = self.row_of_key(self.explorer.start_key())
        table = _rehash(states, 1, _pow2(2 * (1 + bmax)))
        parent[0], via_cell[0], via_rule[0], via_exact[0], flags[0] = -1, -1, -1, 1, 0
        ctr = np.array([1, 0, 0, 0, 0, 0], np.int64)
        complete = True
        budget = 1 << 16
        # A call that expands nothing (budget 0): numba loads the compiled kernel from its cache
        # on a process's first call, which is not search time; it is timed apart.
        t_load = time.perf_counter()
        _search(
            self.prm, ctr, 0, states, table, parent, via_cell, via_rule, via_exact, flags,
            edge_start, edge_dst, edge_info, self.test_start, self.test_off,
            self.test_mask, self.rule_off, self.rule_dx, self.rule_moves, self.rule_set, self.bases,
            self.win_off, self.win_reject,
        )  # fmt: skip
        load_seconds = time.perf_counter() - t_load
        last = t0
        while True:
            status = _search(
                self.prm, ctr, budget, states, table, parent, via_cell, via_rule, via_exact, flags,
                edge_start, edge_dst, edge_info, self.test_start, self.test_off,
                self.test_mask, self.rule_off, self.rule_dx, self.rule_moves, self.rule_set, self.bases,
                self.win_off, self.win_reject,
            )  # fmt: skip
            if status == _DONE:
                break
            if status == _BOUND:
                complete = False
                break
            if status == _GROW:
                ns, ne = int(ctr[0]), int(ctr[1])
                if min(ns + bmax, limit) > states.shape[0]:
                    new_cap = min(_grown_size(states.shape[0]), limit)
                    new_cap = max(new_cap, min(ns + bmax, limit))
                    for a in (states, parent, via_cell, via_rule, via_exact, flags):
                        _resize(a, new_cap)
                    _resize(edge_start, new_cap + 1)
                if ne + bmax > edge_dst.shape[0]:
                    new_e = max(_grown_size(edge_dst.shape[0]), ne + bmax)
                    _resize(edge_dst, new_e)
                    _resize(edge_info, new_e)
                if 4 * (ns + bmax) > 3 * table.shape[0]:  # at most 3/4 full
                    size = _pow2(4 * (ns + bmax) // 3 + 1)
                    table = None  # free before the bigger one is built
                    table = _rehash(states, ns, size)
            now = time.perf_counter()
            if progress is not None and now - last >= 1.0:
                last = now
                progress(
                    {
                        "states": int(ctr[0]),
                        "transitions": int(ctr[1]),
                        "frontier": int(ctr[0] - ctr[2]),
                        "seconds": now - t0,
                    }
                )
        ns, ne = int(ctr[0]), int(ctr[1])
        # States not expanded (the bound stopped the search at ctr[2]) have no edges.
        edge_start[int(ctr[2]) + (0 if complete else 1) : ns + 1] = ne
        held = sum(
            a.nbytes
            for a in (
                states,
                table,
                parent,
                via_cell,
                via_rule,
                via_exact,
                flags,
                edge_start,
                edge_dst,
                edge_info,
            )
        )
        # Bytes per state: what the arrays hold per stored state and edge (their spare capacity
        # is not counted, the hash table is, at its actual size).
        used = ns * (8 * w + 4 + 2 + 1 + 1 + 1 + 8) + ne * (4 + 1) + table.nbytes
        del table
        indptr = edge_start[: ns + 1]
        info = edge_info[:ne]
        seconds = time.perf_counter() - t0 - load_seconds
        return Exploration(
            rules=self.explorer.rules,
            shape=self.explorer.shape,
            terrain=self.explorer.terrain,
            scheduler=self.explorer.scheduler,
            keys=KeyView(self, states[:ns]),
            parent=parent[:ns],
            via_cell=via_cell[:ns],
            via_rule=via_rule[:ns],
            edge_src=EdgeColumn(ne, lambda idx: np.searchsorted(indptr, idx, side="right") - 1, indptr),
            edge_dst=edge_dst[:ne],
            edge_dx=EdgeColumn(ne, lambda idx: info[idx] >> 2),
            split_states=np.nonzero(flags[:ns] & 1)[0],
            deadlock_states=np.nonzero(flags[:ns] & 2)[0],
            complete=complete,
            via_exact=via_exact[:ns],
            edge_exact=EdgeColumn(ne, lambda idx: info[idx] & 1),
            seconds=seconds,
            bytes_per_state=used / max(1, ns),
            expanded=int(ctr[3]),
            info={"key_bytes": self.key_bytes, "held_bytes": held, "load_seconds": load_seconds},
            edge_indptr=indptr,
            edge_weight=(info, 2),
            all_exact=int(ctr[5]) == 0,
            airborne_states=np.nonzero(flags[:ns] & 4)[0],
            ceiling_states=np.nonzero(flags[:ns] & 8)[0],
            edge_moved=EdgeColumn(ne, lambda idx: (info[idx] >> 1) & 1),
        )


class EdgeColumn(Sequence):
    """One per-edge column computed on access from the compact arrays the search keeps.

    The compiled search stores per edge only its target and one byte ``dx << 1 | exact``, and
    per state where its edges start (edges are grouped by source); ``edge_src``, ``edge_dx`` and
    ``edge_exact`` are these views, so they cost nothing until asked for.
    ``np.asarray(column)`` builds the whole column (``indptr`` given: the sources by repeat).
    """

    def __init__(self, length: int, take: Callable[[Any], Any], indptr: np.ndarray | None = None) -> None:
        self.length, self.take, self.indptr = length, take, indptr

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i):
        if isinstance(i, slice):
            return self.take(np.arange(self.length)[i])
        if isinstance(i, (int, np.integer)):
            if not -self.length <= i < self.length:
                raise IndexError(i)
            return int(self.take(int(i) % self.length))
        return self.take(np.asarray(i, np.int64))

    def __iter__(self) -> Iterator[int]:
        yield from np.asarray(self).tolist()

    def __array__(self, dtype=None, copy=None):
        if self.indptr is not None:
            out = np.repeat(np.arange(len(self.indptr) - 1, dtype=np.int32), np.diff(self.indptr))
        else:
            out = self.take(np.arange(self.length))
        return out if dtype is None else out.astype(dtype)


class KeyView(Sequence):
    """The packed rows seen as the reference's Python-int keys (converted on access)."""

    def __init__(self, space: CompiledSpace, rows: np.ndarray) -> None:
        self.space, self.rows = space, rows

    def __len__(self) -> int:
        return self.rows.shape[0]

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self.space.key_of_row(r) for r in self.rows[i]]
        return self.space.key_of_row(self.rows[int(i)])

    def __iter__(self) -> Iterator[int]:
        for r in self.rows:
            yield self.space.key_of_row(r)


def _pow2(x: int) -> int:
    return 1 << max(4, int(x - 1).bit_length())


def _grown_size(cap: int) -> int:
    """Doubling while small, then by a quarter (a 5x4 run holds ~0.45G edges)."""
    return 2 * cap if cap < 1 << 24 else cap + cap // 4


def _resize(a: np.ndarray, cap: int) -> None:
    """Grow ``a`` in place to ``cap`` rows: ``realloc``, which for large blocks moves pages
    (``mremap``) instead of copying, so old and new never both take memory."""
    a.resize((cap, *a.shape[1:]), refcheck=False)
