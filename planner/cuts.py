"""Cuts: a line of the grid whole-grid searches also bound cells through after a blockage.

Tables built on the as-built costs bound a blocked context admissibly, but they do not see
the detour a blockage forces.  A cut is one row or column: every path between its two sides
enters one of its passable cells, so a cell across it from an endpoint is bounded by the
cheapest trip through them (:mod:`planner.kernels.cuts` has the bound and why the search
stays exact).  :func:`blockage_cut` picks the line the blocked cells cover most, when they
cover enough of it; a planner keeps it for its context (:attr:`planner.Planner.cut`) and
passes it to each whole-grid search, and :func:`cut_arrays` makes the per-query constants
(about 0.4 ms on zion-fine).  Nothing is computed when the change is applied.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hophy_store.errors import InputError

from .kernels import bidir as KB
from .kernels import cuts as KC
from .kernels import search as K

__all__ = ["CUT_MIN_SHARE", "Cut", "blockage_cut", "check_cut", "cut_arrays"]

#: Share of a row or column the blocked cells must cover for :func:`blockage_cut` to cut
#: through it.
CUT_MIN_SHARE = 0.25


@dataclass(frozen=True)
class Cut:
    """A row (``axis`` 0) or column (1) ``pos`` searches bound cells through."""

    axis: int
    pos: int

    def __post_init__(self) -> None:
        if self.axis not in (0, 1):
            raise InputError(f"cut axis must be 0 (a row) or 1 (a column), got {self.axis}")


def blockage_cut(blocked_ids: np.ndarray, shape: tuple[int, int],
                 min_share: float = CUT_MIN_SHARE) -> Cut | None:
    """The row or column whose largest share the blocked cells (``blocked_ids``, flat)
    cover, when that share is at least ``min_share`` (of a band of lines covered alike, the
    first); else None.  A wall across the map is then bounded by the detour around it."""
    h, w = shape
    ids = np.asarray(blocked_ids, dtype=np.int64).reshape(-1)
    if ids.size == 0:
        return None
    rows = np.bincount(ids // w, minlength=h) / w
    cols = np.bincount(ids % w, minlength=w) / h
    axis, shares = (0, rows) if rows.max() >= cols.max() else (1, cols)
    if shares.max() < min_share:
        return None
    # of a band of lines blocked alike, the first (an edge): on zion-fine's wall, 65 rows
    # thick, its top row expanded 0.14-0.61 M cells on the slow pairs, its middle row
    # 0.31-0.83 M (cells beside the wall's face are bounded loosely)
    return Cut(axis, int(np.argmax(shares)))


def check_cut(cut: object, shape: tuple[int, int]) -> Cut | None:
    """A :class:`Cut` from a Cut or ``(axis, index)``, or an InputError saying what is
    wrong."""
    if cut is None:
        return None
    if not isinstance(cut, Cut):
        try:
            axis, pos = (int(x) for x in cut)  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise InputError(f"cut must be a planner.cuts.Cut, (0, row) or (1, column), "
                             f"got {cut!r}") from None
        cut = Cut(axis, pos)
    if not 0 <= cut.pos < shape[cut.axis]:
        raise InputError(f"cut {'row' if cut.axis == 0 else 'column'} {cut.pos} is off the "
                         f"{shape[0]} x {shape[1]} grid")
    return cut


def cut_arrays(out_cm: np.ndarray, shape: tuple[int, int], s: int, t: int,
               params: np.ndarray, sets: tuple, cut: Cut | None
               ) -> tuple[tuple, list[tuple | None]]:
    """``(sets, cuts)``: the search's table sets, the first set's active landmarks as a
    cut wants them, and each side's ``cut`` argument of the kernels (each its own scratch
    rows): the cut's constants for this pair, or None when no cut is given or both
    endpoints lie on one side of it (a cell across it is then off the way)."""
    h, w = shape
    none: list[tuple | None] = [None, None]  # the kernels then compile without cuts
    if cut is None:
        return sets, none
    side = [(0 if x == cut.pos else (1 if x > cut.pos else -1))
            for x in ((s // w, t // w) if cut.axis == 0 else (s % w, t % w))]
    if side[0] == side[1] != 0:
        return sets, none
    fwd, rev, quant, act0 = sets[0]
    cells = KC.cut_cells(out_cm, h, w, cut.axis, cut.pos, s)
    ht, hs = KB.bounds_at(cells, s, t, w, params, sets)
    # the first set's active landmarks become the legs': the search's own bounds at the
    # cut (what the cut's bound adds to) and beyond it then look along the detour
    act = _cut_landmarks(fwd, rev, quant, w, s, t, cells, ht, hs, len(act0))
    sets = ((fwd, rev, quant, act),) + tuple(sets[1:])
    ht, hs = KB.bounds_at(cells, s, t, w, params, sets)
    seg, ct, cs = KC.cut_constants(cells, ht, hs, cut.axis, w, fwd, rev, quant, act)
    cut_i = np.array([cut.axis, cut.pos, side[1], side[0]], dtype=np.int64)
    return sets, [(cut_i, seg, ct, cs, KC.scratch_for(act.size)) for _ in range(2)]


def _cut_landmarks(fwd: np.ndarray, rev: np.ndarray, quant: np.ndarray, w: int, s: int,
                   t: int, cells: np.ndarray, ht: np.ndarray, hs: np.ndarray,
                   k: int) -> np.ndarray:
    """The landmarks of the first table set that bound the two legs of a trip through the
    cut best, the active ones of a search with a cut:
    ``k`` of them (at least 8), alternately ``s -> g`` and ``g -> t``, ``g`` the cell of the
    cut with the least bound on a trip through it.  The landmarks that bound ``d(s, t)``
    best look along the straight line, which a blockage closes; the detour's legs point
    elsewhere (zion-fine, a wall across the middle, five slow pairs: 0.09-0.75 M cells
    expanded against 0.09-0.95 M with the straight line's landmarks)."""
    n_l = fwd.shape[1]
    k = min(max(k, 8), n_l)
    through = ht + hs
    if cells.size == 0 or not np.isfinite(through).any():
        return np.arange(k, dtype=np.int64)
    g = int(cells[int(np.argmin(through))])
    legs = (K.landmark_scores(fwd, rev, quant, w, s, g),
            K.landmark_scores(fwd, rev, quant, w, g, t))
    chosen: list[int] = []
    for i in range(k):  # alternate between the legs' rankings
        for l in np.argsort(-legs[i % 2], kind="stable"):
            if int(l) not in chosen:
                chosen.append(int(l))
                break
    return np.sort(np.array(chosen, dtype=np.int64))
