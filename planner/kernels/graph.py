"""Shortest paths on the abstract graphs (GSNode graph, coarse bridge graph) in CSR form."""

from __future__ import annotations

import numba as nb
import numpy as np

from hophy_store.arrays import csr

from .heap import heap_pop as _heap_pop
from .heap import heap_push as _heap_push


@nb.njit(cache=True)
def csr_astar(indptr: np.ndarray, indices: np.ndarray, weights: np.ndarray,
              allowed: np.ndarray, h: np.ndarray, sources: np.ndarray, targets: np.ndarray
              ) -> tuple[float, np.ndarray]:
    """Multi-source / multi-target A* on a CSR graph restricted to ``allowed`` nodes.

    ``h`` is an admissible heuristic per node towards the target set (zeros = Dijkstra).
    Returns (cost, node path) or (inf, empty) when no target is reachable.
    """
    n = indptr.shape[0] - 1
    g = np.full(n, np.inf)
    pred = np.full(n, -1, dtype=np.int64)
    closed = np.zeros(n, dtype=np.bool_)
    is_target = np.zeros(n, dtype=np.bool_)
    for t in targets:
        is_target[t] = True
    cap = indices.shape[0] + sources.shape[0] + 1
    keys = np.empty(cap, dtype=np.float64)
    vals = np.empty(cap, dtype=np.int64)
    size = 0
    for s in sources:
        if allowed[s] and g[s] > 0.0:
            g[s] = 0.0
            size = _heap_push(keys, vals, size, h[s], s)
    found = -1
    while size > 0:
        u = vals[0]
        size = _heap_pop(keys, vals, size)
        if closed[u]:
            continue
        closed[u] = True
        if is_target[u]:
            found = u
            break
        gu = g[u]
        for e in range(indptr[u], indptr[u + 1]):
            v = indices[e]
            if not allowed[v] or closed[v]:
                continue
            nv = gu + weights[e]
            if nv < g[v]:
                g[v] = nv
                pred[v] = u
                if size >= cap:
                    continue
                size = _heap_push(keys, vals, size, nv + h[v], v)
    if found < 0:
        return np.inf, np.empty(0, dtype=np.int64)
    return g[found], pred_chain(pred, found)


@nb.njit(cache=True)
def pred_chain(pred: np.ndarray, last: int) -> np.ndarray:
    """Nodes of the predecessor chain ending at ``last`` (``pred[root] == -1``), root first."""
    length = 0
    v = last
    while v >= 0:
        length += 1
        v = pred[v]
    path = np.empty(length, dtype=np.int64)
    v = last
    for i in range(length - 1, -1, -1):
        path[i] = v
        v = pred[v]
    return path


def to_csr(n: int, src: np.ndarray, dst: np.ndarray, w: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """CSR arrays (indptr, indices, weights, edge order) from edge lists."""
    indptr, order = csr(src, n, minor=dst)
    return indptr, dst[order].astype(np.int64), w[order].astype(np.float64), order


@nb.njit(cache=True)
def node_representatives(node_of_cell: np.ndarray, centroid_rc: np.ndarray, width: int
                         ) -> np.ndarray:
    """Per node, the flat index of its cell nearest to its centroid (a cell inside the node,
    unlike the centroid of a non-convex region)."""
    n = centroid_rc.shape[0]
    best = np.full(n, np.inf)
    rep = np.full(n, -1, dtype=np.int64)
    for i in range(node_of_cell.shape[0]):
        k = node_of_cell[i]
        if k < 0:
            continue
        dr = (i // width) + 0.5 - centroid_rc[k, 0]
        dc = (i % width) + 0.5 - centroid_rc[k, 1]
        d = dr * dr + dc * dc
        if d < best[k]:
            best[k] = d
            rep[k] = i
    return rep


@nb.njit(cache=True)
def sample_cells_per_node(node_of_cell: np.ndarray, n_nodes: int, per_node: int,
                          seed: int) -> np.ndarray:
    """Up to ``per_node`` cells of each node by reservoir sampling (flat ids, -1 padded)."""
    np.random.seed(seed)
    out = np.full((n_nodes, per_node), -1, dtype=np.int64)
    seen = np.zeros(n_nodes, dtype=np.int64)
    for i in range(node_of_cell.shape[0]):
        k = node_of_cell[i]
        if k < 0:
            continue
        s = seen[k]
        if s < per_node:
            out[k, s] = i
        else:
            j = np.random.randint(0, s + 1)
            if j < per_node:
                out[k, j] = i
        seen[k] = s + 1
    return out
