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
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .search import _DC, _DR, ALT_MARGIN, BIG, _base_h, entry_hi, entry_lo, qblock, qslot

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



def scratch_for(n_active: int) -> np.ndarray:
    """A search side's own scratch rows for :func:`cut_bounds`."""
    return np.empty((5, max(n_active, MAX_SEGMENTS)))


@njit(cache=True, inline="always")
def cut_side(vr, vc, cut_i):
    """Which side of the cut a cell is on: -1, 0 (on it) or +1."""
    x = vr if cut_i[0] == 0 else vc
    p = cut_i[1]
    if x == p:
        return 0
    return 1 if x > p else -1


@njit(cache=True, inline="always")
def _segment_base(vr, vc, row, pos, a, z, per_move, per_cell):
    """The octile bound from ``(vr, vc)`` to the nearest cell of a segment ``a..z`` of the
    cut (symmetric: a bound both ways)."""
    if row:
        return _base_h(vr, vc, pos, min(max(vc, a), z), per_move, per_cell)
    return _base_h(vr, vc, min(max(vr, a), z), pos, per_move, per_cell)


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
def cut_bounds(v, vr, vc, w, ht, hs, per_move, per_cell, cut_i, seg, ct, cs, fwd, rev, quant,
               act, scratch):
    """``(ht, hs)`` raised by the cut's bounds where ``v`` lies across the cut from the goal
    (``ht``) or the start (``hs``); entries clamped to ``BIG`` as the landmark bounds are, so
    a result at or above ``BIG / 2`` means the cell cannot reach the goal through the cut
    (the caller turns it into +inf).  ``scratch`` is float64 ``(5, max(len(act),
    MAX_SEGMENTS))``.  A segment whose octile term alone cannot beat the best so far is not
    read further: the nearest-looking segment is read first."""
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
    b = qblock(vr, vc, w)
    slot = qslot(vr, vc)
    for i in range(na):
        l = act[i]
        scratch[0, i] = min(entry_lo(fwd[b, l, slot], quant, 0, b, l), BIG)
        scratch[1, i] = min(entry_hi(fwd[b, l, slot], quant, 0, b, l), BIG)
        scratch[2, i] = min(entry_lo(rev[b, l, slot], quant, 1, b, l), BIG)
        scratch[3, i] = min(entry_hi(rev[b, l, slot], quant, 1, b, l), BIG)
    row = cut_i[CUT_AXIS] == 0
    pos = cut_i[CUT_POS]
    n_seg = seg.shape[0]
    for j in range(2):
        if (j == 0 and not do_t) or (j == 1 and not do_s):
            continue
        c = ct if j == 0 else cs
        # v -> g: min_S d(L,g) - d(L,v) (fwd upper end subtracted), d(v,L) - max_S d(g,L)
        # (rev lower end added); g -> v: min_S d(g,L) - d(v,L) (rev upper end subtracted),
        # d(L,v) - max_S d(L,g) (fwd lower end added)
        far = 1 if j == 0 else 3
        near = 2 if j == 0 else 0
        first = -1
        first_lb = np.inf
        for k in range(n_seg):
            x = _segment_base(vr, vc, row, pos, seg[k, 0], seg[k, 1], per_move, per_cell)
            scratch[4, k] = x
            if x + c[k, 2 * na] < first_lb:
                first_lb = x + c[k, 2 * na]
                first = k
        best = np.inf
        if first >= 0:
            best = _through(first, na, c, far, near, scratch, scratch[4, first], lo, hi)
        for k in range(n_seg):
            if k == first or scratch[4, k] + c[k, 2 * na] >= best:
                continue
            best = min(best, _through(k, na, c, far, near, scratch, scratch[4, k], lo, hi))
        if j == 0:
            ht = max(ht, min(best, BIG))
        else:
            hs = max(hs, min(best, BIG))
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
def _segments(cells, keep, m, ht_g, hs_g, axis, w, best, tol0):
    """Greedy segments of the kept cells, as ``(starts, count)``: a segment ends where the
    next cell would spread its bounds to the goal or from the start by more than the
    tolerance, or lies past a gap of more than ``MAX_GAP`` cells.  The tolerance is
    ``tol0`` where a trip through the segment may be the cheapest and grows with how much
    dearer than ``best`` a trip through it must be: a segment's bound takes each minimum
    apart, so it loses up to the two spreads, which matters only where it could be least."""
    starts = np.empty(m + 1, dtype=np.int64)
    n_seg = 0
    prev = -(1 << 40)
    t_lo = t_hi = s_lo = s_hi = through = 0.0
    for jj in range(m):
        j = keep[jj]
        x = cells[j] % w if axis == 0 else cells[j] // w
        a, b = ht_g[j], hs_g[j]
        gap = x - prev > MAX_GAP
        prev = x
        if n_seg > 0 and not gap:  # the cell joins the segment if its spreads stay small
            thr = min(through, a + b)
            tol = max(tol0, 0.5 * (thr - best))
            if max(t_hi, a) - min(t_lo, a) <= tol and max(s_hi, b) - min(s_lo, b) <= tol:
                t_lo, t_hi = min(t_lo, a), max(t_hi, a)
                s_lo, s_hi = min(s_lo, b), max(s_hi, b)
                through = thr
                continue
        starts[n_seg] = jj
        n_seg += 1
        t_lo = t_hi = a
        s_lo = s_hi = b
        through = a + b
    return starts, n_seg


@njit(cache=True)
def cut_constants(cells, ht_g, hs_g, axis, w, fwd, rev, quant, act):
    """Split the cut's ``cells`` (in order along it; ``ht_g``, ``hs_g`` the search's bounds
    there, +inf where the tables prove a cell off every start-goal path, which is left out)
    into segments and give each its constants for :func:`cut_bounds`: ``(seg, ct, cs)``,
    ``seg[k] = (first, last)`` position along the cut, ``ct[k] = (min d(L,g), max d(g,L)
    per active landmark, min h_t)``, ``cs[k] = (min d(g,L), max d(L,g), min h_s)``: each
    first the entries added, then those subtracted."""
    keep = np.empty(cells.shape[0], dtype=np.int64)
    m = 0
    for j in range(cells.shape[0]):
        if ht_g[j] < np.inf and hs_g[j] < np.inf:
            keep[m] = j
            m += 1
    na = act.shape[0]
    best = np.inf  # the least bound on a trip through the cut
    for jj in range(m):
        best = min(best, ht_g[keep[jj]] + hs_g[keep[jj]])
    tol0 = SEGMENT_TOLERANCE * best if best < np.inf else 0.0
    while True:
        starts, n_seg = _segments(cells, keep, m, ht_g, hs_g, axis, w, best, tol0)
        if n_seg <= MAX_SEGMENTS or tol0 > best:
            break
        tol0 = 2.0 * tol0 + 1e-9
    starts[n_seg] = m
    seg = np.empty((n_seg, 2), dtype=np.int64)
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
            x = gc if axis == 0 else gr
            if jj == starts[k]:
                seg[k, 0] = x
            seg[k, 1] = x
            b = qblock(gr, gc, w)
            slot = qslot(gr, gc)
            for i in range(na):
                l = act[i]
                f_lo = min(entry_lo(fwd[b, l, slot], quant, 0, b, l), BIG)
                f_hi = min(entry_hi(fwd[b, l, slot], quant, 0, b, l), BIG)
                r_lo = min(entry_lo(rev[b, l, slot], quant, 1, b, l), BIG)
                r_hi = min(entry_hi(rev[b, l, slot], quant, 1, b, l), BIG)
                ct[k, i] = min(ct[k, i], f_lo)
                ct[k, na + i] = max(ct[k, na + i], r_hi)
                cs[k, i] = min(cs[k, i], r_lo)
                cs[k, na + i] = max(cs[k, na + i], f_hi)
            ct[k, 2 * na] = min(ct[k, 2 * na], ht_g[j])
            cs[k, 2 * na] = min(cs[k, 2 * na], hs_g[j])
    return seg, ct, cs
