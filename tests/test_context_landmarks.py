"""Context landmarks: a few landmarks on a context's own costs, computed in the background
after a change that raises costs and searched with beside the as-built tables.  Checked
against scipy's Dijkstra on the planner's exported costs and against the context's rules
(they go when costs fall, come back with their context, and never outlive a relabel)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra as scipy_dijkstra

from hophy_store.errors import InputError
from test_planner_updates import _area, _pairs, store_copy  # noqa: F401  (a fixture)
from test_search import directed_csr


def _planner(store, **config):
    from agents.costmodel import MLPCostModel
    from planner import Planner, PlannerConfig

    config.setdefault("refresh_landmarks", False)  # context tables: their own tests
    p = Planner(store, MLPCostModel(), "jackal", landmarks=None,
                config=PlannerConfig(**config))
    p.build_landmarks(4)
    return p


def _settle(p, pair=None) -> None:
    """Every tile ready (as a cost bank has them), a query (a whole-grid search, which starts
    the context landmarks after a change), then wait for them."""
    s, g = pair or _pairs(p, 1, seed=2)[0]
    p.costs.ensure_all()
    assert p.query(s, g).stats.get("search") == "bidirectional"
    worker = p._refresh_thread
    if worker is not None:
        worker.join()


def _live_costs(p) -> np.ndarray:
    p.costs.ensure_all()
    h, w = p.grid.shape
    return np.ascontiguousarray(p.costs.costs).reshape(8, h, w)


def _block_and_start(p, up):
    """Apply the wall and run a whole-grid query, which starts the context work: returns the
    pair asked, the background thread and its child (both checked running)."""
    from hophy_store.updates import Block

    pair = _pairs(p, 1, seed=2)[0]
    p.apply(up.apply(Block(_wall(p.grid))))
    p.costs.ensure_all()
    p.query(*pair)
    worker = p._refresh_thread
    deadline = time.monotonic() + 120  # the query may end before the thread forks its child
    while p._context_child is None and worker.is_alive() and time.monotonic() < deadline:
        time.sleep(0.01)
    child = p._context_child
    assert worker.is_alive() and child is not None
    return pair, worker, child


def _answers_equal_scipy(p, n: int, seed: int) -> None:
    """``n`` seeded queries equal scipy's shortest paths on the planner's live costs."""
    graph = directed_csr(_live_costs(p))
    h, w = p.grid.shape
    pairs = _pairs(p, n, seed=seed)
    dist = scipy_dijkstra(graph, indices=[s[0] * w + s[1] for s, _ in pairs])
    for i, (s, g) in enumerate(pairs):
        want = dist[i, g[0] * w + g[1]]
        got = p.query(s, g)
        assert got.cost == pytest.approx(want, rel=1e-6) if np.isfinite(want) \
            else not got.feasible


def _wall(grid):
    h, w = grid.shape
    return _area(grid, h // 2 - 2, w // 5, h // 2 + 2, 4 * w // 5)


def _tables_bound(lm, costs) -> None:
    """Each entry's range holds scipy's distance on ``costs``, both ways."""
    graph = directed_csr(costs)
    for reverse in (False, True):
        ref = scipy_dijkstra(graph.T if reverse else graph, indices=lm.cells)
        lo, hi = lm.distance_range(reverse=reverse)
        fin = np.isfinite(ref)
        assert np.array_equal(fin, np.isfinite(lo)), "reachability as on the costs"
        assert (lo[fin] <= ref[fin] * (1 + 1e-6)).all()
        assert (ref[fin] <= hi[fin] * (1 + 1e-6)).all()


def test_after_a_blockage_they_bound_the_new_costs_and_answers_stay_exact(store_copy):
    """The set is computed once the next whole-grid search has the blocked costs; its
    distances are those of a Dijkstra on them (each entry's range holds scipy's distance),
    and every query equals scipy's shortest path on those costs."""
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Updater

    p = _planner(store_copy, context_landmarks=3)
    assert p.context_set is None
    p.costs.ensure_all()
    with open_store(store_copy, write=True) as st:
        p.apply(Updater(st).apply(Block(_wall(p.grid))))
    assert p._refresh_thread is None and not p.costs.ready.all(), \
        "applying the change scores nothing and starts nothing: the next search does"
    _settle(p)
    ctx = p.context_set
    assert ctx is not None and ctx.n_landmarks == 3
    _tables_bound(ctx, _live_costs(p))
    _answers_equal_scipy(p, 12, seed=5)


def test_costs_that_fall_drop_them_and_their_context_brings_them_back(store_copy):
    """Clearing the blockage drops the set (it could overestimate on lower costs); the same
    blockage again reinstalls the kept set without computing it again; a relabel forgets
    every kept set."""
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Rain, Relabel, Updater

    p = _planner(store_copy, context_landmarks=2)
    wall = _wall(p.grid)
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Block(wall)))
        _settle(p)
        first = p.context_set
        assert first is not None
        p.apply(up.apply(Clear("block")))
        assert p.context_set is None, "costs fell: the blocked context's bounds could overestimate"
        assert p._refresh_thread is None or not p._refresh_thread.is_alive()
        worker = p._refresh_thread
        p.apply(up.apply(Block(wall)))
        assert p.context_set is first, "the same context again: its set comes back"
        _settle(p)
        assert p._refresh_thread is worker, "nothing computed again"
        p.apply(up.apply(Rain("medium")))  # costs rise further: the set still bounds them
        assert p.context_set is first
        _settle(p)
        assert p.context_set is not first and p.context_set is not None
        h, w = p.grid.shape
        p.apply(up.apply(Relabel("barren", area=_area(p.grid, 0, 0, 10, 10))))
        assert p.context_set is None and not p._context_sets


def test_none_when_configured_off_or_the_tables_are_exact(store_copy):
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Updater

    p = _planner(store_copy, context_landmarks=0)  # configured off
    with open_store(store_copy, write=True) as st:
        p.apply(Updater(st).apply(Block(_wall(p.grid))))
    _settle(p)
    assert p._refresh_thread is None and p.context_set is None
    with pytest.raises(InputError, match="at least one context landmark"):
        p.add_context_landmarks(0)
    with pytest.raises(InputError, match="context_landmarks"):
        _planner(store_copy, context_landmarks=-1)


def test_by_default_eight_where_they_fit_the_memory_budget(store_copy):
    """None (the default): 8 where 8 take at most the budget at 4 bytes per cell per
    landmark (zion-fine's 8.6 M cells), none where they do not (zion-xl's 34 M); an explicit
    count is kept."""
    from planner.planner import (CONTEXT_SET_BUDGET_BYTES, DEFAULT_CONTEXT_LANDMARKS,
                                 PlannerConfig, default_context_landmarks)

    assert PlannerConfig().context_landmarks is None
    assert default_context_landmarks(3296 * 2604) == DEFAULT_CONTEXT_LANDMARKS  # zion-fine
    assert default_context_landmarks(6594 * 5206) == 0  # zion-xl
    for n in (10**6, 9 * 10**6, 2 * 10**7, 4 * 10**7):
        fits = 4 * n * DEFAULT_CONTEXT_LANDMARKS <= CONTEXT_SET_BUDGET_BYTES
        assert default_context_landmarks(n) == (DEFAULT_CONTEXT_LANDMARKS if fits else 0)
    p = _planner(store_copy)
    assert p.context_landmark_count == default_context_landmarks(p.grid.n_cells) == 8
    assert _planner(store_copy, context_landmarks=3).context_landmark_count == 3


def _waits_for(gate: Path):
    """A stand-in for ``yield_to_queries`` that waits until the file ``gate`` exists (at most
    a minute): a test holds background work back until its changes have landed, however
    long they take, and a forked child sees the file too."""

    def wait() -> None:
        deadline = time.monotonic() + 60.0
        while not gate.exists() and time.monotonic() < deadline:
            time.sleep(0.01)

    return wait


@pytest.mark.parametrize("in_child", [True, False], ids=["child", "thread"])
def test_a_set_computed_while_changes_land_is_kept_for_the_context_it_ends_in(store_copy,
                                                                           monkeypatch,
                                                                           tmp_path,
                                                                           in_child):
    """A rain applied while the set is computed only raises the costs, so the set bounds
    the rainy costs and is kept for the blocked-and-rainy context, never for the blocked
    one it started in (whose costs are lower).  A change that lowers costs while it runs
    discards it.  Both ways: a child process (which reads the costs as at its fork) and a
    thread (which reads the live costs)."""

    import planner.forked as forked_module
    import planner.planner as planner_module
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Rain, Updater

    # the child, or the thread, waits before its Dijkstras until the test opens the gate (a
    # file, which a forked child sees too), so that the changes land while it runs however
    # long they take (a kernel compiled on first use, a loaded machine)
    gate = tmp_path / "gate"
    module = forked_module if in_child else planner_module
    monkeypatch.setattr(module, "yield_to_queries", _waits_for(gate))
    p = _planner(store_copy, context_landmarks=2, context_in_child=in_child, context_delay_s=0)
    wall = _wall(p.grid)
    pair = _pairs(p, 1, seed=2)[0]
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Block(wall)))
        blocked = p._context_key()
        p.costs.ensure_all()
        p.query(*pair)  # starts the thread, which sleeps before its Dijkstras
        worker = p._refresh_thread
        assert worker is not None and worker.is_alive()
        p.apply(up.apply(Rain("medium")))  # at once: the change does not wait
        assert worker.is_alive(), "the change did not wait for the thread"
        gate.touch()
        worker.join()
        ctx = p.context_set
        assert ctx is not None
        assert list(p._context_sets) == [p._context_key()] and blocked not in p._context_sets
        costs = _live_costs(p)
        ref = scipy_dijkstra(directed_csr(costs), indices=ctx.cells)
        lo, _ = ctx.distance_range()
        fin = np.isfinite(ref)
        assert (lo[fin] <= ref[fin] * (1 + 1e-6)).all(), "admissible on the rainy costs"
        p.apply(up.apply(Clear("rain")))  # back to the blocked context: lower costs
        assert p.context_set is None
        gate.unlink()
        p.apply(up.apply(Block(_area(p.grid, 5, 5, 12, 12))))  # costs rise: a new set
        second = p._context_key()
        p.costs.ensure_all()
        p.query(*pair)
        worker = p._refresh_thread
        assert worker is not None and worker.is_alive()
        p.apply(up.apply(Clear("block")))  # costs fall while it runs
        gate.touch()
        worker.join()
        assert p.context_set is None
        if in_child:
            assert p.context_error == "context landmarks: cancelled", "its set would be discarded: it is stopped"
        assert second not in p._context_sets and blocked not in p._context_sets, \
            "a set read across a fall in costs is not kept"


def test_an_agent_process_started_with_context_landmarks_reports_and_uses_them(tmp_path,
                                                                             gardiner_terrain,
                                                                             gardiner_hierarchy):
    """A real service and a real `hophy agent --context-landmarks 2` on a prepared store (cost
    bank and tables): after a blockage its first query starts them and then the context
    tables, its status reports the tables once they are in use, and its answers equal the
    full-grid oracle's throughout."""
    import json
    import subprocess
    import sys
    import time
    from pathlib import Path

    from agents.costmodel import MLPCostModel
    from agents.process import AgentClient, StatusWatcher
    from agents.vehicles import load_catalog
    from hophy_store.bus_config import BusConfig, free_tcp_endpoint
    from hophy_store.service import StoreService
    from hophy_store.store import create_store
    from hophy_store.updates import Block
    from planner import Planner
    from planner.prepare import prepare_store

    store = tmp_path / "gardiner.duckdb"
    create_store(store, gardiner_terrain, gardiner_hierarchy, list(load_catalog().values()),
                 map_name="gardiner")
    model = MLPCostModel()
    prepare_store(store, model, ["jackal"], landmarks=4)
    oracle = Planner(str(store), model, "jackal", landmarks=None)
    pairs = _pairs(oracle, 4, seed=8)
    ep = free_tcp_endpoint()
    root = Path(__file__).resolve().parents[1]
    with StoreService(store, BusConfig(mode="router", listen=(ep,)), heartbeat_s=0.5) as svc:
        proc = subprocess.Popen(
            [sys.executable, "-m", "hophy.cli", "agent", "--connect", ep, "--map", svc.map_name,
             "--agent", "jackal", "--name", "a", "--context-landmarks", "2",
             "--status-interval", "0.3", "--json"],
            cwd=root, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            assert json.loads(proc.stdout.readline())["landmarks"]
            oracle.apply(svc.apply(Block(_wall(oracle.grid))))
            cfg = BusConfig(mode="client", connect=(ep,))
            with AgentClient(cfg, svc.map_name, timeout_s=60) as c, \
                    StatusWatcher(cfg, svc.map_name) as w:
                def ask() -> None:
                    for s, g in pairs:
                        got = c.query("a", s, g, with_path=False, wait_s=60, min_seq=1)["path"]
                        ref = oracle.query(s, g, method="astar", heuristic="octile")
                        assert got["status"] == ref.status
                        if np.isfinite(ref.cost):
                            assert got["cost"] == pytest.approx(ref.cost, rel=1e-9)

                ask()  # the first whole-grid search starts the context landmarks
                t0 = time.monotonic()
                while time.monotonic() - t0 < 60.0:
                    w.wait_for(["a"], 1, timeout_s=30)
                    st = w.latest["a"]
                    if st.get("landmark_level") == "context" and not st.get("background"):
                        break  # the context landmarks came, then the tables replaced them
                    time.sleep(0.3)
                assert w.latest["a"]["landmark_level"] == "context"
                assert w.latest["a"]["context_landmarks"] == 2  # searched beside the tables
                assert w.latest["a"]["context_error"] == ""
                ask()
        finally:
            proc.terminate()
            proc.wait(timeout=20)
            proc.stdout.close()


def test_a_child_killed_while_it_computes_leaves_no_set_and_the_planner_carries_on(
        store_copy, monkeypatch):
    """Kill the child process mid-way: no set, the reason reported, answers still exact
    against scipy on the blocked costs; the next change that raises costs starts a new
    child, whose set is installed.  ``close`` stops a running child."""
    import os
    import signal
    import time

    import planner.forked as forked_module
    from hophy_store.store import open_store
    from hophy_store.updates import Rain, Updater

    monkeypatch.setattr(forked_module, "yield_to_queries", lambda: time.sleep(5.0))
    p = _planner(store_copy, context_landmarks=2, context_delay_s=0)
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        pair, worker, child = _block_and_start(p, up)
        os.kill(child.pid, signal.SIGKILL)
        worker.join(timeout=10)
        assert not worker.is_alive()
        assert p.context_set is None and "killed by signal 9" in p.context_error
        _answers_equal_scipy(p, 6, seed=9)
        monkeypatch.setattr(forked_module, "yield_to_queries", lambda: None)
        p.apply(up.apply(Rain("light")))
        _settle(p, pair)
        assert p.context_set is not None and p.context_error == ""
        monkeypatch.setattr(forked_module, "yield_to_queries", lambda: time.sleep(5.0))
        p.apply(up.apply(Rain("medium")))
        p.costs.ensure_all()
        p.query(*pair)
        worker = p._refresh_thread
        t0 = time.monotonic()
        p.close()
        worker.join(timeout=10)
        assert not worker.is_alive() and time.monotonic() - t0 < 2.0
        assert p.context_error == "context landmarks: cancelled"
        with pytest.raises(ChildProcessError):
            os.waitpid(p._context_child.pid, os.WNOHANG)  # collected, no zombie left


def test_a_context_that_does_not_last_starts_none(store_copy):
    """Context landmarks start ``context_delay_s`` after the search that asks for them, and
    only if no change began meanwhile: a blockage undone at once forks no child, and one
    that lasts gets its set after the delay."""
    import time

    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Updater

    p = _planner(store_copy, context_landmarks=2, context_delay_s=0.5)
    pair = _pairs(p, 1, seed=2)[0]
    wall = _wall(p.grid)
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Block(wall)))
        p.costs.ensure_all()
        p.query(*pair)  # asks for them: they wait
        worker = p._refresh_thread
        assert worker is not None and worker.is_alive() and p._context_child is None
        p.apply(up.apply(Clear("block")))  # at once
        worker.join(timeout=5)
        assert not worker.is_alive() and p._context_child is None, "no child was forked"
        assert p.context_set is None
        p.apply(up.apply(Block(wall)))
        p.costs.ensure_all()
        t0 = time.monotonic()
        p.query(*pair)
        p._refresh_thread.join(timeout=60)
        assert p.context_set is not None and p._context_child is not None
        assert time.monotonic() - t0 >= 0.5
        with pytest.raises(InputError, match="context_delay_s"):
            _planner(store_copy, context_delay_s=-1.0)


def test_context_tables_replace_the_as_built_ones_for_their_context(store_copy):
    """By default, once the context landmarks are in, a second child rebuilds every table on
    the context's costs at the as-built cells; they are searched with instead of the
    as-built tables, bound exactly those costs, keep every answer equal to scipy's, stay in
    use while costs only rise, and are dropped (not kept) when costs fall."""
    import time
    import weakref

    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Rain, Updater

    p = _planner(store_copy, context_landmarks=2, context_delay_s=0, refresh_landmarks=None)
    base = p.landmarks
    assert p.rebuilds_context_tables and p.landmark_level == "dry"
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Block(_wall(p.grid))))
        _settle(p)
        assert not p.background_running
        assert p.landmark_level == "context", p.context_error
        tabs, ctx = p.landmarks, p.context_set
        assert tabs is not base and ctx is not None and ctx.n_landmarks == 2
        # the tables leave out the as-built cells the context landmarks already cover: the
        # two sets together are the as-built cells (and any context cell not among them)
        assert not set(tabs.cells.tolist()) & set(ctx.cells.tolist())
        assert set(tabs.cells.tolist()) | set(ctx.cells.tolist()) == \
            set(base.cells.tolist()) | set(ctx.cells.tolist())
        assert tabs.n_landmarks < base.n_landmarks, "a border landmark was not computed twice"
        _tables_bound(tabs, _live_costs(p))
        _tables_bound(ctx, _live_costs(p))
        _answers_equal_scipy(p, 10, seed=7)
        p.apply(up.apply(Rain("medium")))  # costs rise: the tables still bound them
        assert p.landmarks is tabs
        _settle(p)  # and the new context gets its own
        assert p.landmark_level == "context" and p.landmarks is not tabs
        _tables_bound(p.landmarks, _live_costs(p))
        dropped = weakref.ref(p.landmarks)
        p.apply(up.apply(Clear("rain")))  # costs fall
        assert p.landmarks is base and p.context_set is None
        assert p.landmark_contexts == 0, "context tables are not kept after their context"
        deadline = time.monotonic() + 10
        while dropped() is not None and time.monotonic() < deadline:
            time.sleep(0.05)  # let go of in a thread of their own
        assert dropped() is None, "nothing holds the dropped tables"
        # the blocked and rainy context again: its context landmarks (the last set, kept)
        # come back at once, and only the tables, which were not kept, are computed again
        p.apply(up.apply(Rain("medium")))
        kept = p.context_set
        assert kept is not None and kept.n_landmarks == 2
        child = p._context_child
        _settle(p)
        assert p.landmark_level == "context" and p._context_child is not child
        assert p.context_set is kept, "no second set of context landmarks"
        assert not set(p.landmarks.cells.tolist()) & set(kept.cells.tolist())
        _tables_bound(p.landmarks, _live_costs(p))


def test_context_tables_are_not_rebuilt_on_layouts_a_change_replaced(store_copy, monkeypatch,
                                                                    tmp_path):
    """A change that begins while the context landmarks are computed lets go of the layouts
    they forked on: no second child starts on them, and the change's own next search starts
    the work again for the context it made."""

    import planner.forked as forked_module
    from hophy_store.store import open_store
    from hophy_store.updates import Rain, Updater

    gate = tmp_path / "gate"  # the first child waits until the change has begun
    monkeypatch.setattr(forked_module, "yield_to_queries", _waits_for(gate))
    p = _planner(store_copy, context_landmarks=2, context_delay_s=0, refresh_landmarks=None)
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        pair, worker, first = _block_and_start(p, up)
        p.apply(up.apply(Rain("light")))  # only raises costs: the first set is still sound
        assert not p._context_held, "the change let go of the layouts"
        gate.touch()
        worker.join(timeout=30)
        assert p._context_child is first, "no second child on the replaced layouts"
        assert p.context_set is not None and p.landmark_level == "dry"
        monkeypatch.setattr(forked_module, "yield_to_queries", lambda: None)
        _settle(p, pair)
        assert p.landmark_level == "context"
        _tables_bound(p.landmarks, _live_costs(p))


def test_context_tables_by_default_only_where_they_fit(store_copy, monkeypatch):
    """None (the default) rebuilds where the tables take at most the budget (zion-fine's
    32 landmarks on 8.6 M cells, not zion-xl's on 34 M); False never; True is the thread
    refresh at each change instead."""
    import planner.planner as planner_module
    from planner.planner import CONTEXT_TABLES_BUDGET_BYTES, default_context_tables

    assert default_context_tables(3296 * 2604, 32)  # zion-fine
    assert not default_context_tables(6594 * 5206, 32)  # zion-xl
    assert 4 * 32 * 3296 * 2604 <= CONTEXT_TABLES_BUDGET_BYTES < 4 * 32 * 6594 * 5206
    assert not _planner(store_copy, refresh_landmarks=False).rebuilds_context_tables
    assert not _planner(store_copy, refresh_landmarks=True).rebuilds_context_tables
    assert not _planner(store_copy, refresh_landmarks=None,
                        context_in_child=False).rebuilds_context_tables
    assert _planner(store_copy, refresh_landmarks=None).rebuilds_context_tables
    monkeypatch.setattr(planner_module, "CONTEXT_TABLES_BUDGET_BYTES", 1024)
    assert not _planner(store_copy, refresh_landmarks=None).rebuilds_context_tables


def test_context_landmarks_and_tables_come_in_two_parts_each_in_use_once_done(store_copy):
    """Eight or more context landmarks, and context tables of eight or more, are computed in
    two parts: the first is searched with as soon as it is done, then a set that starts with
    its columns and adds the rest.  The planner reports each, in order, with the time since
    the change; the final sets bound the context's costs (the landmarks where border
    placement puts eight at once) and every answer equals scipy's; the sets replaced are
    let go of."""
    import time
    import weakref

    from hophy_store.store import open_store
    from hophy_store.updates import Block, Rain, Updater
    from planner.planner import CONTEXT_SPLIT, context_set_counts, context_table_parts
    from planner.search import border_landmark_cells

    p = _planner(store_copy, context_landmarks=8, context_delay_s=0, refresh_landmarks=None)
    p.build_landmarks(20)
    base = p.landmarks
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Block(_wall(p.grid))))
        assert p.context_stages == ()
        _settle(p)
        assert p.landmark_level == "context", p.context_error
        ctx, tabs = p.context_set, p.landmarks
        live = _live_costs(p)
        valid = np.isfinite(live).any(axis=0)
        assert np.array_equal(ctx.cells, border_landmark_cells(valid, 8))
        rest = base.cells[~np.isin(base.cells, ctx.cells)]
        assert rest.size >= CONTEXT_SPLIT
        halves = context_table_parts(rest, p.grid.shape)
        assert [h.size for h in halves] == [(rest.size + 1) // 2, rest.size // 2]
        stages = p.context_stages
        assert [(kind, n) for kind, n, _ in stages] == [
            ("landmarks", 4), ("landmarks", 8), ("tables", halves[0].size),
            ("tables", rest.size)]
        assert all(0 < a[2] <= b[2] for a, b in zip(stages, stages[1:]))
        assert np.array_equal(tabs.cells, np.concatenate(halves))
        _tables_bound(ctx, live)
        _tables_bound(tabs, live)
        _answers_equal_scipy(p, 8, seed=11)
        held = [weakref.ref(tabs), weakref.ref(ctx)]
        p.apply(up.apply(Rain("light")))  # costs rise again: a new context, new sets
        assert p.context_stages == (), "reported per change"
        _settle(p)
        assert len(p.context_stages) == 4 and p.landmarks is not tabs
        del tabs, ctx
        p._context_sets.clear()  # the kept sets: the blocked context's would come back
        deadline = time.monotonic() + 10
        while any(r() is not None for r in held) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert all(r() is None for r in held), "the sets searched with before are let go of"
    assert context_set_counts(CONTEXT_SPLIT - 1) == [CONTEXT_SPLIT - 1], "fewer: at once"
    assert len(context_table_parts(np.arange(CONTEXT_SPLIT - 1))) == 1, "fewer: at once"


def test_each_part_of_the_context_tables_goes_around_the_map():
    """The as-built border ring, less its first 8 cells (the context landmarks), split in two
    parts: each part has cells on all four sides, where the ring's own order would give one
    part the top and right sides and the other the bottom and left."""
    from planner.planner import context_table_parts
    from planner.search import border_landmark_cells

    h, w = 300, 400
    ring = border_landmark_cells(np.ones((h, w), dtype=bool), 32)
    rest = ring[8:]
    for part in context_table_parts(rest, (h, w)):
        rr, cc = np.divmod(part, w)
        sides = {"top": (rr == 0).any(), "bottom": (rr == h - 1).any(),
                 "left": (cc == 0).any(), "right": (cc == w - 1).any()}
        assert all(sides.values()), sides
    parts = context_table_parts(rest, (h, w))
    assert sorted(np.concatenate(parts).tolist()) == sorted(rest.tolist())
    assert [p.size for p in parts] == [12, 12]
    naive = context_table_parts(rest)  # without the shape: the ring's own order
    rr, _ = np.divmod(naive[0], w)
    assert not (rr == h - 1).any(), "the split this test guards against"
