"""A planner that applies change sets answers exactly like a planner built fresh from the
store at the same seq (real DuckDB file, real update operators)."""

from __future__ import annotations

import os
import statistics
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst
from shapely.geometry import box

from hophy_store.errors import InputError


@pytest.fixture()
def store_copy(tmp_path, gardiner_terrain, gardiner_hierarchy):
    from agents.vehicles import load_catalog
    from hophy_store.store import create_store

    path = tmp_path / "g.duckdb"
    create_store(path, gardiner_terrain, gardiner_hierarchy, list(load_catalog().values()),
                 map_name="gardiner")
    return path


def _area(grid, r0, c0, r1, c1):
    x0, y0 = grid.cell_to_map(np.array([r1]), np.array([c0]))
    x1, y1 = grid.cell_to_map(np.array([r0]), np.array([c1]))
    return box(float(x0[0]), float(y0[0]), float(x1[0]), float(y1[0]))


def _pairs(planner, n, seed):
    rng = np.random.default_rng(seed)
    ok = np.argwhere(planner.inputs.valid & np.isin(planner.inputs.landcover,
                                                     planner.agent.allowed_codes))
    return [(tuple(map(int, ok[rng.integers(len(ok))])), tuple(map(int, ok[rng.integers(len(ok))])))
            for _ in range(n)]


def test_following_planner_equals_fresh_planner(store_copy):
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Rain, Relabel, Updater
    from planner import Planner

    model = MLPCostModel()
    follower = Planner(store_copy, model, "jackal", landmarks=None)
    grid = follower.grid
    h, w = grid.shape
    pairs = _pairs(follower, 6, seed=11)
    for s, g in pairs:  # warm every cache the updates must then invalidate
        follower.query(s, g)
    quarter = _area(grid, 0, 0, h // 2, w // 2)
    ops = [Rain("light", area=quarter),
           Block(area=_area(grid, h // 3, w // 3, h // 3 + 25, w // 3 + 25)),
           Rain("medium"),
           Clear("rain", area=_area(grid, 0, 0, h // 2, w)),
           Rain("light", area=quarter),  # contexts seen before: cached rates
           Relabel("barren", area=_area(grid, h // 2, w // 2, h // 2 + 30, w // 2 + 30)),
           Clear("all")]
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        for op in ops:
            cs = up.apply(op)
            info = follower.apply(cs)
            assert info["seq"] == cs.seq == follower.seq
            st.con.execute("CHECKPOINT")
            fresh = Planner(st, model, "jackal", landmarks=None)
            _assert_same_abstract(follower, fresh, op)
            follower.costs.ensure_all()
            fresh.costs.ensure_all()
            assert np.array_equal(follower.costs.costs, fresh.costs.costs), op
            assert np.array_equal(follower.inputs.friction, fresh.inputs.friction), op
            assert np.array_equal(follower.inputs.blocked, fresh.inputs.blocked), op
            for s, g in pairs:
                a, b = follower.query(s, g), fresh.query(s, g)
                assert a.status == b.status, op
                if a.feasible:
                    assert a.cost == pytest.approx(b.cost, rel=1e-9), op


def _assert_same_abstract(a, b, what) -> None:
    """Rates, weights, filter and components of two planners' abstract graphs are equal."""
    x, y = a.abstract, b.abstract
    x.ensure_current()
    y.ensure_current()
    assert np.array_equal(x.rate, y.rate), what
    assert np.array_equal(x.node_csr[2], y.node_csr[2]), what
    assert np.array_equal(x.coarse_csr[2], y.coarse_csr[2]), what
    assert np.array_equal(x.soft_weights, y.soft_weights), what
    assert np.array_equal(x.allowed, y.allowed), what
    assert np.array_equal(x.component, y.component), what


def test_a_repeated_context_is_a_cache_lookup(store_copy):
    """Rates are estimated once per (node, friction context): rain that was seen before, or
    dry again, costs no cost-model evaluation, and the weights still equal a fresh planner's."""
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Clear, Rain, Updater
    from planner import Planner

    model = MLPCostModel()
    p = Planner(store_copy, model, "jackal", landmarks=None)
    rates = p.abstract.rates
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        info = p.apply(up.apply(Rain("light")))
        assert info["nodes_reweighted"] > 0.9 * p.snapshot.hierarchy.n_nodes
        assert p.abstract.pending > 0, "a context never seen waits for the next query"
        p.abstract.ensure_current()
        assert p.abstract.pending == 0
        p.apply(up.apply(Clear("rain")))
        assert p.abstract.pending == 0, "the dry context was estimated at construction"
        misses = rates.misses
        p.apply(up.apply(Rain("light")))
        assert p.abstract.pending == 0 and rates.misses == misses
        st.con.execute("CHECKPOINT")
        _assert_same_abstract(p, Planner(st, model, "jackal", landmarks=None), "cached")


def test_patch_costs_equal_costs_on_the_map(store_copy):
    """Costs scored on gathered 3 x 3 patches equal those scored on the map, at the border,
    next to invalid and blocked cells, under uneven friction."""
    from dataclasses import replace

    from agents.costmodel import MLPCostModel
    from planner import Planner
    from planner.noderates import patch_inputs

    model = MLPCostModel()
    p = Planner(store_copy, model, "jackal", landmarks=None)
    rng = np.random.default_rng(3)
    h, w = p.grid.shape
    inp = replace(p.inputs, friction=rng.uniform(0.3, 1.0, (h, w)).astype(np.float32),
                  blocked=rng.random((h, w)) < 0.1)
    border = np.concatenate([np.arange(w), (h - 1) * w + np.arange(w), np.arange(h) * w,
                             np.arange(h) * w + w - 1])
    cells = np.concatenate([rng.choice(h * w, 3000, replace=False), border])
    patch, centre = patch_inputs(inp, cells)
    expect = model.cell_costs(inp, p.agent, cells)
    got = model.cell_costs(patch, p.agent, centre)
    assert np.isfinite(expect).any() and np.isinf(expect).any()
    assert np.array_equal(got, expect)


def test_tile_invalidation_matches_a_dilated_mask(store_copy):
    """Dropping tiles by node and by cell drops exactly the tiles a one-cell dilation of the
    changed cells reaches (scipy reference)."""
    from scipy.ndimage import binary_dilation

    from agents.costmodel import MLPCostModel
    from planner import Planner
    from planner.costcache import TiledCosts

    p = Planner(store_copy, MLPCostModel(), "jackal", landmarks=None)
    node2d = p.snapshot.hierarchy.node_of_cell
    n_nodes = p.snapshot.hierarchy.n_nodes
    tc = TiledCosts(p.inputs, p.model, p.agent, tile=16)
    rng = np.random.default_rng(8)
    for k_nodes, k_cells in ((0, 5), (3, 0), (40, 200), (n_nodes, 0)):
        nodes = rng.choice(n_nodes, k_nodes, replace=False)
        cells = rng.choice(p.grid.n_cells, k_cells, replace=False)
        tc.ready[:] = True
        dropped = tc.invalidate_nodes(node2d, nodes) + tc.invalidate_cells(cells)
        changed = np.isin(node2d, nodes)
        changed.reshape(-1)[cells] = True
        expect = tc.tiles_of(binary_dilation(changed, structure=np.ones((3, 3), bool)))
        assert np.array_equal(~tc.ready, expect)
        assert dropped == int(expect.sum())


def test_rates_touched_by_cells_match_a_scan_of_every_sample(store_copy):
    """The nodes whose sampled moves read a changed cell, by both lookups (a few cells: binary
    search; many: the box prefilter and a mark), against a scan of every sample
    neighbourhood."""
    from agents.costmodel import MLPCostModel
    from planner import Planner

    p = Planner(store_copy, MLPCostModel(), "jackal", landmarks=None)
    rates = p.abstract.rates
    nb = rates._all_neighbourhoods
    rng = np.random.default_rng(3)
    h, w = p.grid.shape
    for k in (1, 7, 300, 5000, 40000):
        if k < 1000:
            cells = np.sort(rng.choice(h * w, k, replace=False))
        else:  # a block of rows, as a blockage gives
            r0 = int(rng.integers(0, h - k // w - 1))
            cells = np.arange(r0 * w, r0 * w + k)
        mark = np.zeros(h * w + 1, dtype=bool)
        mark[cells] = True
        want = np.flatnonzero(mark[nb].any(axis=1))
        assert np.array_equal(rates._owners_sparse(cells), want), k
        assert np.array_equal(rates._owners_dense(cells), want), k
        assert np.array_equal(rates.affected_by_cells(cells), want), k


@settings(max_examples=60, deadline=None)
@given(hst.lists(hst.lists(hst.one_of(hst.floats(-1e6, 1e6), hst.just(float("inf")),
                                   hst.just(float("nan"))), min_size=1, max_size=9),
                min_size=1, max_size=6))
def test_median_finite_is_the_median_of_finite_values(rows):
    from planner.noderates import median_finite

    k = max(len(r) for r in rows)
    values = np.array([r + [float("nan")] * (k - len(r)) for r in rows])
    got = median_finite(values)
    for row, g in zip(values, got):
        fin = row[np.isfinite(row)]
        if fin.size == 0:
            assert np.isnan(g)
        else:
            assert g == statistics.median(fin.tolist())


def test_blocked_cells_are_avoided(store_copy):
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Updater
    from planner import Planner

    p = Planner(store_copy, MLPCostModel(), "jackal")
    s, g = _pairs(p, 1, seed=5)[0]
    before = p.query(s, g)
    assert before.feasible
    mid = before.cells[len(before.cells) // 2]
    r0, c0 = max(int(mid[0]) - 3, 0), max(int(mid[1]) - 3, 0)
    with open_store(store_copy, write=True) as st:
        cs = Updater(st).apply(Block(area=_area(p.grid, r0, c0, r0 + 6, c0 + 6)))
    p.apply(cs)
    after = p.query(s, g)
    assert after.feasible
    blocked = p.inputs.blocked
    assert not blocked[after.cells[:, 0], after.cells[:, 1]].any()
    assert after.cost >= before.cost


def test_out_of_order_change_set_refused(store_copy):
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Rain, Updater
    from planner import Planner

    p = Planner(store_copy, MLPCostModel(), "jackal", landmarks=None)
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        up.apply(Rain("light"))
        second = up.apply(Rain("medium"))
    with pytest.raises(InputError, match="does not follow"):
        p.apply(second)


def test_landmarks_built_in_rain_stay_admissible_after_clear(store_copy):
    """Tables are always computed on the as-built costs, so clearing rain (which lowers costs
    again) cannot make them overestimate."""
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Clear, Rain, Updater
    from planner import Planner

    model = MLPCostModel()
    p = Planner(store_copy, model, "jackal", landmarks=None)
    pairs = _pairs(p, 5, seed=21)
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Rain("medium")))
        p.build_landmarks(4)
        p.apply(up.apply(Clear("rain")))
    plain = Planner(store_copy, model, "jackal", landmarks=None)
    for s, g in pairs:
        a = p.query(s, g, method="astar")
        b = plain.query(s, g, method="astar")
        assert a.status == b.status
        if a.feasible:
            assert a.cost == pytest.approx(b.cost, rel=1e-9)


def test_refreshed_landmarks_after_rain_and_revert_after_clear(store_copy):
    """Tables rebuilt on rainy costs tighten the bounds; clearing the rain (costs fall again)
    must put the as-built tables back.  Answers stay exact throughout."""
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Clear, Rain, Updater
    from planner import Planner

    model = MLPCostModel()
    p = Planner(store_copy, model, "jackal", landmarks=None)
    base = p.build_landmarks(4)
    pairs = _pairs(p, 6, seed=31)

    def check(st):
        plain = Planner(st, model, "jackal", landmarks=None)
        for s, g in pairs:
            a, b = p.query(s, g, method="astar"), plain.query(s, g, method="astar")
            assert a.status == b.status
            if a.feasible:
                assert a.cost == pytest.approx(b.cost, rel=1e-9)

    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Rain("medium")))
        stale = sum(p.query(s, g, method="astar").expansions for s, g in pairs)
        assert p.refresh_landmarks(wait=True)
        assert p.landmarks is not base
        fresh = sum(p.query(s, g, method="astar").expansions for s, g in pairs)
        assert fresh <= stale
        check(st)
        p.apply(up.apply(Clear("rain")))
        assert p.landmarks is base, "costs fell: the rainy tables could overestimate"
        check(st)
        rainy = p._context_tables[next(reversed(p._context_tables))]
        p.apply(up.apply(Rain("medium")))  # the same context again: its tables come back
        assert p.landmarks is rainy
        check(st)
        p.apply(up.apply(Rain("light")))  # light after medium: friction rises, costs fall
        assert p.landmarks is base, "costs fell: back to the as-built tables"
        check(st)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is Linux's")
def test_the_background_refresh_runs_at_the_lowest_priority(store_copy, monkeypatch):
    """The rebuild takes idle time: its thread and its Dijkstras' threads run at nice 19
    while the caller's stays."""
    import threading

    import planner.planner as planner_module
    import planner.search as search_module
    from agents.costmodel import MLPCostModel
    from planner import Planner

    seen = {}
    workers = set()
    real_build = planner_module.Landmarks.build
    real_store = search_module.K.store_column

    def build(*args, **kwargs):  # the real build, with the priority it ran at recorded
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        seen["thread"] = threading.current_thread().name
        return real_build(*args, **kwargs)

    def store_column(*args):  # the real kernel, with its worker thread's priority recorded
        workers.add(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        return real_store(*args)

    p = Planner(store_copy, MLPCostModel(), "jackal", landmarks=None)
    p.build_landmarks(2)
    monkeypatch.setattr(planner_module.Landmarks, "build", build)
    monkeypatch.setattr(search_module.K, "store_column", store_column)
    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert p.refresh_landmarks(wait=True)
    assert seen == {"nice": 19, "thread": "landmark-refresh"}
    assert workers == {19}, "every Dijkstra of the rebuild ran at the lowest priority"
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before
    assert p.landmark_level == "context" and p.landmarks.n_landmarks == 2


def test_a_change_waits_for_the_refresh_to_copy_the_costs(store_copy, monkeypatch):
    """A change applied while a refresh runs lands after the refresh copied the costs: the
    rebuilt tables are those of the costs before the change, entry for entry (the refresh
    thread is held back before its copy, so the change comes first unless it waits)."""
    import time

    import planner.planner as planner_module
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Rain, Updater
    from planner import Planner
    from planner.search import Landmarks

    monkeypatch.setattr(planner_module, "yield_to_queries", lambda: time.sleep(0.3))
    p = Planner(store_copy, MLPCostModel(), "jackal", landmarks=None)
    p.build_landmarks(3)
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Rain("medium")))
        block = up.apply(Block(_area(p.grid, 100, 100, 140, 300)))
        p.costs.ensure_all()
        before = p.costs.costs.copy()
        assert p.refresh_landmarks()  # in the background, its copy 0.3 s away
        p.apply(block)  # at once
        p.costs.ensure_all()  # the blocked tiles' new costs written
        p._refresh_thread.join()
    want = Landmarks.build(before, p.grid.shape, cells=p._base_landmarks.cells, threads=1,
                           progress=False)
    got = next(reversed(p._context_tables.values()))
    assert np.array_equal(got.fwd_cells, want.fwd_cells)
    assert np.array_equal(got.rev_cells, want.rev_cells)
    assert not np.array_equal(p.costs.costs, before), "the blockage changed the costs"


def test_cost_tiles_of_a_context_seen_before_are_reused(store_copy):
    """Rain, clear, rain again: the second rain and the clear bring their tiles back instead
    of scoring them, and every state's costs equal a fresh scoring of the same inputs."""
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Rain, Updater
    from planner import Planner
    from planner.costcache import TiledCosts

    model = MLPCostModel()
    p = Planner(store_copy, model, "jackal", landmarks=None)
    grid = p.grid
    h, w = grid.shape
    p.costs.ensure_all()
    n_tiles = p.costs.ready.size
    ops = [Rain("light"), Clear("rain"), Rain("light"), Rain("medium"), Clear("rain"),
           Block(area=_area(grid, h // 3, w // 3, h // 3 + 20, w // 3 + 20)), Clear("block")]
    reused = []
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        for op in ops:
            before = p.costs.tiles_reused  # apply may bring tiles back already (local changes)
            p.apply(up.apply(op))
            p.costs.ensure_all()
            reused.append(p.costs.tiles_reused - before)
            fresh = TiledCosts(p.inputs, model, p.agent)
            fresh.ensure_all()
            assert np.array_equal(p.costs.costs, fresh.costs), op
    # light rain and dry were both seen before from the third op on: all tiles come back
    assert reused[0] == 0 and reused[1] == n_tiles and reused[2] == n_tiles, reused
    assert reused[3] == 0  # medium rain is new
    assert reused[4] == n_tiles and reused[6] > 0, reused
    # without a budget only undone-before-use tiles are reused
    q = Planner(store_copy, model, "jackal", landmarks=None)
    q.costs.stash_bytes = 0
    q.costs.ensure_all()
    q.costs.invalidate_cells(np.array([h // 2 * w + w // 2]))
    q.costs.ensure_all()
    assert q.costs.tiles_reused >= 1  # same inputs: its own values were still right


def test_a_blockage_seen_before_restores_its_tiles_at_apply(store_copy):
    """Blocking an area again (a context seen before) brings the dropped cost tiles back
    inside ``apply``: every tile is ready, so the next query searches the whole grid
    bidirectionally, with the same cost as a planner built fresh at that seq; with
    ``restore_tiles=0`` the tiles wait for the queries."""
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Updater
    from planner import Planner, PlannerConfig
    from planner.planner import _usable_cores

    model = MLPCostModel()
    h, w = (400, 400)
    for restore in (64, 0):
        p = Planner(store_copy, model, "jackal", landmarks=None,
                    config=PlannerConfig(restore_tiles=restore))
        p.build_landmarks(4)
        h, w = p.grid.shape
        block = Block(area=_area(p.grid, h // 3, w // 3, h // 3 + 30, w // 3 + 30))
        p.costs.ensure_all()
        with open_store(store_copy, write=True) as st:
            up = Updater(st)
            p.apply(up.apply(block))
            assert not p.costs.ready.all()  # a new context: its tiles are scored on demand
            p.costs.ensure_all()
            p.apply(up.apply(Clear("block")))
            p.costs.ensure_all()
            before = p.costs.tiles_reused
            p.apply(up.apply(block))
            assert p.costs.ready.all() == (restore > 0)
            assert (p.costs.tiles_reused > before) == (restore > 0)
            if restore:  # deferred, as agent processes do: apply first, restore after
                p.apply(up.apply(Clear("block")), restore_tiles=False)
                assert not p.costs.ready.all()
                assert p.restore_tiles() > 0 and p.costs.ready.all()
                p.apply(up.apply(block))
        s, g = (h // 3 - 5, w // 3 - 5), (h // 3 + 35, w // 3 + 35)
        q = p.query(s, g)
        fresh = Planner(store_copy, model, "jackal", landmarks=None)
        ref = fresh.query(s, g, method="astar")
        assert q.status == "EXACT" and abs(q.cost - ref.cost) <= 1e-9 * ref.cost
        if restore and _usable_cores() >= 2:
            assert q.stats["search"] == "bidirectional"
        p.close()
        with open_store(store_copy, write=True) as st:
            Updater(st).apply(Clear("block"))


def test_bidirectional_queries_stay_exact_as_the_planner_follows_updates(store_copy):
    """Whole-grid queries go bidirectional once every tile is scored, and after each update
    (rain over an area, a blockage, whole-map rain, each cleared) their answers equal the
    octile oracle's: the backward side reads the live costs' rows, nothing refreshed."""
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Rain, Updater
    from planner import Planner

    model = MLPCostModel()
    p = Planner(store_copy, model, "jackal", landmarks=None)
    p.build_landmarks(6)
    grid = p.grid
    h, w = grid.shape
    pairs = _pairs(p, 8, seed=41)
    ops = [Rain("light", area=_area(grid, 0, 0, h // 2, w // 2)),
           Block(area=_area(grid, h // 3, w // 3, h // 3 + 25, w // 3 + 25)),
           Rain("medium"), Clear("rain"), Clear("all")]
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        for op in [None, *ops]:
            if op is not None:
                p.apply(up.apply(op))
            p.costs.ensure_all()
            for s, g in pairs:
                a = p.query(s, g)
                b = p.query(s, g, method="astar", heuristic="octile")
                assert a.status == b.status, op
                if a.feasible:
                    assert a.stats["search"] == "bidirectional"
                    assert a.cost == pytest.approx(b.cost, rel=1e-9), op
    p.close()


def test_one_usable_core_or_the_switch_off_means_forward_search(store_copy, monkeypatch):
    from agents.costmodel import MLPCostModel
    from planner import Planner, PlannerConfig
    import planner.planner as planner_module

    model = MLPCostModel()
    on = Planner(store_copy, model, "jackal", landmarks=None)
    on.build_landmarks(4)
    off = Planner(store_copy, model, "jackal", PlannerConfig(bidirectional=False), landmarks=None)
    off.landmarks = on.landmarks
    for p in (on, off):
        p.costs.ensure_all()
    s, g = _pairs(on, 1, seed=51)[0]
    a, b = on.query(s, g), off.query(s, g)
    assert a.stats["search"] == "bidirectional" and b.stats["search"] == "forward"
    assert a.cost == pytest.approx(b.cost, rel=1e-12)
    monkeypatch.setattr(planner_module, "_usable_cores", lambda: 1)
    c = on.query(s, g)
    assert c.stats["search"] == "forward" and c.cost == pytest.approx(a.cost, rel=1e-12)
    on.close()
