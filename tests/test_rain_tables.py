"""Rain tables: landmark tables on a whole-map light or medium rain, used only where they
bound the context (no cell drier than their level), and exact answers in every context.

References: scipy's Dijkstra on the planner's own directed costs (the bounds must not exceed
the true distances), the full-grid octile oracle (answers), and a cell-by-cell scan of the
friction layer (which level bounds the context)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra as scipy_dijkstra

from hophy_store.errors import InputError
from hophy_store.store import create_store, open_store
from hophy_store.updates import Clear, Rain, Relabel, Updater
from planner import Planner
from planner.costbank import LEVEL_FRICTION, LEVELS, friction_class
from planner.landmarks import tables_dir
from planner.prepare import prepare_store

from helpers import area_lonlat
from test_kernels import directed_csr

N_LANDMARKS = 8
PAIRS = (((30, 20), (340, 380)), ((100, 100), (110, 120)), ((300, 60), (60, 300)),
         ((380, 380), (20, 30)), ((200, 10), (210, 390)))


@pytest.fixture(scope="module")
def model():
    from agents.costmodel import MLPCostModel

    return MLPCostModel()


@pytest.fixture(scope="module")
def template(tmp_path_factory, gardiner_terrain, gardiner_hierarchy, model) -> Path:
    from agents.vehicles import load_catalog

    path = tmp_path_factory.mktemp("rain") / "gardiner.duckdb"
    create_store(path, gardiner_terrain, gardiner_hierarchy, list(load_catalog().values()),
                 map_name="gardiner")
    prepare_store(path, model, ["jackal"], landmarks=N_LANDMARKS, rain_tables=N_LANDMARKS)
    return path


@pytest.fixture()
def store(template, tmp_path) -> Path:
    dst = tmp_path / "gardiner.duckdb"
    shutil.copy(template, dst)
    shutil.copytree(tables_dir(template), tables_dir(dst))
    return dst


def _check_exact(p: Planner) -> None:
    """Every pair's answer equals the full-grid octile oracle's on the same costs."""
    for s, g in PAIRS:
        got = p.query(s, g)
        want = p.query(s, g, method="astar", heuristic="octile")
        assert got.status == want.status, (s, g)
        if np.isfinite(want.cost):
            assert got.cost == pytest.approx(want.cost, rel=1e-9, abs=1e-9), (s, g)


def _bound_to(lm, t: int) -> np.ndarray:
    """The tables' lower bound on d(v, t) for every cell v (float64, -inf where none)."""
    f_lo, f_hi = lm.distance_range()
    r_lo, r_hi = lm.distance_range(reverse=True)
    with np.errstate(invalid="ignore"):
        a = f_lo[:, t][:, None] - f_hi  # d(L, t) - d(L, v)
        b = r_lo - r_hi[:, t][:, None]  # d(v, L) - d(t, L)
    a[~np.isfinite(a)] = -np.inf
    b[~np.isfinite(b)] = -np.inf
    return np.maximum(a, b).max(axis=0)


def _true_to(p: Planner, t: int) -> np.ndarray:
    p.costs.ensure_all()
    h, w = p.grid.shape
    graph = directed_csr(p.costs.costs.reshape(8, h, w))
    return scipy_dijkstra(graph.T.tocsr(), indices=t)  # d(v, t) for every v


def _overestimates(p: Planner, lm, targets: list[int]) -> int:
    """Cells whose bound towards a target exceeds the true distance (by more than rounding)."""
    n = 0
    for t in targets:
        true = _true_to(p, t)
        ok = np.isfinite(true)
        n += int((_bound_to(lm, t)[ok] > true[ok] * (1 + 1e-6) + 1e-6).sum())
    return n


def _brute_wettest(p: Planner) -> str:
    """Cell by cell: the wettest level whose friction no cell's current friction exceeds."""
    fclass = friction_class(p.snapshot)
    for i in range(len(LEVELS) - 1, 0, -1):
        if (p.inputs.friction <= LEVEL_FRICTION[i][fclass]).all():
            return LEVELS[i]
    return LEVELS[0]


def _targets(p: Planner) -> list[int]:
    w = p.grid.width
    return [g[0] * w + g[1] for _, g in PAIRS[:3]]


def test_prepare_writes_rain_tables_and_a_planner_loads_them(store, model):
    d = tables_dir(store)
    for level in ("light", "medium"):
        meta = json.loads((d / f"jackal.{level}.json").read_text())
        assert meta["level"] == level and len(meta["cells"]) == N_LANDMARKS
    p = Planner(store, model, "jackal")
    assert p.landmark_level == "dry"
    _check_exact(p)


def test_whole_map_rain_switches_tables_and_stays_exact(store, model):
    p = Planner(store, model, "jackal")
    with open_store(store, write=True) as st:
        up = Updater(st)
        for op, level in ((Rain("light"), "light"), (Rain("medium"), "medium"),
                          (Clear("rain"), "dry")):
            p.apply(up.apply(op))
            assert p.wettest_bounded_level() == _brute_wettest(p) == level
            assert p.landmark_level == level
            _check_exact(p)
            assert _overestimates(p, p.landmarks, _targets(p)) == 0


def test_rain_over_an_area_keeps_the_drier_tables(store, model):
    """Rain over half the map: the light tables would overestimate in the dry half, so the
    planner keeps the dry ones; with light rain everywhere under it, the light ones."""
    p = Planner(store, model, "jackal")
    half = area_lonlat(p.grid, 0.0, 0.5, 0.0, 1.0)
    from hophy_store.service import parse_update_request

    with open_store(store, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(parse_update_request({"op": "rain", "level": "light", "area": half})))
        assert p.wettest_bounded_level() == _brute_wettest(p) == "dry"
        assert p.landmark_level == "dry"
        _check_exact(p)
        # the rule matters: these light tables overestimate somewhere in this context
        assert _overestimates(p, p._rain_tables["light"], _targets(p)) > 0
        p.apply(up.apply(Rain("light")))
        p.apply(up.apply(parse_update_request({"op": "rain", "level": "medium", "area": half})))
        assert p.wettest_bounded_level() == _brute_wettest(p) == "light"
        assert p.landmark_level == "light"
        _check_exact(p)
        assert _overestimates(p, p.landmarks, _targets(p)) == 0


def test_a_planner_started_in_rain_starts_with_its_tables(store, model):
    with open_store(store, write=True) as st:
        Updater(st).apply(Rain("medium"))
    p = Planner(store, model, "jackal")
    assert p.landmark_level == "medium"
    _check_exact(p)


def test_rain_tables_of_another_model_or_a_relabelled_store_are_not_used(store, model):
    meta_p = tables_dir(store) / "jackal.light.json"
    meta = json.loads(meta_p.read_text())
    meta["cost_model"] = "another"
    meta_p.write_text(json.dumps(meta))
    p = Planner(store, model, "jackal")
    with open_store(store, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Rain("light")))
        assert p.landmark_level == "dry"  # stale light tables ignored; medium ones too wet
        _check_exact(p)
        node = int(np.argmax(p.snapshot.hierarchy.node_area))
        p.apply(up.apply(Relabel("barren", nodes=[node])))
        assert p.landmark_level is None
        _check_exact(p)


def test_an_agent_process_beside_the_service_uses_the_rain_tables(store, model):
    """A real service and a real `hophy agent` process: after a whole-map light rain the
    agent searches with the light tables it found beside the store, and answers exactly."""
    import subprocess
    import sys

    from agents.process import AgentClient
    from hophy_store.bus_config import BusConfig, free_tcp_endpoint
    from hophy_store.service import StoreService
    from planner import PlannerConfig
    from planner.methods import query_with

    want = Planner(str(store), model, "jackal", config=PlannerConfig(cost_bank=False),
                   landmarks=None)
    ep = free_tcp_endpoint()
    root = Path(__file__).resolve().parents[1]
    with StoreService(store, BusConfig(mode="router", listen=(ep,)), heartbeat_s=0.5) as svc:
        proc = subprocess.Popen(
            [sys.executable, "-m", "hophy.cli", "agent", "--connect", ep, "--map", svc.map_name,
             "--agent", "jackal", "--name", "near", "--json"],
            cwd=root, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            assert json.loads(proc.stdout.readline())["landmarks"]
            want.apply(svc.apply(Rain("light")))
            with AgentClient(BusConfig(mode="client", connect=(ep,)), svc.map_name,
                             timeout_s=60) as c:
                for s, g in PAIRS:
                    got = c.query("near", s, g, with_path=False, wait_s=60, min_seq=1)["path"]
                    ref = query_with(want, "astar", s, g, heuristic="octile")
                    assert got["status"] == ref.status
                    if np.isfinite(ref.cost):
                        assert got["cost"] == pytest.approx(ref.cost, rel=1e-9)
                        assert got["stats"]["landmarks"] == "light"
                    else:
                        assert got["cost"] is None
            from agents.process import StatusWatcher

            with StatusWatcher(BusConfig(mode="client", connect=(ep,)), svc.map_name) as w:
                w.wait_for(["near"], 1, timeout_s=30)
                assert w.latest["near"]["landmark_level"] == "light"
        finally:
            proc.terminate()
            proc.wait(timeout=20)
            proc.stdout.close()


def test_no_refresh_when_the_rain_tables_are_exact_for_the_context(store, model):
    """With `refresh_landmarks`, a whole-map rain whose tables exist starts no rebuild (they
    were computed on exactly these costs); a blockage on top of it does."""
    from planner import PlannerConfig

    p = Planner(store, model, "jackal", config=PlannerConfig(refresh_landmarks=True))
    with open_store(store, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Rain("light")))
        assert p.landmark_level == "light" and p._refresh_thread is None
        from hophy_store.service import parse_update_request

        p.apply(up.apply(parse_update_request(
            {"op": "block", "area": area_lonlat(p.grid, 0.4, 0.6, 0.4, 0.6)})))
        assert p._refresh_thread is not None
        p.refresh_landmarks(wait=True)
        assert p.landmark_level == "context"
        _check_exact(p)


def test_rain_tables_from_the_bank_equal_tables_on_scored_costs(store, model):
    """The rain tables read the cost bank's level when there is one; scoring the level
    instead gives the same tables, at the first of the dry tables' cells."""
    from planner import PlannerConfig

    banked = Planner(store, model, "jackal", rain_landmarks=None)
    scored = Planner(store, model, "jackal", rain_landmarks=None,
                     config=PlannerConfig(cost_bank=False))
    assert banked.costs.bank is not None and scored.costs.bank is None
    a = banked.build_rain_landmarks(("medium",), n=3)["medium"]
    b = scored.build_rain_landmarks(("medium",), n=3)["medium"]
    assert np.array_equal(a.cells, banked.landmarks.cells[:3])
    for x, y in ((a.fwd_cells, b.fwd_cells), (a.rev_cells, b.rev_cells), (a.quant, b.quant)):
        assert np.array_equal(x, y)
    with pytest.raises(InputError, match="landmark count"):
        banked.build_rain_landmarks(n=0)


def _settled(p: Planner) -> None:
    """A whole-grid query (it starts the background work after a change), then wait."""
    p.costs.ensure_all()
    assert p.query(*PAIRS[0]).stats.get("search") == "bidirectional"
    if p._refresh_thread is not None:
        p._refresh_thread.join()


def test_fewer_rain_landmarks_are_followed_by_context_tables_that_keep_their_columns(
        store, model):
    """Rain tables of fewer landmarks than the dry ones bound a whole-map rain from its first
    query; the context tables still follow, take the rain tables' columns as they are and
    search only the other dry cells; they bound the rain's costs (scipy) and every answer
    stays exact.  Rain tables of as many landmarks as the dry ones start nothing."""
    from planner import PlannerConfig
    from test_context_landmarks import _live_costs, _tables_bound

    config = PlannerConfig(context_landmarks=2, context_delay_s=0)
    p = Planner(store, model, "jackal", rain_landmarks=None, config=config)
    base = p.landmarks
    assert p.rebuilds_context_tables and base.n_landmarks == N_LANDMARKS
    rain = p.build_rain_landmarks(("light",), n=3)["light"]
    with open_store(store, write=True) as st:
        p.apply(Updater(st).apply(Rain("light")))
        assert p.landmark_level == "light" and p.landmarks is rain
        _settled(p)
    assert p.landmark_level == "context", p.context_error
    tabs, ctx = p.landmarks, p.context_set
    assert [kind for kind, _, _ in p.context_stages] == ["landmarks", "tables"]
    assert np.array_equal(tabs.cells[:3], rain.cells)
    for x, y in ((tabs.fwd_cells, rain.fwd_cells), (tabs.rev_cells, rain.rev_cells)):
        assert np.array_equal(x[:, :3], y)
    assert np.array_equal(tabs.quant[:, :, :3], rain.quant)
    rest = tabs.cells[3:]
    assert not np.isin(rest, rain.cells).any() and not np.isin(rest, ctx.cells).any()
    assert set(tabs.cells) | set(ctx.cells) == set(base.cells) | set(ctx.cells)
    live = _live_costs(p)
    _tables_bound(tabs, live)
    _check_exact(p)

    full = Planner(store, model, "jackal", config=config)  # the prepared 8 per level
    assert full.landmark_level == "light"  # the store is in light rain now
    _settled(full)
    assert full.landmark_level == "light" and full.context_stages == ()
    _check_exact(full)


def test_default_rain_tables_where_they_fit(tmp_path):
    """16 per level where both levels fit the budget (zion-fine), never more than the dry
    tables, none on zion-xl; counts are checked."""
    from planner.landmarks import DEFAULT_RAIN_LANDMARKS, default_rain_landmarks
    from planner.prepare import prepare_rain_landmarks

    assert default_rain_landmarks(3296 * 2604, 32) == DEFAULT_RAIN_LANDMARKS == 16
    assert default_rain_landmarks(3296 * 2604, 8) == 8
    assert default_rain_landmarks(6594 * 5206, 32) == 0
    assert default_rain_landmarks(1000, 0) == 0
    for bad in (True, -1, 2.5):
        with pytest.raises(InputError, match="rain_tables"):
            prepare_rain_landmarks(tmp_path / "none.duckdb", None, n=bad)


def test_a_running_planner_picks_up_rain_tables_written_after_it_started(store, model):
    """`hophy build` writes the rain tables after the store is query-ready: a planner that
    started before them uses them from the next whole-map rain on, whether it found the
    tables beside its store file or was given a loader with a snapshot (as an agent
    process is)."""
    from hophy_store.snapshot import from_store
    from planner.landmarks import load_landmarks, rain_tables_loader

    d = tables_dir(store)
    aside = store.parent / "aside"
    aside.mkdir()
    for f in d.glob("jackal.light.*"):
        f.rename(aside / f.name)
    p = Planner(store, model, "jackal")
    with open_store(store) as st:
        snap = from_store(st)
    stamp = p._stamp()
    q = Planner(snap, model, "jackal", landmarks=load_landmarks(store, "jackal", stamp),
                rain_landmarks=rain_tables_loader(store, "jackal", stamp))
    assert set(p._rain_tables) == set(q._rain_tables) == {"medium"}
    for f in aside.iterdir():
        f.rename(d / f.name)
    with open_store(store, write=True) as st:
        cs = Updater(st).apply(Rain("light"))
    for planner in (p, q):
        planner.apply(cs)
        assert planner.landmark_level == "light"
        _check_exact(planner)


def _evict(paths) -> None:
    """Drop the files' pages from the page cache (written back first)."""
    import os

    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def test_rain_tables_not_in_the_page_cache_are_faulted_in_before_they_are_searched_with(
        store, model, monkeypatch):
    """Right after a whole-map rain, tables whose files the page cache does not hold are
    read in by a thread while the dry tables (still admissible) answer; then the rain's
    tables are searched with.  A change that begins meanwhile keeps its own choice.
    Every answer stays exact."""
    import threading
    import time

    import planner.planner as planner_module
    from hophy_store.mapped import cached_share

    monkeypatch.setattr(planner_module, "PAGE_IN_MIN_BYTES", 0)
    p = Planner(store, model, "jackal")
    light = p._rain_tables["light"]
    _evict(tables_dir(store).glob("jackal.light.*.npy"))
    assert cached_share(light.fwd_cells) < 0.99
    with open_store(store, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Rain("light")))
        assert p.landmark_level in ("dry", "light")  # "light" once the thread is done
        _check_exact(p)
        deadline = time.monotonic() + 20
        while p.landmark_level != "light" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert p.landmark_level == "light"
        assert cached_share(light.fwd_cells) == cached_share(light.rev_cells) == 1.0
        _check_exact(p)

        p.apply(up.apply(Clear("rain")))
        assert p.landmark_level == "dry"
        release, started = threading.Event(), threading.Event()

        def slow_read_in(tab):
            started.set()
            release.wait(20)

        monkeypatch.setattr(planner_module, "read_in", slow_read_in)
        monkeypatch.setattr(planner_module, "cached_share", lambda tab: 0.0)
        p.apply(up.apply(Rain("light")))
        assert started.wait(20) and p.landmark_level == "dry"
        p.apply(up.apply(Clear("rain")))  # begins while the tables are read in
        release.set()
        for t in threading.enumerate():
            if t.name == "tables-page-in":
                t.join(20)
        assert p.landmark_level == "dry"
        _check_exact(p)
