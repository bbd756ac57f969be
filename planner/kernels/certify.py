"""Optimality certificate for a corridor-restricted search.

A path that leaves the corridor must step onto a cell ``b`` of the corridor's outer ring
(cells outside it with a neighbour inside).  Its cost is at least ``LB(s, b) + LB(b, t)``,
with admissible landmark/octile bounds.  If that sum is at least the corridor optimum for
every ring cell, no path outside the corridor is cheaper: the corridor answer is the exact
optimum on the whole grid.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .search import _alt_h, _base_h


@njit(cache=True)
def uncertified_ring_cells(ring: np.ndarray, s: int, t: int, w: int, h_params: np.ndarray,
                           fwd: np.ndarray, rev: np.ndarray, upper: float,
                           valid: np.ndarray) -> int:
    """How many ring cells could still carry a path cheaper than ``upper`` (0 = certified)."""
    sr, sc = s // w, s % w
    tr, tc = t // w, t % w
    per_move = h_params[0]
    per_cell = h_params[1]
    use_alt = fwd.shape[1] > 0
    bad = 0
    for i in range(ring.shape[0]):
        b = ring[i]
        if not valid[b]:
            continue
        br, bc = b // w, b % w
        lb_sb = _base_h(sr, sc, br, bc, per_move, per_cell)
        lb_bt = _base_h(br, bc, tr, tc, per_move, per_cell)
        if use_alt:
            a1 = _alt_h(s, fwd, rev, fwd[b], rev[b])
            if a1 > lb_sb:
                lb_sb = a1
            a2 = _alt_h(b, fwd, rev, fwd[t], rev[t])
            if a2 > lb_bt:
                lb_bt = a2
        if lb_sb + lb_bt < upper:
            bad += 1
    return bad


@njit(cache=True)
def uncertified_in_box(sub: np.ndarray, r0: int, c0: int, h: int, w: int, s: int, t: int,
                       h_params: np.ndarray, fwd: np.ndarray, rev: np.ndarray, upper: float,
                       valid: np.ndarray) -> int:
    """:func:`uncertified_ring_cells` for the outer ring of the corridor ``sub`` (bool, placed at
    ``(r0, c0)`` on an ``h`` x ``w`` grid), found in one pass without building the ring."""
    sh, sw = sub.shape
    ring = np.empty(2 * (sh + sw) + 8, dtype=np.int64)
    n = 0
    bad = 0
    for rr in range(-1, sh + 1):
        r = r0 + rr
        if r < 0 or r >= h:
            continue
        for cc in range(-1, sw + 1):
            c = c0 + cc
            if c < 0 or c >= w:
                continue
            if 0 <= rr < sh and 0 <= cc < sw and sub[rr, cc]:
                continue
            touches = False
            for dr in range(-1, 2):
                for dc in range(-1, 2):
                    a, b = rr + dr, cc + dc
                    if 0 <= a < sh and 0 <= b < sw and sub[a, b]:
                        touches = True
            if not touches:
                continue
            ring[n] = r * w + c
            n += 1
            if n == ring.shape[0]:
                bad += uncertified_ring_cells(ring, s, t, w, h_params, fwd, rev, upper, valid)
                n = 0
    if n:
        bad += uncertified_ring_cells(ring[:n], s, t, w, h_params, fwd, rev, upper, valid)
    return bad
