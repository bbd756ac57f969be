"""Per-cell layer writes driven by per-node values (context changes applied to a planner)."""

from __future__ import annotations

import numba as nb
import numpy as np


#: Below this many cells one thread is faster than waking the pool (and a busy machine's
#: other processes).
PARALLEL_MIN_CELLS = 1 << 20


def fill_from_nodes(values: np.ndarray, node_of_cell: np.ndarray, out: np.ndarray,
                    lo: int, hi: int, missing: float) -> None:
    """``out[i] = values[node_of_cell[i]]`` for flat cells ``lo <= i < hi``; ``missing`` where
    the cell has no node (-1)."""
    if hi - lo >= PARALLEL_MIN_CELLS:
        _fill_parallel(values, node_of_cell, out, lo, hi, missing)
    else:
        _fill_serial(values, node_of_cell, out, lo, hi, missing)


@nb.njit(cache=True, parallel=True)
def _fill_parallel(values, node_of_cell, out, lo, hi, missing):
    for i in nb.prange(lo, hi):
        k = node_of_cell[i]
        out[i] = values[k] if k >= 0 else missing


@nb.njit(cache=True)
def _fill_serial(values, node_of_cell, out, lo, hi, missing):
    for i in range(lo, hi):
        k = node_of_cell[i]
        out[i] = values[k] if k >= 0 else missing


@nb.njit(cache=True)
def mark_tiles_near(cells, h, w, tile, ntx, hit):
    """``hit[ty * ntx + tx] = True`` for every tile holding a cell within one cell (8-way) of a
    flat cell id in ``cells``.  Consecutive ids step along a row without divisions (blockages
    and relabels come as long runs)."""
    r = -1
    c = 0
    tr = 0
    ir = 0
    tc = 0
    ic = 0
    prev = -2
    for i in range(cells.shape[0]):
        v = cells[i]
        if v == prev + 1 and c + 1 < w:
            c += 1
            ic += 1
            if ic == tile:
                ic = 0
                tc += 1
        else:
            r = v // w
            c = v - r * w
            tr = r // tile
            ir = r - tr * tile
            tc = c // tile
            ic = c - tc * tile
        prev = v
        if 0 < ir < tile - 1 and 0 < ic < tile - 1:  # the 3 x 3 block stays in one tile
            hit[tr * ntx + tc] = True
            continue
        for ty in range(max(r - 1, 0) // tile, min(r + 1, h - 1) // tile + 1):
            for tx in range(max(c - 1, 0) // tile, min(c + 1, w - 1) // tile + 1):
                hit[ty * ntx + tx] = True



@nb.njit(cache=True)
def rewrite_closed(changed, closed, node_of_cell, blocked_ids, layer, lo, hi):
    """For flat cells ``lo <= i < hi`` of the nodes marked ``changed``: ``layer[i]`` becomes
    ``closed[node] or i in blocked_ids`` (sorted ids).  Returns the cells whose value changed,
    ascending."""
    n = 0
    for i in range(lo, hi):
        k = node_of_cell[i]
        if k >= 0 and changed[k] and layer[i] != _closed_value(closed[k], blocked_ids, i):
            n += 1
    out = np.empty(n, dtype=np.int64)
    j = 0
    for i in range(lo, hi):
        k = node_of_cell[i]
        if k >= 0 and changed[k]:
            v = _closed_value(closed[k], blocked_ids, i)
            if layer[i] != v:
                layer[i] = v
                out[j] = i
                j += 1
    return out


@nb.njit(cache=True, inline="always")
def _closed_value(closed, blocked_ids, i):
    if closed:
        return True
    p = np.searchsorted(blocked_ids, i)
    return p < blocked_ids.shape[0] and blocked_ids[p] == i
