"""Level regions: where the costs are a wetter banked level's, bound cells with its tables.

After rain over part of the map the searches bound cells with the as-built tables no GSNode
is drier than (often the dry ones), which see the rained area's costs as dry.  A
:class:`LevelRegion` is the set of cost tiles that hold a wetter banked level's costs (their
blocked moves written in or not: those only cost more) together with that level's rain
tables: inside it those tables bound a trip that stays in it, and a trip that leaves it does
so through its edge (:mod:`planner.kernels.regions` has the bound and why the search stays
exact).  A planner finds its region from its cost tiles at each whole-grid search
(:meth:`planner.Planner.level_region`), and :func:`region_arrays` makes the per-query
constants (the edge's segments, as a cut's: :func:`planner.cuts.cut_arrays`).  Nothing is
computed when a change is applied.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hophy_store.errors import InputError

from .costbank import LEVELS
from .cuts import leg_landmarks
from .kernels import bidir as KB
from .kernels import cuts as KC
from .kernels import regions as KR
from .kernels import search as K
from .search import Landmarks

__all__ = ["EDGE_SEGMENT_CELLS", "LevelRegion", "check_region", "region_arrays",
           "region_level"]

#: A segment of a region's edge spans at most this many cells each way (the edge turns
#: where a cut's line does not, and the box around a segment is what a cell's octile term
#: reads).
EDGE_SEGMENT_CELLS = int(__import__("os").environ.get("HOPHY_EDGE_CELLS", "64"))
#: Segments a region's edge is split into at most: every cell in the region reads them.
EDGE_SEGMENTS = int(__import__("os").environ.get("HOPHY_EDGE_SEGMENTS", "16"))


@dataclass(frozen=True, eq=False)
class LevelRegion:
    """The cost tiles (``tiles``, bool ``(nty, ntx)`` of ``tile`` cells a side) whose every
    move costs at least what it costs at weather ``level`` over the whole map, and that
    level's as-built ``tables``.  ``edge`` (made on first use) are its cells with a
    neighbour outside it."""

    level: str
    tile: int
    tiles: np.ndarray
    tables: Landmarks
    shape: tuple[int, int]
    _edge: list = field(default_factory=list, repr=False)

    @property
    def flat_tiles(self) -> np.ndarray:
        """The tiles as the kernels read them: uint8, row-major."""
        return np.ascontiguousarray(self.tiles, dtype=np.uint8).reshape(-1)

    @property
    def edge(self) -> np.ndarray:
        """Flat ids of the region's cells with a neighbour on the grid outside it, tile rim
        by tile rim."""
        if not self._edge:
            nty, ntx = self.tiles.shape
            self._edge.append(KR.edge_cells(self.flat_tiles, nty, ntx, self.tile,
                                            *self.shape))
        return self._edge[0]

    def contains(self, cell: int) -> bool:
        """Whether flat cell ``cell`` is in the region."""
        r, c = divmod(int(cell), self.shape[1])
        return bool(self.tiles[r // self.tile, c // self.tile])


def region_level(level_tiles: Callable[[str], np.ndarray], bounded: str,
                 tables: dict[str, Landmarks]) -> tuple[str, np.ndarray] | None:
    """``(level, tiles)``: of the levels wetter than ``bounded`` (the level of the tables the
    search bounds with) that have ``tables``, the one whose tiles (``level_tiles(level)``,
    :meth:`planner.costcache.TiledCosts.level_tiles`) are the most, the wetter on a tie; None
    when no such level holds a tile."""
    if bounded not in LEVELS:
        return None
    best: tuple[int, str, np.ndarray] | None = None
    for level in LEVELS[LEVELS.index(bounded) + 1:]:
        if level not in tables:
            continue
        tiles = level_tiles(level)
        n = int(tiles.sum())
        if n and (best is None or n >= best[0]):
            best = (n, level, tiles)
    return None if best is None else (best[1], best[2])


def check_region(region: object, shape: tuple[int, int]) -> None:
    """Nothing, or an InputError saying what is wrong with ``region`` for a grid of
    ``shape``."""
    if region is None:
        return
    if not isinstance(region, LevelRegion):
        raise InputError(f"region must be a planner.regions.LevelRegion, got "
                         f"{type(region).__name__}")
    nty, ntx = (-(-shape[0] // region.tile), -(-shape[1] // region.tile))
    if region.shape != tuple(shape) or region.tiles.shape != (nty, ntx):
        raise InputError(f"the region is for a {region.shape} grid of {region.tiles.shape} "
                         f"tiles, not {tuple(shape)} ({nty}, {ntx})")
    if region.tables.shape != tuple(shape):
        raise InputError(f"the region's tables were built for a {region.tables.shape} grid, "
                         f"not {tuple(shape)}")


def region_arrays(region: LevelRegion | None, s: int, t: int, params: np.ndarray,
                  sets: tuple, k: int) -> list[tuple | None]:
    """Each search side's ``region`` argument of the kernels (each its own scratch rows):
    the region's edge segments and constants for this pair, or None when there is no
    region.  ``sets`` the search's table sets: their bounds at the edge are what a trip
    through it adds where the endpoint is outside the region, and their first set bounds the
    legs outside it where the endpoint is inside.  ``k`` landmarks of each are active: those
    that bound the legs of a trip through the edge's likeliest cell best, or the pair itself
    when both endpoints lie in the region."""
    if region is None:
        return [None, None]
    w = region.shape[1]
    lm = region.tables
    fwd, rev, quant = lm.fwd_cells, lm.rev_cells, lm.quant
    fwd_d, rev_d, quant_d, _ = sets[0]
    t_in, s_in = region.contains(t), region.contains(s)
    cells = region.edge
    ht, hs = KB.bounds_at(cells, s, t, w, params, sets)
    on = np.isfinite(ht) & np.isfinite(hs)  # the edge cells a start-goal path may cross at
    cells, ht, hs = cells[on], ht[on], hs[on]
    if t_in and s_in:
        act = K.active_landmarks(fwd, rev, quant, w, s, t, min(k, lm.n_landmarks))
    else:
        act = leg_landmarks(fwd, rev, quant, w, s, t, cells, ht, hs, k)
    act_d = leg_landmarks(fwd_d, rev_d, quant_d, w, s, t, cells, ht, hs, k) \
        if (t_in or s_in) else act[:0]
    if t_in or s_in:  # the region's own bounds from the edge on into it
        ht_in, hs_in = KB.bounds_at(cells, s, t, w, params, ((fwd, rev, quant, act),))
    # to the goal: legs to the edge on the search's tables when the goal is in the region
    # (then on in it), else on the region's (then on with the search's bounds)
    d_t = np.maximum(ht, ht_in) if t_in else ht
    legs_t = (fwd_d, rev_d, quant_d, act_d) if t_in else (fwd, rev, quant, act)
    seg_t, ct, _ = KC.segment_constants(cells, d_t, d_t, w, *legs_t, EDGE_SEGMENT_CELLS,
                                        EDGE_SEGMENTS)
    d_s = np.maximum(hs, hs_in) if s_in else hs
    legs_s = (fwd_d, rev_d, quant_d, act_d) if s_in else (fwd, rev, quant, act)
    seg_s, _, cs = KC.segment_constants(cells, d_s, d_s, w, *legs_s, EDGE_SEGMENT_CELLS,
                                        EDGE_SEGMENTS)
    ends = np.empty((4, act.size))
    for i, (table, v, d, upper) in enumerate(((fwd, t, 0, False), (rev, t, 1, True),
                                              (fwd, s, 0, True), (rev, s, 1, False))):
        ends[i] = np.minimum(K.table_row(table, v, w, quant, d, upper)[act], K.BIG)
    nty, ntx = region.tiles.shape
    reg_i = np.zeros(KR.REG_LEN, dtype=np.int64)
    reg_i[KR.REG_T_IN], reg_i[KR.REG_S_IN] = int(t_in), int(s_in)
    reg_i[KR.REG_TILE], reg_i[KR.REG_NTX] = region.tile, ntx
    flat = region.flat_tiles
    width = max(act.size, act_d.size)
    return [(reg_i, flat, seg_t, ct, seg_s, cs, fwd, rev, quant, act, ends, fwd_d, rev_d,
             quant_d, act_d, KC.scratch_for(width, 10)) for _ in range(2)]
