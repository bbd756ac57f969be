"""Cut bounds: lower bounds that know a blocked line the landmark tables do not.

Tables built before a blockage bound distances on costs without it: admissible, but blind to
the detour it forces.  A *cut* is one whole row (or column) of the grid.  Every path from a
cell above the row to a cell below it enters the row at one of its passable cells ``G``
first, so for ``v`` and the goal ``t`` on opposite sides

    d(v, t) >= min over g in G of  d(v, g) + d(g, t).

The cut's passable cells are split into segments ``S`` of neighbouring cells; per query each
segment gets its lower bound to the goal, ``D_t(S) = min_{g in S} h_t(g)`` (the search's own
landmark bound at those cells), and per landmark ``L`` the extremes of its table entries over
the segment.  A cell's bound through the cut is then

    h_cut(v) = min over S of  LB(v, S) + D_t(S),
    LB(v, S) = max(octile(v, nearest cell of S),
                   max over L of  min_S d(L, g) - d(L, v),  d(v, L) - max_S d(g, L)),

each term a lower bound on ``d(v, g)`` for every ``g`` of ``S``, and the start's side alike
(``d(s, v)`` through the cut, the tables read the other way).  A search takes
``max(h, h_cut)``.  Each term is consistent up to the tables' quantum, as the landmark bounds
are, and so is a minimum or maximum of them; between a cell beyond the cut and one on the
goal's side, ``h_cut(x) <= d(x, g) + h_t(g)`` for the cell ``g`` where a shortest path between
them first enters the cut, so the search's stopping slack covers the cut as it covers the
tables (:mod:`planner.kernels.bidir`).

A row mostly blocked gives a bound close to the detour's cost; a row with nothing blocked
gives nothing worse than the landmarks.  Cells of the cut the tables prove off every
start-goal path are left out of ``G`` (no path cheaper than the answer crosses there).

The segments (each a box: the nearest cell of ``S`` is read as the nearest cell of its box,
a lower bound still) and the bound through them (:func:`segment_constants`,
:func:`least_through`) serve the edge of a level region too (:mod:`planner.kernels.regions`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .search import _DC, _DR, ALT_MARGIN, BIG, _base_h, entry_hi, entry_lo, qblock

#: ``cut_i``, the int64 header a search reads: the axis (0: a row, 1: a column),
#: the row or column, and the side of it the goal and the start are on (-1, 0 on it, +1).
CUT_AXIS = 0
CUT_POS = 1
CUT_SIDE_T = 2
CUT_SIDE_S = 3

#: Segments a cut is split into at most: a cell's bound reads each of them (most only for
#: their octile term).
MAX_SEGMENTS = 64
#: A segment's bounds to the goal (and from the start) spread by at most this share of the
#: least bound through the cut where a trip through it may be the cheapest.
SEGMENT_TOLERANCE = 1e-3
#: A segment does not span a gap of more blocked cells than this.
MAX_GAP = 8



def scratch_for(n_active: int, rows: int = 5) -> np.ndarray:
    """A search side's own scratch rows for :func:`cut_bounds` (or ``rows`` of them)."""
    return np.empty((rows, max(n_active, MAX_SEGMENTS)))


@njit(cache=True, inline="always")
def cut_side(vr, vc, cut_i):
    """Which side of the cut a cell is on: -1, 0 (on it) or +1."""
    x = vr if cut_i[0] == 0 else vc
    p = cut_i[1]
    if x == p:
        return 0
    return 1 if x > p else -1


@njit(cache=True, inline="always")
def box_base(vr, vc, box, per_move, per_cell):
    """The octile bound from ``(vr, vc)`` to the nearest cell of ``box = (r0, c0, r1, c1)``
    (inclusive; symmetric: a bound both ways)."""
    return _base_h(vr, vc, min(max(vr, box[0]), box[2]), min(max(vc, box[1]), box[3]),
                   per_move, per_cell)


@njit(cache=True, inline="always")
def _through(k, na, c, far, near, scratch, base, lo, hi):
    """``LB(v, S_k) + D(S_k)`` for one direction: ``c`` the direction's constants (``ct`` or
    ``cs``), ``far``/``near`` the rows of ``scratch`` holding the cell's entries that the
    segment's extremes are taken from and subtracted."""
    lb = base
    for i in range(na):
        lb = max(lb, c[k, i] * lo - scratch[far, i] * hi)
        lb = max(lb, scratch[near, i] * lo - c[k, na + i] * hi)
    return lb + c[k, 2 * na]


@njit(cache=True, inline="always")
def least_through(n_seg, na, c, far, near, base, scratch, lo, hi):
    """``min over S of LB(v, S) + D(S)`` (+inf with no segment), the octile terms of the
    segments in ``scratch[base, :n_seg]``: the segment whose octile term looks nearest is
    read first, and one whose octile term alone cannot beat the best so far is not read."""
    first = -1
    first_lb = np.inf
    for k in range(n_seg):
        x = scratch[base, k] + c[k, 2 * na]
        if x < first_lb:
            first_lb = x
            first = k
    best = np.inf
    if first >= 0:
        best = _through(first, na, c, far, near, scratch, scratch[base, first], lo, hi)
    for k in range(n_seg):
        if k == first or scratch[base, k] + c[k, 2 * na] >= best:
            continue
        best = min(best, _through(k, na, c, far, near, scratch, scratch[base, k], lo, hi))
    return best


@njit(cache=True, inline="always")
def read_entries(v, vr, vc, w, fwd, rev, quant, act, scratch, row):
    """``scratch[row:row + 4, i]``: the cell's ``fwd`` lower and upper ends, then its
    ``rev`` ones, for each active landmark ``act[i]``, clamped to ``BIG``."""
    b = qblock(vr, vc, w)
    for i in range(act.shape[0]):
        l = act[i]
        scratch[row, i] = min(entry_lo(fwd[v, l], quant, 0, b, l), BIG)
        scratch[row + 1, i] = min(entry_hi(fwd[v, l], quant, 0, b, l), BIG)
        scratch[row + 2, i] = min(entry_lo(rev[v, l], quant, 1, b, l), BIG)
        scratch[row + 3, i] = min(entry_hi(rev[v, l], quant, 1, b, l), BIG)


@njit(cache=True, inline="always")
def cut_bounds(v, vr, vc, w, ht, hs, per_move, per_cell, cut_i, seg, ct, cs, fwd, rev, quant,
               act, scratch):
    """``(ht, hs)`` raised by the cut's bounds where ``v`` lies across the cut from the goal
    (``ht``) or the start (``hs``); entries clamped to ``BIG`` as the landmark bounds are, so
    a result at or above ``BIG / 2`` means the cell cannot reach the goal through the cut
    (the caller turns it into +inf).  ``seg`` the segments' boxes, ``scratch`` float64
    ``(5, max(len(act), MAX_SEGMENTS))``.  A segment whose octile term alone cannot beat the
    best so far is not read further: the nearest-looking segment is read first."""
    side = cut_side(vr, vc, cut_i)
    if side == 0:
        return ht, hs
    do_t = side != cut_i[CUT_SIDE_T]
    do_s = side != cut_i[CUT_SIDE_S]
    if not (do_t or do_s):
        return ht, hs
    lo = 1.0 - ALT_MARGIN
    hi = 1.0 + ALT_MARGIN
    na = act.shape[0]
    read_entries(v, vr, vc, w, fwd, rev, quant, act, scratch, 0)
    n_seg = seg.shape[0]
    for k in range(n_seg):
        scratch[4, k] = box_base(vr, vc, seg[k], per_move, per_cell)
    # v -> g: min_S d(L,g) - d(L,v) (fwd upper end subtracted), d(v,L) - max_S d(g,L)
    # (rev lower end added); g -> v: min_S d(g,L) - d(v,L) (rev upper end subtracted),
    # d(L,v) - max_S d(L,g) (fwd lower end added)
    if do_t:
        ht = max(ht, min(least_through(n_seg, na, ct, 1, 2, 4, scratch, lo, hi), BIG))
    if do_s:
        hs = max(hs, min(least_through(n_seg, na, cs, 3, 0, 4, scratch, lo, hi), BIG))
    return ht, hs


@njit(cache=True)
def cut_cells(out_cm, h, w, axis, pos, s):
    """The cut's cells a path can cross at, in order along it: those a move of finite cost
    enters (a path from beyond the cut enters the cut there), and the start where it lies
    on it."""
    n = w if axis == 0 else h
    out = np.empty(n, dtype=np.int64)
    m = 0
    for x in range(n):
        v = pos * w + x if axis == 0 else x * w + pos
        vr = v // w
        vc = v % w
        ok = v == s
        if not ok:
            for k in range(8):
                ur = vr - _DR[k]
                uc = vc - _DC[k]
                if 0 <= ur < h and 0 <= uc < w and out_cm[ur * w + uc, k] < np.inf:
                    ok = True
                    break
        if ok:
            out[m] = v
            m += 1
    return out[:m]


@njit(cache=True)
def _segments(cells, keep, m, ht_g, hs_g, w, best, tol0, max_extent):
    """Greedy segments of the kept cells (in their order), as ``(starts, count)``: a
    segment ends where the next cell would spread its bounds to the goal or from the start
    by more than the tolerance, lies more than ``MAX_GAP`` cells (Chebyshev) from the cell
    before it, or would stretch the segment's box past ``max_extent`` cells.  The tolerance
    is ``tol0`` where a trip through the segment may be the cheapest and grows with how much
    dearer than ``best`` a trip through it must be: a segment's bound takes each minimum
    apart, so it loses up to the two spreads, which matters only where it could be least."""
    starts = np.empty(m + 1, dtype=np.int64)
    n_seg = 0
    pr = pc = -(1 << 40)
    r0 = r1 = c0 = c1 = 0
    t_lo = t_hi = s_lo = s_hi = through = 0.0
    for jj in range(m):
        j = keep[jj]
        r = cells[j] // w
        c = cells[j] % w
        a, b = ht_g[j], hs_g[j]
        gap = max(abs(r - pr), abs(c - pc)) > MAX_GAP
        pr, pc = r, c
        if n_seg > 0 and not gap and max(max(r1, r) - min(r0, r),
                                         max(c1, c) - min(c0, c)) <= max_extent:
            thr = min(through, a + b)
            tol = max(tol0, 0.5 * (thr - best))
            if max(t_hi, a) - min(t_lo, a) <= tol and max(s_hi, b) - min(s_lo, b) <= tol:
                t_lo, t_hi = min(t_lo, a), max(t_hi, a)
                s_lo, s_hi = min(s_lo, b), max(s_hi, b)
                r0, r1, c0, c1 = min(r0, r), max(r1, r), min(c0, c), max(c1, c)
                through = thr
                continue
        starts[n_seg] = jj
        n_seg += 1
        r0 = r1 = r
        c0 = c1 = c
        t_lo = t_hi = a
        s_lo = s_hi = b
        through = a + b
    return starts, n_seg


@njit(cache=True)
def segment_constants(cells, ht_g, hs_g, w, fwd, rev, quant, act, max_extent, max_segments):
    """Split ``cells`` (in an order that keeps neighbours together, e.g. along a cut;
    ``ht_g``, ``hs_g`` the search's bounds there, +inf where the tables prove a cell off every
    start-goal path, which is left out) into at most ``max_segments`` segments and give each
    its constants for :func:`least_through`: ``(seg, ct, cs)``, ``seg[k] = (r0, c0, r1, c1)``
    the segment's box (inclusive), ``ct[k] = (min d(L,g), max d(g,L) per active landmark,
    min h_t)``, ``cs[k] = (min d(g,L), max d(L,g), min h_s)``: each first the entries added,
    then those subtracted."""
    keep = np.empty(cells.shape[0], dtype=np.int64)
    m = 0
    for j in range(cells.shape[0]):
        if ht_g[j] < np.inf and hs_g[j] < np.inf:
            keep[m] = j
            m += 1
    na = act.shape[0]
    best = np.inf  # the least bound on a trip through the segments
    for jj in range(m):
        best = min(best, ht_g[keep[jj]] + hs_g[keep[jj]])
    tol0 = SEGMENT_TOLERANCE * best if best < np.inf else 0.0
    while True:
        starts, n_seg = _segments(cells, keep, m, ht_g, hs_g, w, best, tol0, max_extent)
        if n_seg <= max_segments or tol0 > best:
            break
        tol0 = 2.0 * tol0 + 1e-9
    starts[n_seg] = m
    seg = np.empty((n_seg, 4), dtype=np.int64)
    ct = np.empty((n_seg, 2 * na + 1))
    cs = np.empty((n_seg, 2 * na + 1))
    for k in range(n_seg):
        ct[k, :na] = np.inf
        ct[k, na: 2 * na] = -np.inf
        cs[k, :na] = np.inf
        cs[k, na: 2 * na] = -np.inf
        ct[k, 2 * na] = np.inf
        cs[k, 2 * na] = np.inf
        for jj in range(starts[k], starts[k + 1]):
            j = keep[jj]
            g = cells[j]
            gr = g // w
            gc = g % w
            if jj == starts[k]:
                seg[k, 0] = seg[k, 2] = gr
                seg[k, 1] = seg[k, 3] = gc
            seg[k, 0] = min(seg[k, 0], gr)
            seg[k, 1] = min(seg[k, 1], gc)
            seg[k, 2] = max(seg[k, 2], gr)
            seg[k, 3] = max(seg[k, 3], gc)
            b = qblock(gr, gc, w)
            for i in range(na):
                l = act[i]
                f_lo = min(entry_lo(fwd[g, l], quant, 0, b, l), BIG)
                f_hi = min(entry_hi(fwd[g, l], quant, 0, b, l), BIG)
                r_lo = min(entry_lo(rev[g, l], quant, 1, b, l), BIG)
                r_hi = min(entry_hi(rev[g, l], quant, 1, b, l), BIG)
                ct[k, i] = min(ct[k, i], f_lo)
                ct[k, na + i] = max(ct[k, na + i], r_hi)
                cs[k, i] = min(cs[k, i], r_lo)
                cs[k, na + i] = max(cs[k, na + i], f_hi)
            ct[k, 2 * na] = min(ct[k, 2 * na], ht_g[j])
            cs[k, 2 * na] = min(cs[k, 2 * na], hs_g[j])
    return seg, ct, cs
