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

from collections import deque

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _tarjan(n, indptr, targets):
    """SCC id per node (iterative Tarjan over CSR arrays; no recursion)."""
    index = np.full(n, -1, np.int64)
    low = np.zeros(n, np.int64)
    on_stack = np.zeros(n, np.bool_)
    comp = np.full(n, -1, np.int64)
    stack = np.empty(n, np.int64)
    call_node = np.empty(n, np.int64)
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
                w = targets[e]
                if index[w] < 0:
                    index[w] = counter
                    low[w] = counter
                    counter += 1
                    stack[sp] = w
                    sp += 1
                    on_stack[w] = True
                    depth += 1
                    call_node[depth] = w
                    call_edge[depth] = indptr[w]
                elif on_stack[w] and index[w] < low[v]:
                    low[v] = index[w]
            else:
                if low[v] == index[v]:
                    while True:
                        sp -= 1
                        w = stack[sp]
                        on_stack[w] = False
                        comp[w] = n_comp
                        if w == v:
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
def _same_component(comp, src, dst):
    out = np.empty(src.shape[0], np.bool_)
    for e in range(src.shape[0]):
        out[e] = comp[src[e]] == comp[dst[e]]
    return out


def strongly_connected(n: int, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """SCC id of every node of the graph with edges src[i] -> dst[i].

    Edges already grouped by source (the BFS's order) are used in place: on tens of millions
    of edges the sort and its int64 copies would cost more memory than the search itself.
    """
    src = np.asarray(src)
    dst = np.asarray(dst)
    if _is_sorted(src):
        targets = np.ascontiguousarray(dst)
    else:
        order = np.argsort(src, kind="stable")
        targets = np.ascontiguousarray(dst[order], dtype=np.int64)
        del order
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(src, minlength=n), out=indptr[1:])
    return _tarjan(n, indptr, targets)


def _cyclic_edges(n: int, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Mask of the edges that lie on some cycle (both ends in one SCC)."""
    if len(src) == 0:
        return np.zeros(0, bool)
    comp = strongly_connected(n, src, dst)
    return _same_component(comp, np.asarray(src), np.asarray(dst))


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


def _cycle_through(start: int, src: np.ndarray, dst: np.ndarray, allowed: np.ndarray) -> list[int]:
    """Edge indices of a shortest cycle from ``start`` back to itself using allowed edges."""
    out: dict[int, list[int]] = {}
    for e in np.nonzero(allowed)[0]:
        out.setdefault(int(src[e]), []).append(int(e))
    prev: dict[int, int] = {}
    queue = deque([start])
    seen = {start}
    while queue:
        u = queue.popleft()
        for e in out.get(u, ()):
            v = int(dst[e])
            if v == start:
                path = [e]
                while u != start:
                    path.append(prev[u])
                    u = int(src[prev[u]])
                return path[::-1]
            if v not in seen:
                seen.add(v)
                prev[v] = e
                queue.append(v)
    raise AssertionError("no cycle through a node of a cyclic component")  # pragma: no cover


def find_non_progress_cycle(
    n: int, src: np.ndarray, dst: np.ndarray, dx: np.ndarray, depth: np.ndarray
) -> list[int] | None:
    """Edge indices of a cycle whose total displacement is <= 0, or None if every cycle moves east.

    Among zero cycles, the one through the state closest to the start (BFS ``depth``) is returned.
    """
    src = np.asarray(src)  # int32 or int64 as given: no wide copies of large edge arrays
    dst = np.asarray(dst)
    w = np.asarray(dx)
    if not (np.issubdtype(src.dtype, np.integer) and np.issubdtype(dst.dtype, np.integer)):
        src, dst = src.astype(np.int64), dst.astype(np.int64)
    if not np.issubdtype(w.dtype, np.integer):
        w = w.astype(np.int64)
    inside = _cyclic_edges(n, src, dst)
    if not inside.any():
        return None
    if (inside & (w < 0)).any():
        e_in = np.nonzero(inside)[0]
        pot, neg = _bellman_ford(n, src[e_in], dst[e_in], w[e_in])
        if neg is not None:
            return [int(e_in[e]) for e in neg]
        zero = np.zeros(len(src), bool)
        zero[e_in] = (w[e_in].astype(np.int64) + pot[src[e_in]] - pot[dst[e_in]]) == 0
        del e_in
    else:  # pi = 0: the reduced weights are the weights (no index arrays over all edges)
        zero = inside & (w == 0)
    del inside
    if not zero.any():
        return None
    z_idx = np.nonzero(zero)[0]
    on_cycle = np.zeros(len(src), bool)
    on_cycle[z_idx] = _cyclic_edges(n, src[z_idx], dst[z_idx])
    if not on_cycle.any():
        return None
    candidates = np.unique(src[on_cycle])
    start = int(candidates[np.argmin(depth[candidates])])
    return _cycle_through(start, src, dst, on_cycle)
