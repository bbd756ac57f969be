"""Cut bounds (planner.kernels.cuts): bounds through a blocked row or column that the landmark
tables do not know — admissible against scipy's exact distances, exact searches, fewer cells,
and a planner that cuts through a wall it was told about (real DuckDB store, real Block)."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit
from scipy.sparse.csgraph import dijkstra as scipy_dijkstra

from hophy_store.errors import InputError
from hophy_store.grid import DIR_LEN, DIRS
from planner.bidirectional import _table_sets, bidirectional_astar, cell_major_costs
from planner.cuts import Cut, blockage_cut, cut_arrays
from planner.kernels import bidir as KB
from planner.search import Landmarks, _lower_bound
from test_planner_updates import _area, store_copy  # noqa: F401  (store_copy is a fixture)
from test_search import LB, directed_csr, random_costs


def _block(costs: np.ndarray, blocked: np.ndarray) -> np.ndarray:
    """``costs`` with every move into or out of a ``blocked`` cell infinite, as a planner
    writes a blockage."""
    out = costs.copy()
    h, w = blocked.shape
    out[:, blocked] = np.inf
    rr, cc = np.nonzero(blocked)
    for k, (dr, dc) in enumerate(DIRS):
        r, c = rr - dr, cc - dc
        ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        out[k, r[ok], c[ok]] = np.inf
    return out


def _walled(seed: int, h: int = 36, w: int = 48):
    """Dry costs, landmark tables on them, and the costs with a wall across the middle row
    band (open at both ends) that the tables do not know."""
    rng = np.random.default_rng(seed)
    dry = random_costs(rng, h, w, 0.05)
    dry[:, :, w // 2] = np.where(np.isinf(dry[:, :, w // 2]), 1.0, dry[:, :, w // 2])  # no leaky wall
    lm = Landmarks.build(dry, (h, w), 8, progress=False, threads=1)
    wall = np.zeros((h, w), dtype=bool)
    wall[h // 2 - 1: h // 2 + 2, 4: w - 4] = True
    return dry, lm, _block(dry, wall), wall


@njit(cache=False)
def _bounds_of(cells, s, t, w, params, sets, cut):
    rows = KB._endpoint_rows(sets, w, s, t)
    out = np.empty((cells.shape[0], 2))
    for j in range(cells.shape[0]):
        a, b = KB._bounds(cells[j], w, s // w, s % w, t // w, t % w, params[0], params[1],
                          sets, rows, cut)
        out[j, 0] = a
        out[j, 1] = b
    return out


@pytest.mark.parametrize("seed", range(3))
def test_every_cut_bound_is_below_the_exact_distance(seed):
    """At every cell of an s-t path, the search's bounds with a cut (the wall's row, and
    other rows and columns) are at most scipy's exact d(v, t) and d(s, v) on the walled
    costs (a cell off every such path may be bounded +inf: the search skips it)."""
    dry, lm, cur, _ = _walled(seed)
    h, w = cur.shape[1:]
    g = directed_csr(cur)
    out_cm = cell_major_costs(cur, (h, w))
    rng = np.random.default_rng(100 + seed)
    params = np.array([*_lower_bound(LB["lower_bound"], LB["cell_size_m"])[:2],
                       lm.finite_max(), lm.quantum_max()])
    cells = np.arange(h * w, dtype=np.int64)
    checked = raised = 0
    for _ in range(6):
        s = int(rng.integers(0, w * 6))  # above the wall
        t = int(h * w - 1 - rng.integers(0, w * 6))  # below it
        d_from_s = scipy_dijkstra(g, indices=s)
        d_to_t = scipy_dijkstra(g.T.tocsr(), indices=t)
        for cut in ((0, h // 2), (0, int(rng.integers(0, h))), (1, int(rng.integers(0, w)))):
            sets = _table_sets(lm, None, w, s, t, 4)
            plain = _bounds_of(cells, s, t, w, params, sets, cut_arrays(
                out_cm, (h, w), s, t, params, sets, None)[1][0])
            sets, cuts = cut_arrays(out_cm, (h, w), s, t, params, sets, Cut(*cut))
            b = _bounds_of(cells, s, t, w, params, sets, cuts[0])
            slack = 1e-6 * np.nanmax(np.where(np.isfinite(d_to_t), d_to_t, 0)) + 1e-6
            on = np.isfinite(d_to_t) & np.isfinite(d_from_s)  # the cells of s-t paths
            assert (b[on, 0] <= d_to_t[on] + slack).all(), cut
            assert (b[on, 1] <= d_from_s[on] + slack).all(), cut
            checked += 1
            if cut == (0, h // 2):
                raised += int((b[on, 0] > plain[on, 0] + 1.0).sum())
    assert checked == 18
    assert raised > 0  # the wall's row bounds some cells higher than the tables alone


@pytest.mark.parametrize("seed", range(4))
def test_searches_with_any_cut_equal_scipy(seed):
    """Bidirectional searches with the wall's row, a random row or a random column as the
    cut, and without, answer scipy's optimum (no path where there is none)."""
    dry, lm, cur, _ = _walled(seed, 30 + seed, 41)
    h, w = cur.shape[1:]
    g = directed_csr(cur)
    out_cm = cell_major_costs(cur, (h, w))
    rng = np.random.default_rng(seed)
    for _ in range(25):
        s = (int(rng.integers(0, h)), int(rng.integers(0, w)))
        t = (int(rng.integers(0, h)), int(rng.integers(0, w)))
        want = scipy_dijkstra(g, indices=s[0] * w + s[1])[t[0] * w + t[1]]
        for cut in (None, (0, h // 2), (0, int(rng.integers(0, h))),
                    (1, int(rng.integers(0, w)))):
            r = bidirectional_astar(out_cm, (h, w), s, t, landmarks=lm, cut=cut, **LB)
            if np.isfinite(want):
                assert r.status == "EXACT" and r.cost == pytest.approx(want, rel=1e-6), cut
            else:
                assert r.status != "EXACT", cut


def test_a_cut_that_is_wholly_blocked_proves_no_path():
    """A row with no passable cell left: a pair across it has no path, and the cut proves
    it without searching."""
    dry, lm, _, _ = _walled(0)
    h, w = dry.shape[1:]
    wall = np.zeros((h, w), dtype=bool)
    wall[h // 2] = True
    cur = _block(dry, wall)
    out_cm = cell_major_costs(cur, (h, w))
    r = bidirectional_astar(out_cm, (h, w), (2, 5), (h - 3, w - 6), landmarks=lm,
                            cut=(0, h // 2), **LB)
    assert r.status == "NO_PATH" and r.expansions == 0
    r0 = bidirectional_astar(out_cm, (h, w), (2, 5), (h - 3, w - 6), landmarks=lm, **LB)
    assert r0.status == "NO_PATH" and r0.expansions > 0


def test_the_wall_row_saves_cells_for_pairs_across_it():
    """Pairs across a long wall the tables do not know expand fewer cells with the wall's
    row as the cut, at the same optimum."""
    rng = np.random.default_rng(5)
    h, w = 90, 120
    dry = (rng.uniform(1.0, 1.3, (8, h, w)) * DIR_LEN[:, None, None]).astype(np.float32)
    lm = Landmarks.build(dry, (h, w), 8, progress=False, threads=1)
    wall = np.zeros((h, w), dtype=bool)
    wall[h // 2 - 2: h // 2 + 2, 10: w - 10] = True
    cur = _block(dry, wall)
    out_cm = cell_major_costs(cur, (h, w))
    cut = blockage_cut(np.flatnonzero(wall), (h, w))
    assert cut is not None and cut.axis == 0 and h // 2 - 2 <= cut.pos < h // 2 + 2
    with_cut = without = 0
    for c0 in (30, 60, 90):
        s, t = (5, c0), (h - 6, w - c0)
        a = bidirectional_astar(out_cm, (h, w), s, t, landmarks=lm, **LB)
        b = bidirectional_astar(out_cm, (h, w), s, t, landmarks=lm, cut=cut, **LB)
        assert b.cost == pytest.approx(a.cost, rel=1e-9)
        without += a.expansions
        with_cut += b.expansions
    assert with_cut < 0.8 * without


def test_blockage_cut_takes_the_most_blocked_line_or_none():
    shape = (50, 80)
    band = np.ravel_multi_index(np.nonzero(np.pad(np.ones((3, 60), bool), ((20, 27), (10, 10)))),
                                shape)
    assert blockage_cut(band, shape) == Cut(0, 20)  # the band of rows 20-22: its first
    column = np.arange(5, 45) * 80 + 33
    assert blockage_cut(column, shape) == Cut(1, 33)
    small = np.ravel_multi_index(np.nonzero(np.pad(np.ones((6, 6), bool), ((10, 34), (10, 64)))),
                                 shape)
    assert blockage_cut(small, shape) is None
    assert blockage_cut(np.zeros(0, dtype=np.int64), shape) is None


def test_a_bad_cut_is_refused_with_what_is_wrong():
    dry, lm, cur, _ = _walled(0)
    h, w = cur.shape[1:]
    out_cm = cell_major_costs(cur, (h, w))
    for cut, words in (((2, 3), "axis"), ((0, h), "off the"), ((1, -1), "off the"),
                       ("row", "cut must be")):
        with pytest.raises(InputError, match=words):
            bidirectional_astar(out_cm, (h, w), (0, 0), (h - 1, w - 1), landmarks=lm,
                                cut=cut, **LB)


def test_a_planner_cuts_through_a_wall_it_was_told_of_and_stays_exact(store_copy):  # noqa: F811
    """After a Block across most of a row of gardiner the planner's whole-grid searches cut
    through it; every answer equals the octile oracle's; the clear drops the cut."""
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Updater
    from planner import Planner, PlannerConfig

    model = MLPCostModel()
    p = Planner(store_copy, model, "jackal", landmarks=None,
                config=PlannerConfig(context_landmarks=0, refresh_landmarks=False))
    p.build_landmarks(8)
    h, w = p.grid.shape
    assert p.cut is None
    rng = np.random.default_rng(3)
    ok = np.argwhere(p.inputs.valid & np.isin(p.inputs.landcover, p.agent.allowed_codes))
    north = ok[ok[:, 0] < h // 2 - 20]
    south = ok[ok[:, 0] > h // 2 + 20]
    pairs = [(tuple(map(int, north[rng.integers(len(north))])),
              tuple(map(int, south[rng.integers(len(south))]))) for _ in range(6)]
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Block(area=_area(p.grid, h // 2 - 3, w // 8, h // 2 + 3,
                                          w - w // 8))))
        assert p.cut is not None and p.cut.axis == 0 and abs(p.cut.pos - h // 2) <= 4
        assert p.cut_for(p.landmarks) == p.cut
        p.costs.ensure_all()
        for s, g in pairs:
            a = p.query(s, g)
            b = p.query(s, g, method="astar", heuristic="octile")
            assert a.status == b.status
            if a.feasible:
                assert a.stats["search"] == "bidirectional"
                assert a.cost == pytest.approx(b.cost, rel=1e-9)
        p.apply(up.apply(Clear("block")))
        assert p.cut is None
    p.close()

