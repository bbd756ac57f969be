"""Per-cell layer writes: per-node values (context changes applied to a planner), tiles near
cells, and cost tiles composed from the cost bank's levels."""

from __future__ import annotations

import numba as nb
import numpy as np

from hophy_store.grid import DIR_DC as _DC
from hophy_store.grid import DIR_DR as _DR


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


def warm_fill_from_nodes(values: np.ndarray, node_of_cell: np.ndarray, out: np.ndarray) -> None:
    """Compile both variants of :func:`fill_from_nodes` for these arrays' types (an empty
    range: nothing is written), so the first write after a change compiles nothing."""
    _fill_parallel(values, node_of_cell, out, 0, 0, 1.0)
    _fill_serial(values, node_of_cell, out, 0, 0, 1.0)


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


@nb.njit(cache=True, inline="always")
def _level_bits(i, fric, lc, scored_lc, fclass, level_fric):
    """Bit ``l`` set when cell ``i``'s friction and land cover are what level ``l`` scored."""
    if lc[i] != scored_lc[i]:
        return 0
    bits = 0
    f = fric[i]
    c = fclass[i]
    for lv in range(level_fric.shape[0]):
        if f == level_fric[lv, c]:
            bits |= 1 << lv
    return bits


@nb.njit(cache=True, inline="always")
def _first_level(bits):
    """The lowest level whose bit is set in ``bits`` (not 0)."""
    lv = 0
    while not bits & (1 << lv):
        lv += 1
    return lv


@nb.njit(cache=True)
def compose_moves(outs, fric, lc, scored_lc, fclass, level_fric, h, w, r0, r1, c0, c1,
                  view, unheld, held=-1):
    """Fill ``view`` (``(8, r1 - r0, c1 - c0)`` costs of the cells' outgoing moves) from the
    banked levels' outgoing layouts ``outs`` (a tuple of ``(H*W, 8)``): each move takes the first
    level whose surface both its cells have now (``level_fric[l, class]`` the friction level
    ``l`` gives a class, ``scored_lc`` the land cover it scored).  ``unheld[rr, cc]``
    (uint8) gets bit ``k`` for each move ``k`` of the cell that no level holds (left as +inf
    in ``view``); returns how many cells have one.  Moves off the grid take any level's value
    (+inf in all).  ``held``: the index in ``outs`` of the level ``view`` holds as is now
    (-1: none); its moves are left as they are, not read from its file again (most cells at
    the edge of an area of rain keep the level they had)."""
    n = 0
    nl = len(outs)
    # the level bits of the block and its one-cell ring, once each (off the grid: all levels)
    hh = r1 - r0 + 2
    hw = c1 - c0 + 2
    bits = np.empty((hh, hw), dtype=np.int64)
    for rr in range(hh):
        r = r0 - 1 + rr
        for cc in range(hw):
            c = c0 - 1 + cc
            if 0 <= r < h and 0 <= c < w:
                bits[rr, cc] = _level_bits(r * w + c, fric, lc, scored_lc, fclass, level_fric)
            else:
                bits[rr, cc] = (1 << nl) - 1
    for r in range(r0, r1):
        for c in range(c0, c1):
            i = r * w + c
            own = bits[r - r0 + 1, c - c0 + 1]
            inside = own != 0  # every neighbour has each level the cell has: one level's row
            for k in range(8):
                nb = bits[r - r0 + 1 + _DR[k], c - c0 + 1 + _DC[k]]
                if (own & nb) != own:
                    inside = False
                    break
            if inside:
                lv = _first_level(own)
                if lv != held:
                    for k in range(8):
                        view[k, r - r0, c - c0] = outs[lv][i, k]
                unheld[r - r0, c - c0] = 0
                continue
            miss = 0
            for k in range(8):
                common = own & bits[r - r0 + 1 + _DR[k], c - c0 + 1 + _DC[k]]
                if common == 0:
                    view[k, r - r0, c - c0] = np.inf
                    miss |= 1 << k
                    continue
                lv = _first_level(common)
                if lv != held:
                    view[k, r - r0, c - c0] = outs[lv][i, k]
            unheld[r - r0, c - c0] = miss
            if miss:
                n += 1
    return n


@nb.njit(cache=True, nogil=True, parallel=True)
def compose_many(outs, fric, lc, scored_lc, fclass, level_fric, h, w, boxes, live, unheld,
                 held):
    """:func:`compose_moves` for each box ``r0, r1, c0, c1`` of ``boxes`` (disjoint), into
    ``live`` (``(8, H, W)``) and ``unheld[i]`` (uint8 move bits), ``held[i]`` the level box
    ``i`` holds as is (-1: none), the boxes spread over the cores."""
    for i in nb.prange(boxes.shape[0]):
        r0, r1, c0, c1 = boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3]
        compose_moves(outs, fric, lc, scored_lc, fclass, level_fric, h, w, r0, r1, c0, c1,
                      live[:, r0:r1, c0:c1], unheld[i, : r1 - r0, : c1 - c0], held[i])


@nb.njit(cache=True, nogil=True)
def unheld_moves(unheld, boxes, w):
    """The cells and moves of ``unheld`` (``(n, tile, tile)`` uint8 move bits of the boxes
    ``r0, r1, c0, c1`` of ``boxes``, as :func:`compose_many` wrote them), box by box:
    ``(cell_starts, rows, cols, move_starts, flat, dirs)``.  Box ``i``'s cells with a bit set
    are ``rows[a:b], cols[a:b]`` (int16, box-local, row-major), ``a, b = cell_starts[i],
    cell_starts[i + 1]``; their moves are ``flat[p:q], dirs[p:q]`` (int64 grid cell, and
    direction ``k`` of each set bit), ``p, q = move_starts[i], move_starts[i + 1]``."""
    n = boxes.shape[0]
    cell_starts = np.zeros(n + 1, dtype=np.int64)
    move_starts = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        nc = 0
        nm = 0
        for rr in range(boxes[i, 1] - boxes[i, 0]):
            for cc in range(boxes[i, 3] - boxes[i, 2]):
                x = unheld[i, rr, cc]
                if x:
                    nc += 1
                    for k in range(8):
                        nm += (x >> k) & 1
        cell_starts[i + 1] = cell_starts[i] + nc
        move_starts[i + 1] = move_starts[i] + nm
    rows = np.empty(cell_starts[n], dtype=np.int16)
    cols = np.empty(cell_starts[n], dtype=np.int16)
    flat = np.empty(move_starts[n], dtype=np.int64)
    dirs = np.empty(move_starts[n], dtype=np.int64)
    for i in range(n):
        a = cell_starts[i]
        p = move_starts[i]
        for rr in range(boxes[i, 1] - boxes[i, 0]):
            for cc in range(boxes[i, 3] - boxes[i, 2]):
                x = unheld[i, rr, cc]
                if not x:
                    continue
                rows[a] = rr
                cols[a] = cc
                a += 1
                cell = (boxes[i, 0] + rr) * w + boxes[i, 2] + cc
                for k in range(8):
                    if (x >> k) & 1:
                        flat[p] = cell
                        dirs[p] = k
                        p += 1
    return cell_starts, rows, cols, move_starts, flat, dirs


@nb.njit(cache=True, nogil=True)
def surface_is_level(fric, lc, scored_lc, fclass, level_fric):
    """True when every cell has the land cover the bank scored (``scored_lc``) and the
    friction ``level_fric[fclass]`` of one weather level over the whole map (all arrays flat;
    stops at the first cell that differs)."""
    for i in range(fric.shape[0]):
        if lc[i] != scored_lc[i] or fric[i] != level_fric[fclass[i]]:
            return False
    return True



@nb.njit(cache=True, nogil=True)
def window_is_level(fric, lc, scored_lc, fclass, level_fric, r0, r1, c0, c1):
    """:func:`surface_is_level` on rows ``r0:r1`` and columns ``c0:c1`` of the ``(H, W)``
    layers only (a tile and its halo)."""
    for r in range(r0, r1):
        for c in range(c0, c1):
            if lc[r, c] != scored_lc[r, c] or fric[r, c] != level_fric[fclass[r, c]]:
                return False
    return True
