"""The compiled RL step: externally chosen actions executed, then the new observations.

Schedule "round" (and "spaced"): :func:`execute_round` runs actions chosen on the round's
opening state in a fresh random order per world; a move that is no longer legal at its turn is
skipped (and counted). The env views and the sync scheduler of
:class:`ca_env.policies.PolicyRunner` go through it. Schedule "turns" (the paper's):
:func:`turns_step` executes the batch of turns :func:`select_turns` chose, in schedule order,
and closes the round when every module has had its turn.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ca_env.core import kernels as K
from ca_env.core.geometry import NUM_ACTIONS
from ca_env.core.observe import observe_world
from ca_env.core.rng import rng_permute

#: an empty move log, for steps that record none
NO_LOG = np.zeros((1, 0, 4), dtype=np.int64)


@nb.njit(inline="always")
def decode_action(a, legal_bits, current_state, num_states):
    """An env action -> (direction, new state or -1, 1 if the move was masked out).

    Action ``a`` moves in direction ``a % 9`` and (with several states) takes state ``a // 9``;
    a masked-out move becomes "stay" while its state change still applies."""
    d = a % NUM_ACTIONS
    s = -1
    if num_states > 1:
        s = a // NUM_ACTIONS
        if s == current_state:
            s = -1
    if (legal_bits >> d) & 1 == 0:
        return 0, s, 1
    return d, s, 0


@nb.njit(cache=True, inline="always")
def execute_round(
    b, cells, pos, state, x0, y0, rng, stats, log, directions, new_states, tmap, tx0, ty0, rx, ry, check_conn
):
    """World b: the chosen (direction, new state) of every module, in a fresh random order."""
    n = pos.shape[1]
    order = np.empty(n, dtype=np.int64)
    wpos = np.empty((1, n, 3), dtype=np.int64)
    stack = np.empty(n, dtype=np.int64)
    _execute_round_in(
        b, cells, pos, state, x0, y0, rng, stats, log, directions, new_states,
        tmap, tx0, ty0, rx, ry, check_conn, order, wpos, stack,
    )  # fmt: skip


@nb.njit(inline="always")
def _execute_round_in(
    b, cells, pos, state, x0, y0, rng, stats, log, directions, new_states,
    tmap, tx0, ty0, rx, ry, check_conn, order, wpos, stack,
):  # fmt: skip
    """:func:`execute_round` with its scratch arrays given: ``order`` and ``stack`` (N,),
    ``wpos`` (1, N, 3), every entry written before it is read."""
    n = pos.shape[1]
    for i in range(n):
        order[i] = i
    rng_permute(rng[b], order)
    K.execute_in_order(
        cells, pos, state, stats, x0, y0, b, order, directions, new_states, log, stats[b, K.S_ROUNDS] + 1
    )
    K.end_of_round(cells, pos, state, x0, y0, stats, b, tmap, tx0, ty0, rx, ry, check_conn, wpos, stack)


@nb.njit(parallel=True, cache=True)
def execute_actions(
    cells, pos, state, x0, y0, rng, stats, log, actions, new_states, tmap, tx0, ty0, rx, ry, check_conn
):
    """One round of externally chosen (B, N) directions and new states for every world."""
    for b in nb.prange(pos.shape[0]):
        execute_round(
            b, cells, pos, state, x0, y0, rng, stats, log, actions[b], new_states[b],
            tmap, tx0, ty0, rx, ry, check_conn,
        )  # fmt: skip


@nb.njit(inline="always")
def _scratch(n):
    """Working space of one world's round of n modules: directions, new states, order and
    flood-fill stack (N,) int64, window positions (1, N, 3) int64."""
    return (
        np.empty(n, dtype=np.int64),
        np.empty(n, dtype=np.int64),
        np.empty(n, dtype=np.int64),
        np.empty((1, n, 3), dtype=np.int64),
        np.empty(n, dtype=np.int64),
    )


@nb.njit(inline="always")
def _round_of_world(
    b, cells, pos, state, x0, y0, rng, stats, log, actions, legal, num_states,
    tmap, tx0, ty0, rx, ry, check_conn, radius, nbits, obs, mask, new_legal, illegal, before,
    directions, new_states, order, wpos, stack,
):  # fmt: skip
    """World b's round: decode and mask its actions, execute them in a fresh random order
    (:func:`execute_round`), book-keep, observe. The last five arrays are working space
    (:func:`_scratch`), overwritten before they are read, so one set serves every world."""
    n = pos.shape[1]
    masked_out = 0
    for i in range(n):
        d, s, masked = decode_action(actions[b, i], legal[b, i], state[b, i], num_states)
        directions[i] = d
        new_states[i] = s
        masked_out += masked
    illegal[b] = masked_out
    before[b, 0] = stats[b, K.S_SUM_X]
    before[b, 1] = stats[b, K.S_SKIPPED]
    _execute_round_in(
        b, cells, pos, state, x0, y0, rng, stats, log, directions, new_states,
        tmap, tx0, ty0, rx, ry, check_conn, order, wpos, stack,
    )  # fmt: skip
    if stats[b, K.S_STATUS] == K.STATUS_OK:
        observe_world(cells, pos, x0, y0, b, radius, nbits, num_states, obs, mask, new_legal)


@nb.njit(parallel=True, cache=True)
def round_and_observe(
    cells, pos, state, x0, y0, rng, stats, log, actions, legal, num_states,
    tmap, tx0, ty0, rx, ry, check_conn, radius, nbits, obs, mask, new_legal, illegal, before,
):  # fmt: skip
    """The RL step of every world on numba's thread team (one fork/join per step)."""
    for b in nb.prange(pos.shape[0]):
        directions, new_states, order, wpos, stack = _scratch(pos.shape[1])  # one set per world
        _round_of_world(
            b, cells, pos, state, x0, y0, rng, stats, log, actions, legal, num_states,
            tmap, tx0, ty0, rx, ry, check_conn, radius, nbits, obs, mask, new_legal, illegal, before,
            directions, new_states, order, wpos, stack,
        )  # fmt: skip


@nb.njit(cache=True)
def round_and_observe_serial(
    cells, pos, state, x0, y0, rng, stats, log, actions, legal, num_states,
    tmap, tx0, ty0, rx, ry, check_conn, radius, nbits, obs, mask, new_legal, illegal, before,
):  # fmt: skip
    """:func:`round_and_observe` on the calling thread (one world: no thread team to start)."""
    directions, new_states, order, wpos, stack = _scratch(pos.shape[1])  # one set for every world
    for b in range(pos.shape[0]):
        _round_of_world(
            b, cells, pos, state, x0, y0, rng, stats, log, actions, legal, num_states,
            tmap, tx0, ty0, rx, ry, check_conn, radius, nbits, obs, mask, new_legal, illegal, before,
            directions, new_states, order, wpos, stack,
        )  # fmt: skip


@nb.njit(cache=True)
def begin_round(rng, b, turn_order):
    """World b's round-robin order: a fresh permutation from its stream (the simulator's draw)."""
    n = turn_order.shape[1]
    for t in range(n):
        turn_order[b, t] = t
    rng_permute(rng[b], turn_order[b])


@nb.njit(cache=True)
def select_turns(pos, b, turn_order, next_turn, reach, active, active_count):
    """Mark the next turns of world b that can act on one shared observation.

    Taken greedily in schedule order while each module is more than ``reach`` cells (Chebyshev,
    same layer) from every module taken before it, so no earlier move of the batch changes what
    a later one sees: each acts exactly as it would at its own turn.
    """
    n = turn_order.shape[1]
    for i in range(n):
        active[b, i] = False
    start = next_turn[b]
    k = 0
    while start + k < n:
        i = turn_order[b, start + k]
        free = True
        for j in range(k):
            o = turn_order[b, start + j]
            if (
                pos[b, o, 2] == pos[b, i, 2]
                and abs(pos[b, o, 0] - pos[b, i, 0]) <= reach
                and abs(pos[b, o, 1] - pos[b, i, 1]) <= reach
            ):
                free = False
                break
        if not free:
            break
        active[b, i] = True
        k += 1
    active_count[b] = k


@nb.njit(cache=True)
def turns_step(
    cells, pos, state, x0, y0, rng, stats, log, actions, legal, num_states,
    tmap, tx0, ty0, rx, ry, check_conn, turn_order, next_turn, active, active_count, reach,
    illegal, before, round_ended,
):  # fmt: skip
    """The paper's schedule as an RL step: the active turns of each world act in schedule order;
    a world whose round is complete closes it and draws the next order; the next active turns
    are selected. Observation is left to the caller (the window may have to grow first)."""
    n = pos.shape[1]
    directions = np.zeros(n, dtype=np.int64)
    new_states = np.full(n, -1, dtype=np.int64)
    wpos = np.empty((1, n, 3), dtype=np.int64)
    stack = np.empty(n, dtype=np.int64)
    for b in range(pos.shape[0]):
        before[b, 0] = stats[b, K.S_SUM_X]
        before[b, 1] = stats[b, K.S_SKIPPED]
        start = next_turn[b]
        count = active_count[b]
        masked_out = 0
        for t in range(start, start + count):
            i = turn_order[b, t]
            d, s, masked = decode_action(actions[b, i], legal[b, i], state[b, i], num_states)
            directions[i] = d
            new_states[i] = s
            masked_out += masked
        illegal[b] = masked_out
        K.execute_in_order(
            cells, pos, state, stats, x0, y0, b, turn_order[b, start : start + count], directions,
            new_states, log, stats[b, K.S_ROUNDS] + 1,
        )  # fmt: skip
        for t in range(start, start + count):
            i = turn_order[b, t]
            directions[i] = 0
            new_states[i] = -1
        next_turn[b] = start + count
        round_ended[b] = next_turn[b] >= n
        if round_ended[b]:
            K.end_of_round(
                cells, pos, state, x0, y0, stats, b, tmap, tx0, ty0, rx, ry, check_conn, wpos, stack
            )
            next_turn[b] = 0
            begin_round(rng, b, turn_order)
        select_turns(pos, b, turn_order, next_turn, reach, active, active_count)
