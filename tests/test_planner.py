"""The planner against an independent exact reference (scipy's Dijkstra on the same directed
costs), on the real gardiner map with the shipped cost model."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from hophy_store.errors import InputError, NotFoundError
from hophy_store.grid import DIRS


@pytest.fixture(scope="module")
def cost_model():
    from agents.costmodel import MLPCostModel

    return MLPCostModel()


@pytest.fixture(scope="module")
def planner(catalog_store, cost_model):
    from planner import Planner

    p = Planner(catalog_store, cost_model, "jackal")
    p.costs.ensure_all()
    return p


@pytest.fixture(scope="module")
def planner_alt(catalog_store, cost_model):
    from planner import Planner

    p = Planner(catalog_store, cost_model, "jackal")
    p.build_landmarks(8)
    return p


def _graph(costs: np.ndarray, shape: tuple[int, int]) -> csr_matrix:
    """The directed 8-connected graph of a (8, H*W) cost array, built independently."""
    h, w = shape
    rows, cols = np.divmod(np.arange(h * w), w)
    src, dst, wt = [], [], []
    for k, (dr, dc) in enumerate(DIRS):
        r2, c2 = rows + dr, cols + dc
        ok = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w) & np.isfinite(costs[k])
        src.append(np.flatnonzero(ok))
        dst.append((r2 * w + c2)[ok])
        wt.append(costs[k][ok].astype(np.float64))
    return csr_matrix((np.concatenate(wt), (np.concatenate(src), np.concatenate(dst))),
                      shape=(h * w, h * w))


@pytest.fixture(scope="module")
def reference(planner):
    return _graph(planner.costs.costs, planner.grid.shape)


def _pairs(planner, n: int, seed: int) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    rng = np.random.default_rng(seed)
    ok = np.argwhere(planner.inputs.valid & np.isin(planner.inputs.landcover,
                                                     planner.agent.allowed_codes))
    return [(tuple(map(int, ok[rng.integers(len(ok))])), tuple(map(int, ok[rng.integers(len(ok))])))
            for _ in range(n)]


def _check_path(planner, path) -> float:
    cells = path.cells
    assert (cells[0] >= 0).all() and planner.grid.contains(cells[:, 0], cells[:, 1]).all()
    if len(cells) == 1:
        return 0.0
    steps = np.diff(cells, axis=0)
    assert (np.abs(steps).max(axis=1) == 1).all(), "every step is an 8-neighbour move"
    lut = {tuple(d): k for k, d in enumerate(DIRS.tolist())}
    ks = np.array([lut[tuple(s)] for s in steps.tolist()])
    w = planner.grid.width
    c = planner.costs.costs[ks, cells[:-1, 0] * w + cells[:-1, 1]].astype(np.float64)
    assert np.isfinite(c).all(), "no infeasible move on the path"
    return float(c.sum())


def test_oracle_equals_scipy_dijkstra(planner, reference):
    w = planner.grid.width
    for s, g in _pairs(planner, 6, seed=1):
        ref = dijkstra(reference, indices=s[0] * w + s[1])[g[0] * w + g[1]]
        res = planner.query(s, g, method="astar")
        if not np.isfinite(ref):
            assert res.status == "NO_PATH"
            continue
        assert res.status == "EXACT"
        assert res.cost == pytest.approx(ref, rel=1e-6)
        assert _check_path(planner, res) == pytest.approx(res.cost, rel=1e-9)


def test_hophy_never_below_optimum_and_exact_on_seeded_pairs(planner, reference):
    w = planner.grid.width
    deltas = []
    for s, g in _pairs(planner, 12, seed=2):
        ref = dijkstra(reference, indices=s[0] * w + s[1])[g[0] * w + g[1]]
        res = planner.query(s, g)
        if not np.isfinite(ref):
            assert res.status == "NO_PATH"
            continue
        assert res.status == "EXACT", res.message
        assert res.cost >= ref * (1 - 1e-9)
        assert _check_path(planner, res) == pytest.approx(res.cost, rel=1e-9)
        deltas.append(100.0 * (res.cost - ref) / ref)
    assert deltas and np.median(deltas) == pytest.approx(0.0, abs=1e-6)
    assert max(deltas) <= 0.5


def test_landmarks_keep_answers_exact(planner, planner_alt):
    for s, g in _pairs(planner, 8, seed=3):
        a = planner.query(s, g, method="astar")
        b = planner_alt.query(s, g, method="astar")
        assert a.status == b.status
        if a.feasible:
            assert b.cost == pytest.approx(a.cost, rel=1e-6)
            assert b.expansions <= a.expansions


def test_path_figures_are_consistent(planner):
    s, g = _pairs(planner, 1, seed=4)[0]
    res = planner.query(s, g)
    assert res.feasible
    assert res.length_m >= planner.grid.cell_size_m * (max(abs(s[0] - g[0]), abs(s[1] - g[1])))
    assert res.time_s > 0 and res.energy > 0
    gj = res.to_geojson()
    assert gj["geometry"]["type"] == "LineString"
    assert len(gj["geometry"]["coordinates"]) == len(res.cells)
    lon, lat = gj["geometry"]["coordinates"][0]
    assert -111.0 < lon < -110.5 and 44.9 < lat < 45.1  # Gardiner, Montana
    d = res.to_dict()
    assert d["path_cells"][0] == list(s) and d["path_cells"][-1] == list(g)


def test_map_and_lonlat_endpoints_match_cells(planner):
    s, g = _pairs(planner, 1, seed=5)[0]
    by_cell = planner.query(s, g)
    xs, ys = planner.grid.cell_to_map(np.array([s[0], g[0]]), np.array([s[1], g[1]]))
    by_map = planner.query((xs[0], ys[0]), (xs[1], ys[1]), crs="map")
    assert by_map.cost == pytest.approx(by_cell.cost)
    ll = by_cell.lonlat
    by_ll = planner.query(tuple(ll[0]), tuple(ll[-1]), crs="lonlat")
    assert by_ll.cost == pytest.approx(by_cell.cost)


def test_endpoint_statuses(planner):
    h, w = planner.grid.shape
    ok = _pairs(planner, 1, seed=6)[0][0]
    assert planner.query((-1, 5), ok).status == "INVALID_START"
    assert planner.query(ok, (h, 0)).status == "INVALID_GOAL"
    assert "outside the map" in planner.query((-1, 5), ok).message
    water = np.argwhere(planner.inputs.landcover == 8)
    if len(water):
        r = planner.query(ok, tuple(water[0]))
        assert r.status == "INVALID_GOAL" and "cannot enter" in r.message
    same = planner.query(ok, ok)
    assert same.status == "EXACT" and same.cost == 0.0 and len(same.cells) == 1


def test_bad_input_raises(planner, catalog_store, cost_model):
    from planner import Planner

    with pytest.raises(InputError):
        planner.query("1,2,3", (0, 0))
    with pytest.raises(InputError):
        planner.query((0.5, 1), (0, 0))
    with pytest.raises(InputError):
        planner.query((0, 0), (1, 1), crs="utm")
    with pytest.raises(InputError):
        planner.query((0, 0), (1, 1), method="dijkstra")
    with pytest.raises(InputError):
        planner.query((500.0, 100.0), (1, 1), crs="lonlat")
    with pytest.raises(NotFoundError):
        Planner(catalog_store, cost_model, "no-such-robot")


def test_time_limit_returns_timeout(planner):
    from planner.pairs import stratified_pairs

    ok = planner.inputs.valid & np.isin(planner.inputs.landcover, planner.agent.allowed_codes)
    sr, sc, gr, gc = stratified_pairs(ok, 1, seed=3, strata=((0.7, 0.95),))[0].tolist()
    full = planner.query((sr, sc), (gr, gc), method="astar", heuristic="octile")
    assert full.feasible and full.expansions > 20_000  # more than one time-check chunk
    r = planner.query((sr, sc), (gr, gc), method="astar", heuristic="octile", time_limit_s=1e-6)
    assert r.status == "TIMEOUT" and not r.feasible and "time limit" in r.message
    again = planner.query((sr, sc), (gr, gc), method="astar", heuristic="octile")
    assert again.cost == full.cost


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 10_000), st.integers(0, 10_000))
def test_property_paths_valid_and_reversible(planner, a, b):
    ok = np.argwhere(planner.inputs.valid & np.isin(planner.inputs.landcover,
                                                     planner.agent.allowed_codes))
    s = tuple(map(int, ok[a % len(ok)]))
    g = tuple(map(int, ok[b % len(ok)]))
    fwd = planner.query(s, g)
    back = planner.query(g, s)
    assert fwd.status in ("EXACT", "NO_PATH")
    if fwd.feasible:
        assert _check_path(planner, fwd) == pytest.approx(fwd.cost, rel=1e-9)
        assert tuple(fwd.cells[0]) == s and tuple(fwd.cells[-1]) == g
    if back.feasible:
        assert tuple(back.cells[0]) == g and tuple(back.cells[-1]) == s


def test_narrow_corridors_are_widened_until_certified(catalog_store, cost_model, planner, reference):
    """With a 2-cell corridor the optimum often leaves it: the exit bound must catch that and
    the answer must still equal the exact optimum."""
    from planner import Planner, PlannerConfig

    narrow = Planner(catalog_store, cost_model, "jackal",
                     PlannerConfig(corridor_radius=2, radius_per_extent=0.0, max_widenings=3),
                     landmarks=None)
    w = planner.grid.width
    widened = 0
    for s, g in _pairs(planner, 10, seed=7):
        ref = dijkstra(reference, indices=s[0] * w + s[1])[g[0] * w + g[1]]
        res = narrow.query(s, g)
        if not np.isfinite(ref):
            assert res.status == "NO_PATH"
            continue
        assert res.cost == pytest.approx(ref, rel=1e-9)
        widened += res.stats["widenings"] > 0
    assert widened > 0, "a 2-cell corridor should need widening on real terrain"


def test_masked_search_exit_bound(planner):
    """exit_bound is a lower bound on paths leaving the mask: below the masked optimum when a
    cheaper path leaves it, at or above it when the mask holds the optimum."""
    from planner.search import astar

    s, g = _pairs(planner, 1, seed=8)[0]
    full = planner.query(s, g, method="astar")
    assert full.feasible
    shape = planner.grid.shape
    on_path = np.zeros(shape, dtype=bool)
    on_path[full.cells[:, 0], full.cells[:, 1]] = True
    res = astar(planner.costs.costs, shape, s, g, cell_size_m=planner.grid.cell_size_m,
                lower_bound=planner.lower_bound, mask=on_path)
    assert res.cost == pytest.approx(full.cost, rel=1e-9)
    box = np.zeros(shape, dtype=bool)
    r0, r1 = sorted((s[0], g[0]))
    c0, c1 = sorted((s[1], g[1]))
    box[r0:r1 + 1, c0:c1 + 1] = True
    boxed = astar(planner.costs.costs, shape, s, g, cell_size_m=planner.grid.cell_size_m,
                  lower_bound=planner.lower_bound, mask=box)
    if boxed.feasible and boxed.cost > full.cost * (1 + 1e-9):
        assert boxed.exit_bound <= full.cost * (1 + 1e-9)
    if boxed.feasible and boxed.exit_bound >= boxed.cost:
        assert boxed.cost == pytest.approx(full.cost, rel=1e-9)


def test_saved_landmarks_are_reused_only_for_the_same_cost_model(tmp_path, catalog_store, cost_model):
    import shutil

    from agents.costmodel import MLPCostModel
    from planner import Planner

    store = tmp_path / "g.duckdb"
    shutil.copy(catalog_store, store)
    first = Planner(store, cost_model, "jackal")
    assert first.landmarks is None
    first.build_landmarks(4, save=True)
    again = Planner(store, cost_model, "jackal")
    assert again.landmarks is not None and again.landmarks.n_landmarks == 4
    assert np.array_equal(again.landmarks.fwd_cells, first.landmarks.fwd_cells)
    # the largest finite entry (the bidirectional search's rounding margin) is saved with them
    assert again.landmarks.meta["finite_max"] == first.landmarks.meta["finite_max"]
    assert np.array_equal(again.landmarks.quant, first.landmarks.quant)
    assert again.landmarks.finite_max() >= max(
        float(t[np.isfinite(t)].max()) for t in (first.landmarks.fwd, first.landmarks.rev))

    class Retrained(MLPCostModel):
        def fingerprint(self, agent):
            return "another-model"

    other = Planner(store, Retrained(), "jackal")
    assert other.landmarks is None, "tables from other costs could overestimate: never reuse them"


def test_tables_laid_out_by_cell_rows_are_rewritten_by_block_once(tmp_path, catalog_store,
                                                                  cost_model, caplog):
    """Tables an older hophy wrote one row of all landmarks per cell (format 2) are rewritten
    in the block layout when first loaded: the same entries, answers equal to the tables
    built now; where the folder cannot be written they are not used, with a warning that
    names the fix; tables of format 1 are never read."""
    import json
    import logging
    import shutil

    from planner import Planner
    from planner import landmarks as LM
    from planner.search import cell_slots

    store = tmp_path / "g.duckdb"
    shutil.copy(catalog_store, store)
    built = Planner(store, cost_model, "jackal")
    built.build_landmarks(4, save=True)
    want = built.landmarks
    fwd_p, rev_p, _, meta_p = LM._paths(store, "jackal")
    blocks, slots = cell_slots(want.shape)

    def write_rows(fmt: int) -> None:
        for tab, path in ((want.fwd_cells, fwd_p), (want.rev_cells, rev_p)):
            np.save(path, np.ascontiguousarray(tab[blocks, :, slots]))  # (H*W, L)
        meta = json.loads(meta_p.read_text())
        meta_p.write_text(json.dumps({**meta, "format": fmt}))

    write_rows(LM.ROWS_FORMAT)
    with caplog.at_level(logging.INFO, logger="planner.landmarks"):
        again = Planner(store, cost_model, "jackal")
    assert "rewritten from format 2 to 3" in caplog.text
    assert json.loads(meta_p.read_text())["format"] == LM.FORMAT
    for a, b in ((again.landmarks.fwd_cells, want.fwd_cells),
                 (again.landmarks.rev_cells, want.rev_cells)):
        assert a.shape == b.shape and np.array_equal(a, b)
    cells = np.argwhere(built.inputs.valid)
    s, g = tuple(cells[0]), tuple(cells[-1])
    assert again.query(s, g).cost == built.query(s, g).cost == built.query(s, g, method="astar").cost

    write_rows(LM.ROWS_FORMAT)  # a rewrite cut short (or run by another process at once):
    np.save(fwd_p, want.fwd_cells)  # one file already by block, the metadata still format 2
    half = Planner(store, cost_model, "jackal")
    assert half.landmarks is not None
    assert np.array_equal(half.landmarks.fwd_cells, want.fwd_cells)
    assert np.array_equal(half.landmarks.rev_cells, want.rev_cells)

    write_rows(LM.ROWS_FORMAT)  # the rewrite cannot write its file: the tables are not used
    caplog.clear()
    blocker = fwd_p.with_name(fwd_p.name + f".tmp-{os.getpid()}")
    blocker.mkdir()  # where the rewrite writes (a folder: refused even to root)
    with caplog.at_level(logging.WARNING, logger="planner.landmarks"):
        stuck = Planner(store, cost_model, "jackal")
    assert stuck.landmarks is None and "run `hophy prepare`" in caplog.text
    assert json.loads(meta_p.read_text())["format"] == LM.ROWS_FORMAT  # nothing half-done
    blocker.rmdir()
    write_rows(1)
    assert Planner(store, cost_model, "jackal").landmarks is None


@pytest.mark.slow
@pytest.mark.parametrize("map_name", ["zion", "rainier"])
def test_hophy_exact_on_stratified_pairs_of_shipped_maps(tmp_path, map_name, cost_model):
    """Seeded distance-stratified pairs on more shipped maps: success wherever scipy finds a
    path, median and max delta-cost 0 against scipy's Dijkstra on the same directed costs."""
    from agents.vehicles import load_catalog
    from hophy_store.pipeline import build
    from planner import Planner
    from planner.pairs import stratified_pairs

    store = tmp_path / f"{map_name}.duckdb"
    build(store, map_name=map_name, agents=list(load_catalog().values()))
    p = Planner(store, cost_model, "jackal")
    p.build_landmarks(8)
    graph = _graph(p.costs.costs, p.grid.shape)
    ok = p.inputs.valid & np.isin(p.inputs.landcover, p.agent.allowed_codes)
    pairs = stratified_pairs(ok, 12, seed=0)
    w = p.grid.width
    sources = np.unique(pairs[:, 0] * w + pairs[:, 1])
    dist = dijkstra(graph, indices=sources)
    row = {s: i for i, s in enumerate(sources.tolist())}
    deltas = []
    for sr, sc, gr, gc in pairs.tolist():
        ref = dist[row[sr * w + sc], gr * w + gc]
        res = p.query((sr, sc), (gr, gc))
        if not np.isfinite(ref):
            assert res.status == "NO_PATH"
            continue
        assert res.status == "EXACT"
        deltas.append(100.0 * (res.cost - ref) / ref)
    assert len(deltas) >= 8
    assert np.median(deltas) == pytest.approx(0.0, abs=1e-6)
    assert max(deltas) <= 1e-6


def _far_pair(planner, seed: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """A start-goal pair at least half the map apart (seeded)."""
    h, w = planner.grid.shape
    for s, g in _pairs(planner, 400, seed):
        if max(abs(s[0] - g[0]), abs(s[1] - g[1])) > max(h, w) // 2:
            return s, g
    raise AssertionError("no distant pair found")


def test_corridor_covering_most_of_the_grid_searches_the_grid(catalog_store, cost_model, planner,
                                                              reference):
    """A corridor whose bbox would hold most of the grid only adds mask work: the planner
    searches the whole grid instead (exact by itself); forced corridors give the same costs."""
    from planner import Planner, PlannerConfig

    knobs = dict(corridor_radius=16, radius_per_extent=0.3, max_widenings=2)
    auto = Planner(catalog_store, cost_model, "jackal", PlannerConfig(**knobs), landmarks=None)
    always = Planner(catalog_store, cost_model, "jackal",
                     PlannerConfig(**knobs, grid_search_fraction=2.0), landmarks=None)
    w = planner.grid.width
    far = _far_pair(planner, seed=9)
    assert auto.query(*far).stats["strategy"] != "grid"  # cold: score only a corridor's tiles
    auto.costs.ensure_all()
    seen = set()
    for s, g in _pairs(planner, 16, seed=8):
        a, b = auto.query(s, g), always.query(s, g)
        assert a.status == b.status
        if not a.feasible:
            continue
        ref = dijkstra(reference, indices=s[0] * w + s[1])[g[0] * w + g[1]]
        assert a.cost == pytest.approx(ref, rel=1e-9) and b.cost == pytest.approx(ref, rel=1e-9)
        assert b.stats["strategy"] != "grid"
        seen.add(a.stats["strategy"])
        bbox = auto._endpoint_bbox(s, g)
        covers = (bbox[2] - bbox[0]) * (bbox[3] - bbox[1]) >= 0.5 * planner.grid.n_cells
        if covers:
            assert a.stats["strategy"] == "grid" and a.stats["corridor_cells"] == planner.grid.n_cells
    assert "grid" in seen and "corridor" in seen
    with pytest.raises(InputError, match="grid_search_fraction"):
        PlannerConfig(grid_search_fraction=0.0)


def test_with_landmarks_warm_planners_search_the_grid(catalog_store, cost_model, planner_alt,
                                                      reference):
    """With landmark tables and every tile scored, HOPHY searches the whole grid (ALT focuses
    it as tightly as a certified corridor); forcing corridors gives the same exact costs."""
    from planner import Planner, PlannerConfig

    forced = Planner(catalog_store, cost_model, "jackal",
                     PlannerConfig(corridor_radius=16, radius_per_extent=0.3,
                                   grid_search_fraction_alt=2.0), landmarks=planner_alt.landmarks)
    planner_alt.costs.ensure_all()
    forced.costs.ensure_all()
    w = planner_alt.grid.width
    for s, g in _pairs(planner_alt, 8, seed=12):
        a, b = planner_alt.query(s, g), forced.query(s, g)
        assert a.status == b.status
        if not a.feasible:
            continue
        ref = dijkstra(reference, indices=s[0] * w + s[1])[g[0] * w + g[1]]
        assert a.cost == pytest.approx(ref, rel=1e-9) and b.cost == pytest.approx(ref, rel=1e-9)
        assert a.stats["strategy"] == "grid" and b.stats["strategy"] != "grid"
    with pytest.raises(InputError, match="grid_search_fraction_alt"):
        PlannerConfig(grid_search_fraction_alt=-1.0)
