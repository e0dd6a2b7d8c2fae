"""Cycle analysis of the explored graph: which cycles fail to move the robot east.

Edges carry the x displacement of their move (the change in the sum of module x). On the
translation-reduced graph a cycle's total is N times the net translation it stands for, so a
cycle with total <= 0 is a livelock that stays put or drifts west. Deciding whether one exists:

1. Strongly connected components (iterative Tarjan, compiled): every cycle lies in one SCC.
2. Potentials pi on the edges inside SCCs with ``w + pi[u] - pi[v] >= 0`` for all of them
   (pi = 0 when no such edge is negative; otherwise Bellman-Ford from a virtual source, which
   fails exactly when a negative cycle exists, and then that cycle is the counterexample).
3. With such potentials every cycle's total equals the sum of its reduced weights, all >= 0,
   so a cycle of total 0 uses only edges of reduced weight 0: a zero cycle exists iff the
   subgraph of those edges has a cycle (a second SCC pass: a component of >= 2 states or a
   self-loop).
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def _allowed(v, t, e, mode, comp1, w, shift, pot):
    """Whether edge e (v -> t) is in the subgraph: mode 0 every edge; mode 1 the edges inside
    a component of ``comp1`` whose reduced weight ``w + pot[v] - pot[t]`` is 0; mode 2 the edges
    whose bit ``(w >> shift) & 1`` (the compiled search's "moved" bit) is 0."""
    if mode == 0:
        return True
    if mode == 2:
        return ((np.int64(w[e]) >> shift) & 1) == 0
    if comp1[v] != comp1[t]:
        return False
    return (np.int64(w[e]) >> shift) + pot[v] - pot[t] == 0


@nb.njit(cache=True)
def _tarjan(n, indptr, targets, mode, comp1, w, shift, pot):
    """SCC id per node (iterative Tarjan over CSR arrays, edges filtered by :func:`_allowed`).

    int32 per-node arrays (the call stack's edge positions int64): 29 bytes a node.
    """
    index = np.full(n, -1, np.int32)
    low = np.zeros(n, np.int32)
    on_stack = np.zeros(n, np.bool_)
    comp = np.full(n, -1, np.int32)
    stack = np.empty(n, np.int32)
    call_node = np.empty(n, np.int32)
    call_edge = np.empty(n, np.int64)
    sp = 0
    counter = 0
    n_comp = 0
    for root in range(n):
        if index[root] >= 0:
            continue
        depth = 0
        call_node[0] = root
        call_edge[0] = indptr[root]
        index[root] = counter
        low[root] = counter
        counter += 1
        stack[sp] = root
        sp += 1
        on_stack[root] = True
        while depth >= 0:
            v = call_node[depth]
            e = call_edge[depth]
            if e < indptr[v + 1]:
                call_edge[depth] = e + 1
                w_ = targets[e]
                if not _allowed(v, w_, e, mode, comp1, w, shift, pot):
                    continue
                if index[w_] < 0:
                    index[w_] = counter
                    low[w_] = counter
                    counter += 1
                    stack[sp] = w_
                    sp += 1
                    on_stack[w_] = True
                    depth += 1
                    call_node[depth] = w_
                    call_edge[depth] = indptr[w_]
                elif on_stack[w_] and index[w_] < low[v]:
                    low[v] = index[w_]
            else:
                if low[v] == index[v]:
                    while True:
                        sp -= 1
                        w_ = stack[sp]
                        on_stack[w_] = False
                        comp[w_] = n_comp
                        if w_ == v:
                            break
                    n_comp += 1
                depth -= 1
                if depth >= 0:
                    u = call_node[depth]
                    if low[v] < low[u]:
                        low[u] = low[v]
    return comp


@nb.njit(cache=True)
def _is_sorted(a):
    for i in range(1, a.shape[0]):
        if a[i] < a[i - 1]:
            return False
    return True


@nb.njit(cache=True)
def _scan(n, indptr, targets, comp, mode, comp1, w, shift, pot, depth):
    """Over the edges allowed in ``mode`` that lie inside a component of ``comp``:
    (how many, how many have negative weight, the source nearest the start by ``depth``,
    first in order among ties; -1 when there are none)."""
    count = 0
    negative = 0
    best = -1
    for v in range(n):
        for e in range(indptr[v], indptr[v + 1]):
            t = targets[e]
            if comp[v] != comp[t] or not _allowed(v, t, e, mode, comp1, w, shift, pot):
                continue
            count += 1
            if (np.int64(w[e]) >> shift) < 0:
                negative += 1
            if best < 0 or depth[v] < depth[best]:
                best = v
    return count, negative, best


@nb.njit(cache=True)
def _inside_mask(n, indptr, targets, comp):
    out = np.zeros(targets.shape[0], np.bool_)
    for v in range(n):
        for e in range(indptr[v], indptr[v + 1]):
            out[e] = comp[v] == comp[targets[e]]
    return out


@nb.njit(cache=True)
def _cycle_bfs(n, indptr, targets, start, comp, mode, comp1, w, shift, pot):
    """CSR positions of a shortest cycle from ``start`` back to it over the edges of the
    ``mode`` subgraph inside ``comp``'s components (BFS, edges of a node in order)."""
    prev = np.full(n, -1, np.int64)
    seen = np.zeros(n, np.bool_)
    queue = np.empty(n, np.int32)
    src_of = np.full(n, -1, np.int32)
    head = 0
    tail = 1
    queue[0] = start
    seen[start] = True
    while head < tail:
        u = queue[head]
        head += 1
        for e in range(indptr[u], indptr[u + 1]):
            v = targets[e]
            if comp[u] != comp[v] or not _allowed(u, v, e, mode, comp1, w, shift, pot):
                continue
            if v == start:
                path = [e]
                x = u
                while x != start:
                    path.append(prev[x])
                    x = src_of[x]
                return path[::-1]
            if not seen[v]:
                seen[v] = True
                prev[v] = e
                src_of[v] = u
                queue[tail] = v
                tail += 1
    return [np.int64(-1)]


def _csr(n: int, src: np.ndarray, dst: np.ndarray):
    """(indptr, targets, order) of an edge list; order maps CSR positions to edge indices
    (None when the edges are already grouped by source, as the BFS stores them)."""
    src = np.asarray(src)
    dst = np.asarray(dst)
    order = None
    if _is_sorted(src):
        targets = np.ascontiguousarray(dst)
    else:
        order = np.argsort(src, kind="stable")
        targets = np.ascontiguousarray(dst[order], dtype=np.int64)
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(src, minlength=n), out=indptr[1:])
    return indptr, targets, order


_NO_POT = np.zeros(1, np.int64)
_NO_COMP = np.zeros(1, np.int32)


def strongly_connected(n: int, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """SCC id of every node of the graph with edges src[i] -> dst[i].

    Edges already grouped by source (the BFS's order) are used in place: on tens of millions
    of edges the sort and its int64 copies would cost more memory than the search itself.
    """
    indptr, targets, _ = _csr(n, src, dst)
    return _tarjan(n, indptr, targets, 0, _NO_COMP, _NO_POT, 0, _NO_POT)


@nb.njit(cache=True)
def _bellman_ford_kernel(n, src, dst, w):
    """Sequential Bellman-Ford from a virtual source joined to every node by a 0 edge.

    Returns (dist, pred, x): x = -1 when the distances converged (no negative cycle), else a node
    relaxed in round n + 1, from which predecessors lead into a negative cycle.
    """
    dist = np.zeros(n, np.int64)
    pred = np.full(n, -1, np.int64)
    x = -1
    for _ in range(n + 1):
        x = -1
        for e in range(src.shape[0]):
            u = src[e]
            v = dst[e]
            c = dist[u] + w[e]
            if c < dist[v]:
                dist[v] = c
                pred[v] = e
                x = v
        if x < 0:
            break
    return dist, pred, x


def _bellman_ford(n: int, src: np.ndarray, dst: np.ndarray, w: np.ndarray):
    """Potentials (dist from a virtual source), or a negative cycle as a list of edge indices."""
    nodes, inverse = np.unique(np.concatenate([src, dst]), return_inverse=True)
    s_local = inverse[: len(src)].astype(np.int64)
    d_local = inverse[len(src) :].astype(np.int64)
    dist_local, pred, x = _bellman_ford_kernel(len(nodes), s_local, d_local, w.astype(np.int64))
    if x < 0:
        dist = np.zeros(n, np.int64)
        dist[nodes] = dist_local
        return dist, None
    v = int(x)
    for _ in range(len(nodes)):
        v = int(s_local[pred[v]])
    cycle, u = [], v
    while True:
        e = int(pred[u])
        cycle.append(e)
        u = int(s_local[e])
        if u == v:
            break
    cycle = cycle[::-1]
    assert int(w[cycle].sum()) < 0, "Bellman-Ford returned a cycle that is not negative"
    return None, cycle


def find_non_progress_cycle(
    n: int, src: np.ndarray, dst: np.ndarray, dx: np.ndarray, depth: np.ndarray
) -> list[int] | None:
    """Edge indices of a cycle whose total displacement is <= 0, or None if every cycle moves east.

    Among zero cycles, the one through the state closest to the start (BFS ``depth``) is returned.
    """
    w = np.asarray(dx)
    if not np.issubdtype(w.dtype, np.integer):
        w = w.astype(np.int64)
    indptr, targets, order = _csr(n, src, dst)
    cycle = find_non_progress_cycle_csr(n, indptr, targets, w if order is None else w[order], 0, depth)
    if cycle is None or order is None:
        return cycle
    return [int(order[e]) for e in cycle]


def find_non_progress_cycle_csr(
    n: int, indptr: np.ndarray, targets: np.ndarray, w: np.ndarray, shift: int, depth: np.ndarray
) -> list[int] | None:
    """:func:`find_non_progress_cycle` on edges grouped by source: node v's edges are the
    positions ``indptr[v] .. indptr[v + 1]``, to ``targets[e]``, of weight ``w[e] >> shift``
    (the compiled search packs an exact flag below the weight). Returns CSR positions.

    No array over the edges is made (the subgraphs are predicates on the per-node components
    and potentials), so the analysis of a 5x4 run's 0.44G edges adds about 40 bytes a node.
    """
    indptr = np.asarray(indptr, np.int64)
    targets = np.asarray(targets)
    depth = np.asarray(depth)
    if len(targets) == 0:
        return None
    comp1 = _tarjan(n, indptr, targets, 0, _NO_COMP, w, shift, _NO_POT)
    inside, negative, _ = _scan(n, indptr, targets, comp1, 0, _NO_COMP, w, shift, _NO_POT, depth)
    if inside == 0:
        return None
    pot = np.zeros(n, np.int64)
    if negative:
        e_in = np.nonzero(_inside_mask(n, indptr, targets, comp1))[0]
        src_in = (np.searchsorted(indptr, e_in, side="right") - 1).astype(np.int64)
        dst_in = np.asarray(targets[e_in], np.int64)
        w_in = np.asarray(w[e_in], np.int64) >> shift
        pot_, neg = _bellman_ford(n, src_in, dst_in, w_in)
        if neg is not None:
            return [int(e_in[e]) for e in neg]
        pot = pot_
        del e_in, src_in, dst_in, w_in
    zero, _, _ = _scan(n, indptr, targets, comp1, 1, comp1, w, shift, pot, depth)
    if zero == 0:
        return None
    comp2 = _tarjan(n, indptr, targets, 1, comp1, w, shift, pot)
    on_cycle, _, start = _scan(n, indptr, targets, comp2, 1, comp1, w, shift, pot, depth)
    if on_cycle == 0:
        return None
    return [int(e) for e in _cycle_bfs(n, indptr, targets, start, comp2, 1, comp1, w, shift, pot)]


def find_livelock_cycle_csr(
    n: int, indptr: np.ndarray, targets: np.ndarray, moved: np.ndarray, shift: int, depth: np.ndarray
) -> list[int] | None:
    """CSR positions of a cycle in which no module moves (``(moved[e] >> shift) & 1 == 0`` on
    every edge), through the state nearest the start, or None.

    Why: such a cycle is a livelock (states change, nothing moves: in round-robin every cycle
    passes a round end, and a round with no rule firing is a deadlock, a state with no edges, so
    some state change fires in it); a non-progress cycle with moves is a drift or a shuffle.
    """
    indptr = np.asarray(indptr, np.int64)
    targets = np.asarray(targets)
    depth = np.asarray(depth)
    if len(targets) == 0:
        return None
    comp = _tarjan(n, indptr, targets, 2, _NO_COMP, moved, shift, _NO_POT)
    on_cycle, _, start = _scan(n, indptr, targets, comp, 2, _NO_COMP, moved, shift, _NO_POT, depth)
    if on_cycle == 0:
        return None
    return [int(e) for e in _cycle_bfs(n, indptr, targets, start, comp, 2, _NO_COMP, moved, shift, _NO_POT)]


def find_livelock_cycle(
    n: int, src: np.ndarray, dst: np.ndarray, moved: np.ndarray, depth: np.ndarray
) -> list[int] | None:
    """:func:`find_livelock_cycle_csr` on an edge list (edge indices)."""
    indptr, targets, order = _csr(n, src, dst)
    mv = np.asarray(moved, np.int8)
    cycle = find_livelock_cycle_csr(n, indptr, targets, mv if order is None else mv[order], 0, depth)
    if cycle is None or order is None:
        return cycle
    return [int(order[e]) for e in cycle]
