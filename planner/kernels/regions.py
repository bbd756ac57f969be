"""Region bounds: lower bounds inside an area whose costs are a wetter banked level's.

After rain over part of the map the as-built tables that stay admissible are the dry ones:
inside the rained area they bound the trip loosely.  A *level region* ``A`` is a set of cells
whose every outgoing move costs at least what it costs at a banked weather level ``L`` over
the whole map (the tiles that are that level's banked costs, blocked moves written in or
not), and rain tables were built on level ``L``'s costs: for a path that stays in ``A`` they
bound its cost from below.  Let ``B`` be the cells of ``A`` with a neighbour outside it.  A
path from ``v`` in ``A`` to the goal ``t`` either stays in ``A`` (``t`` in ``A``), or leaves
it, first from a cell ``z`` of ``B`` that it reached without leaving ``A``:

    d(v, t) >= min( d_L(v, t)  [t in A],   min over z in B of  d_L(v, z) + h_t(z) ),

``h_t`` the search's own bound to the goal (the as-built tables it searches with).  ``B`` is
split into segments as a cut is (:func:`planner.kernels.cuts.segment_constants`, with the
region's tables for the landmark terms and ``h_t`` for ``D_t``), and the start's side alike:
a path from the start enters ``A`` for the last time at a cell of ``B``, and stays in it on to
``v``.  A cell outside ``A`` keeps the search's own bounds.

Why the search stays exact: for any cells ``x`` and ``y``, ``h(x) <= d(x, y) + h(y)`` up to
the tables' quanta.  Outside ``A`` it is the tables' own.  For ``x`` in ``A``, if a shortest
path from ``x`` to ``y`` stays in ``A`` each term at ``x`` exceeds its term at ``y`` by at
most ``d_L(x, y) <= d(x, y)``; if it leaves ``A`` first after ``z`` of ``B``, the term of
``z``'s segment is at most ``d_L(x, z) + h_t(z) <= d(x, z) + d(z, y) + h_t(y)``.  So the
stopping slack of :mod:`planner.kernels.bidir` covers the region as it covers the tables,
with the region's tables counted among them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .cuts import box_base, least_through, read_entries
from .search import ALT_MARGIN, BIG, _base_h

#: ``reg_i``, the int64 header a search reads: whether the goal and the start are in the
#: region, the side of the region's tiles and how many tiles wide the grid is.
REG_T_IN = 0
REG_S_IN = 1
REG_TILE = 2
REG_NTX = 3
REG_LEN = 4


@njit(cache=True, inline="always")
def in_region(vr, vc, reg_i, tiles):
    """Whether cell ``(vr, vc)`` is in the region (``tiles``: one uint8 per tile, row-major)."""
    return tiles[(vr // reg_i[REG_TILE]) * reg_i[REG_NTX] + vc // reg_i[REG_TILE]] != 0


@njit(cache=True, inline="always")
def _direct(vr, vc, er, ec, e0, e1, scratch, a, b, na, per_move, per_cell, lo, hi):
    """The region's tables' bound between the cell and an endpoint in the region: the
    octile term, then for each active landmark ``e0 - scratch[a]`` and ``scratch[b] - e1``
    (``e0``, ``e1`` the endpoint's entries, lower and upper ends as each term needs)."""
    d = _base_h(vr, vc, er, ec, per_move, per_cell)
    for i in range(na):
        d = max(d, e0[i] * lo - scratch[a, i] * hi)
        d = max(d, scratch[b, i] * lo - e1[i] * hi)
    return d


@njit(cache=True, inline="always")
def region_bounds(v, vr, vc, sr, sc, tr, tc, w, ht, hs, per_move, per_cell, region):
    """``(ht, hs)`` raised by the region's bounds; a result at or above ``BIG / 2`` means no
    path (the caller turns it into +inf).  ``region = (reg_i, tiles, seg_t, ct, seg_s, cs,
    fwd, rev, quant, act, ends, fwd_d, rev_d, quant_d, act_d, scratch)``: the segments of the
    region's edge and their constants for each side (:func:`planner.kernels.cuts.
    segment_constants`), on the region's tables ``fwd``, ``rev``, ``quant`` at their active
    landmarks ``act`` where the endpoint of that side is outside the region, else on the
    search's own tables ``*_d`` at ``act_d``; ``ends`` the goal's and the start's entries of
    the region's active landmarks (``(4, len(act))``: ``d(L, t)`` lower ends, ``d(t, L)``
    upper ends, ``d(L, s)`` upper ends, ``d(s, L)`` lower ends); ``scratch`` float64
    ``(10, max(len(act), len(act_d), MAX_SEGMENTS))``."""
    (reg_i, tiles, seg_t, ct, seg_s, cs, fwd, rev, quant, act, ends, fwd_d, rev_d, quant_d,
     act_d, scratch) = region
    inside = in_region(vr, vc, reg_i, tiles)
    t_in = reg_i[REG_T_IN] != 0
    s_in = reg_i[REG_S_IN] != 0
    if not (inside or t_in or s_in):
        return ht, hs
    lo = 1.0 - ALT_MARGIN
    hi = 1.0 + ALT_MARGIN
    na = act.shape[0]
    nd = act_d.shape[0]
    if inside:  # rows 0-3: the region's tables at the cell
        read_entries(v, vr, vc, w, fwd, rev, quant, act, scratch, 0)
    if t_in or s_in:  # rows 5-8: the search's own
        read_entries(v, vr, vc, w, fwd_d, rev_d, quant_d, act_d, scratch, 5)
    if t_in or inside:
        for k in range(seg_t.shape[0]):
            scratch[4, k] = box_base(vr, vc, seg_t[k], per_move, per_cell)
        if t_in:  # into the region for the last time through its edge, or staying in it
            best = least_through(seg_t.shape[0], nd, ct, 6, 7, 4, scratch, lo, hi)
            if inside:
                best = min(best, _direct(vr, vc, tr, tc, ends[0], ends[1], scratch, 1, 2,
                                         na, per_move, per_cell, lo, hi))
        else:  # out of the region through its edge
            best = least_through(seg_t.shape[0], na, ct, 1, 2, 4, scratch, lo, hi)
        ht = max(ht, min(best, BIG))
    if s_in or inside:
        for k in range(seg_s.shape[0]):
            scratch[9, k] = box_base(vr, vc, seg_s[k], per_move, per_cell)
        if s_in:  # out of the region for the first time through its edge, or staying in it
            best = least_through(seg_s.shape[0], nd, cs, 8, 5, 9, scratch, lo, hi)
            if inside:
                best = min(best, _direct(vr, vc, sr, sc, ends[3], ends[2], scratch, 3, 0,
                                         na, per_move, per_cell, lo, hi))
        else:  # into the region through its edge
            best = least_through(seg_s.shape[0], na, cs, 3, 0, 9, scratch, lo, hi)
        hs = max(hs, min(best, BIG))
    return ht, hs


@njit(cache=True)
def edge_cells(tiles, nty, ntx, tile, h, w):
    """The cells of the region (``tiles``, uint8 ``nty * ntx``) with a neighbour on the grid
    outside it, tile by tile and along each tile's sides: neighbours stay together, as
    :func:`planner.kernels.cuts.segment_constants` wants them.  Only a tile's rim can have a
    neighbour outside the region, so only rims are read."""
    out = np.empty(16, dtype=np.int64)
    m = 0
    for ty in range(nty):
        for tx in range(ntx):
            if tiles[ty * ntx + tx] == 0:
                continue
            r0 = ty * tile
            c0 = tx * tile
            r1 = min(r0 + tile, h) - 1
            c1 = min(c0 + tile, w) - 1
            # the rim clockwise from the top-left corner, each cell once
            n_rim = 2 * (c1 - c0 + 1) + 2 * max(r1 - r0 - 1, 0) if r1 > r0 else c1 - c0 + 1
            for j in range(n_rim):
                r, c = _rim_cell(j, r0, c0, r1, c1)
                if _has_outside_neighbour(r, c, tiles, ntx, tile, h, w):
                    if m == out.shape[0]:
                        bigger = np.empty(2 * m, dtype=np.int64)
                        bigger[:m] = out[:m]
                        out = bigger
                    out[m] = r * w + c
                    m += 1
    return out[:m]


@njit(cache=True, inline="always")
def _rim_cell(j, r0, c0, r1, c1):
    """The ``j``-th cell of the rim of box ``r0..r1, c0..c1`` (inclusive), clockwise from
    the top-left corner."""
    nw = c1 - c0 + 1
    if j < nw:
        return r0, c0 + j
    j -= nw
    if r1 == r0:
        return r0, c0 + j  # one row: only the top side
    nh = r1 - r0 - 1
    if j < nh:
        return r0 + 1 + j, c1
    j -= nh
    if j < nw:
        return r1, c1 - j
    j -= nw
    return r1 - 1 - j, c0


@njit(cache=True, inline="always")
def _has_outside_neighbour(r, c, tiles, ntx, tile, h, w):
    for dr in range(-1, 2):
        for dc in range(-1, 2):
            rr = r + dr
            cc = c + dc
            if (dr == 0 and dc == 0) or rr < 0 or rr >= h or cc < 0 or cc >= w:
                continue
            if tiles[(rr // tile) * ntx + cc // tile] == 0:
                return True
    return False
