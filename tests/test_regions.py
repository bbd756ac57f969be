"""Level regions (planner.regions, planner.kernels.regions): cells whose moves cost at least a
wetter level's are bounded with that level's tables, inside the region and through its edge —
admissible against scipy's exact distances, exact searches, and fewer cells."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit
from scipy.sparse.csgraph import dijkstra as scipy_dijkstra

from hophy_store.errors import InputError
from hophy_store.grid import DIR_LEN
from planner.bidirectional import _table_sets, bidirectional_astar, cell_major_costs
from planner.kernels import bidir as KB
from planner.kernels import regions as KR
from planner.regions import LevelRegion, region_arrays
from planner.search import Landmarks, _lower_bound
from test_search import LB, directed_csr, random_costs

TILE = 8


def _rained(seed: int, h: int = 40, w: int = 48, p_inf: float = 0.05):
    """Dry costs and tables, a wetter level's costs (each cell's moves dearer by its own
    factor) and tables, region tiles, and the context: the wetter costs out of the region's
    cells (some of its moves blocked), the dry ones elsewhere."""
    rng = np.random.default_rng(seed)
    dry = random_costs(rng, h, w, p_inf)
    wet = (dry * rng.uniform(1.2, 2.5, (1, h, w))).astype(np.float32)
    tiles = np.zeros((-(-h // TILE), -(-w // TILE)), dtype=bool)
    tiles[:, : tiles.shape[1] // 2] = True  # the west half ...
    tiles[0, :] = True  # ... and the top row of tiles
    tiles[2, 1] = False  # with a hole
    cells = np.kron(tiles, np.ones((TILE, TILE), dtype=bool))[:h, :w]
    cur = np.where(cells[None], wet, dry)
    blocked = cells & (rng.random((h, w)) < 0.03)  # dearer still: moves out of them closed
    cur[:, blocked] = np.inf
    dry_lm = Landmarks.build(dry, (h, w), 8, progress=False, threads=1)
    wet_lm = Landmarks.build(wet, (h, w), 6, progress=False, threads=1)
    return cur, dry_lm, LevelRegion("medium", TILE, tiles, wet_lm, (h, w)), cells


@njit(cache=False)
def _bounds_of(cells, s, t, w, params, sets, region):
    rows = KB._endpoint_rows(sets, w, s, t)
    out = np.empty((cells.shape[0], 2))
    for j in range(cells.shape[0]):
        a, b = KB._bounds(cells[j], w, s // w, s % w, t // w, t % w, params[0], params[1],
                          sets, rows, None, region)
        out[j, 0] = a
        out[j, 1] = b
    return out


def _params(*tables: Landmarks) -> np.ndarray:
    return np.array([*_lower_bound(LB["lower_bound"], LB["cell_size_m"])[:2],
                     max(t.finite_max() for t in tables), max(t.quantum_max() for t in tables)])


def test_the_edge_is_every_region_cell_with_a_neighbour_outside():
    """The edge cells against a brute-force scan of the cells and their eight neighbours."""
    _, _, region, cells = _rained(0, 37, 45)
    h, w = cells.shape
    pad = np.pad(cells, 1, constant_values=True)  # off the grid is not outside
    outside = np.zeros_like(cells)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            outside |= ~pad[1 + dr: 1 + dr + h, 1 + dc: 1 + dc + w]
    want = np.flatnonzero(cells & outside)
    got = region.edge
    assert np.array_equal(np.unique(got), want)
    assert got.size == want.size  # each cell once


@pytest.mark.parametrize("seed", range(3))
def test_every_region_bound_is_below_the_exact_distance(seed):
    """At every cell of an s-t path, the bounds with the region are at most scipy's exact
    d(v, t) and d(s, v) on the context's costs, for endpoints in and out of the region; and
    they bound some cells higher than the dry tables alone."""
    cur, dry_lm, region, cells = _rained(seed)
    h, w = cur.shape[1:]
    g = directed_csr(cur)
    params = _params(dry_lm, region.tables)
    every = np.arange(h * w, dtype=np.int64)
    rng = np.random.default_rng(50 + seed)
    inside, outside = np.flatnonzero(cells), np.flatnonzero(~cells)
    raised = 0
    for s_pool, t_pool in ((inside, outside), (outside, inside), (inside, inside),
                           (outside, outside)):
        for _ in range(3):
            s, t = int(rng.choice(s_pool)), int(rng.choice(t_pool))
            d_from_s = scipy_dijkstra(g, indices=s)
            d_to_t = scipy_dijkstra(g.T.tocsr(), indices=t)
            sets = _table_sets(dry_lm, None, w, s, t, 4)
            plain = _bounds_of(every, s, t, w, params, sets, None)
            b = _bounds_of(every, s, t, w, params, sets,
                           region_arrays(region, s, t, params, sets, 4)[0])
            slack = 1e-6 * np.nanmax(np.where(np.isfinite(d_to_t), d_to_t, 0)) + 1e-6
            on = np.isfinite(d_to_t) & np.isfinite(d_from_s)  # the cells of s-t paths
            assert (b[on, 0] <= d_to_t[on] + slack).all()
            assert (b[on, 1] <= d_from_s[on] + slack).all()
            assert (b >= plain).all()  # the region only raises bounds
            raised += int((b[on, 0] > plain[on, 0] + 1.0).sum())
    assert raised > 0


@pytest.mark.parametrize("seed", range(4))
def test_searches_with_a_region_equal_scipy(seed):
    """Bidirectional searches with the region answer scipy's optimum for pairs in and out of
    it (no path where there is none), as they do without it."""
    cur, dry_lm, region, _ = _rained(seed, 33 + seed, 41)
    h, w = cur.shape[1:]
    g = directed_csr(cur)
    out_cm = cell_major_costs(cur, (h, w))
    rng = np.random.default_rng(seed)
    for _ in range(30):
        s = (int(rng.integers(0, h)), int(rng.integers(0, w)))
        t = (int(rng.integers(0, h)), int(rng.integers(0, w)))
        want = scipy_dijkstra(g, indices=s[0] * w + s[1])[t[0] * w + t[1]]
        for reg in (None, region):
            r = bidirectional_astar(out_cm, (h, w), s, t, landmarks=dry_lm, region=reg, **LB)
            if np.isfinite(want):
                assert r.status == "EXACT" and r.cost == pytest.approx(want, rel=1e-6)
            else:
                assert r.status != "EXACT"


def test_a_region_saves_cells_on_trips_through_it():
    """On smooth costs, trips into, out of and across a region of dearer costs expand fewer
    cells with the region than with the dry tables alone, at the same optimum."""
    rng = np.random.default_rng(7)
    h, w, tile = 96, 128, 16
    dry = (rng.uniform(1.0, 1.3, (8, h, w)) * DIR_LEN[:, None, None]).astype(np.float32)
    wet = (dry * 2.0).astype(np.float32)
    tiles = np.zeros((h // tile, w // tile), dtype=bool)
    tiles[:, : w // tile // 2] = True
    cur = np.where(np.kron(tiles, np.ones((tile, tile), bool))[None], wet, dry)
    dry_lm = Landmarks.build(dry, (h, w), 8, progress=False, threads=1)
    region = LevelRegion("medium", tile, tiles, Landmarks.build(wet, (h, w), 8,
                                                                 progress=False, threads=1),
                         (h, w))
    out_cm = cell_major_costs(cur, (h, w))
    with_region = without = 0
    for s, t in (((5, 5), (90, 120)), ((80, 10), (10, 60)), ((40, 120), (50, 3)),
                 ((10, 20), (85, 50))):
        a = bidirectional_astar(out_cm, (h, w), s, t, landmarks=dry_lm, **LB)
        b = bidirectional_astar(out_cm, (h, w), s, t, landmarks=dry_lm, region=region, **LB)
        assert b.cost == pytest.approx(a.cost, rel=1e-9)
        without += a.expansions
        with_region += b.expansions
    assert with_region < 0.6 * without


def test_a_bad_region_is_refused_with_what_is_wrong():
    cur, dry_lm, region, _ = _rained(0)
    h, w = cur.shape[1:]
    out_cm = cell_major_costs(cur, (h, w))
    with pytest.raises(InputError, match="LevelRegion"):
        bidirectional_astar(out_cm, (h, w), (0, 0), (5, 5), landmarks=dry_lm,
                            region=object(), **LB)
    small = LevelRegion("medium", TILE, region.tiles[:-1], region.tables, (h, w))
    with pytest.raises(InputError, match="tiles"):
        bidirectional_astar(out_cm, (h, w), (0, 0), (5, 5), landmarks=dry_lm,
                            region=small, **LB)


def test_in_region_reads_the_tile_of_a_cell():
    tiles = np.array([[1, 0], [0, 1]], dtype=np.uint8).reshape(-1)
    reg_i = np.array([0, 0, 4, 2], dtype=np.int64)
    got = [[KR.in_region(r, c, reg_i, tiles) for c in range(8)] for r in range(8)]
    want = np.kron(np.array([[1, 0], [0, 1]]), np.ones((4, 4))).astype(bool)
    assert np.array_equal(np.array(got), want)
