"""Agent processes following a store service over real Zenoh on loopback.

After scripted update sequences every agent must answer a fixed query set exactly like a
planner built fresh from the store file at the final seq (the independent reference), apply
every change set once and in order, resync after lost messages, and catch up after a restart.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agents.process import AgentClient, AgentProcess, StatusWatcher, parse_query_request
from hophy_store.bus import RemoteError
from hophy_store.bus_config import BusConfig, free_tcp_endpoint
from hophy_store.errors import InputError
from hophy_store.service import StoreService, parse_update_request
from helpers import area_lonlat, read_json_line, stop_process

ROOT = Path(__file__).resolve().parents[1]
REL_TOL = 1e-9


# -- fixtures and helpers -------------------------------------------------------------------------

def _pairs(shape: tuple[int, int]) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    h, w = shape
    return [((8, 8), (h - 9, w - 9)), ((h // 2, 6), (h // 2 + 20, w - 8)),
            ((h - 12, w // 3), (10, w // 2)), ((h // 3, w // 3), (h // 3 + 40, w // 3 + 60))]


def _script(grid, n: int) -> list[dict]:
    """``n`` update requests: rain in areas (both levels), blockages, clears of each kind."""
    areas = [area_lonlat(grid, a, a + 0.25, b, b + 0.25) for a, b in
             ((0.1, 0.1), (0.4, 0.3), (0.6, 0.6), (0.2, 0.55), (0.5, 0.05), (0.05, 0.7))]
    cycle = []
    for i, area in enumerate(areas):
        cycle.append({"op": "rain", "level": ("light", "medium")[i % 2], "area": area})
        cycle.append({"op": "block", "area": areas[(i + 2) % len(areas)]})
        if i % 2:
            cycle.append({"op": "clear", "what": "rain", "area": areas[(i + 1) % len(areas)]})
        if i % 3 == 2:
            cycle.append({"op": "clear", "what": "block"})
    cycle.append({"op": "clear", "what": "all", "area": areas[1]})
    return [cycle[i % len(cycle)] for i in range(n)]


def _fresh_answers(store: Path, agent: str, model, pairs) -> list[tuple[str, float | None]]:
    """The reference: a planner built from the store file (no service running)."""
    from planner import Planner

    p = Planner(str(store), model, agent)
    return [(r.status, r.cost if r.feasible else None) for r in (p.query(s, g) for s, g in pairs)]


def _remote_answers(cfg: BusConfig, name: str, pairs, min_seq: int
                    ) -> list[tuple[str, float | None]]:
    out = []
    with AgentClient(cfg, "gardiner", timeout_s=60) as c:
        for s, g in pairs:
            r = c.query(name, s, g, min_seq=min_seq, with_path=False)
            assert r["seq"] == min_seq
            out.append((r["path"]["status"], r["path"]["cost"]))
    return out


def _assert_same(got, want) -> None:
    assert sum(c is not None for _, c in want) >= len(want) // 2  # mostly real paths
    assert [s for s, _ in got] == [s for s, _ in want]
    for (_, a), (_, b) in zip(got, want):
        if b is None:
            assert a is None
        else:
            assert abs(a - b) <= REL_TOL * abs(b), (a, b)


def _assert_history_clean(history: list[tuple[str, int]], final: int) -> None:
    """Each apply is the next seq after the last apply or reset: nothing lost, nothing twice."""
    assert history and history[0][0] == "reset"
    last = None
    for what, seq in history:
        if what == "apply":
            assert seq == last + 1, history
        last = seq
    assert last == final


def _serve(store: Path) -> tuple[StoreService, BusConfig]:
    ep = free_tcp_endpoint()
    svc = StoreService(store, BusConfig(mode="router", listen=(ep,)), heartbeat_s=0.2)
    svc.open()
    return svc, BusConfig(mode="client", connect=(ep,))


def _apply_all(svc: StoreService, requests: list[dict]) -> None:
    for req in requests:
        svc.apply(parse_update_request(req))


# -- request parsing ------------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [b"[]", b'{"start": [1, 2]}', b'{"start": [1], "goal": [1, 2]}',
                                 b'{"start": [1, 2], "goal": [1, "x"]}',
                                 b'{"start": [1, 2], "goal": [1, 2], "crs": "utm"}',
                                 b'{"start": [1, 2], "goal": [1, 2], "eval": "1"}',
                                 b'{"start": [1, 2], "goal": [1, 2], "min_seq": -1}',
                                 b'{"start": [1, 2], "goal": [NaN, 2]}'])
def test_query_request_refused(bad):
    with pytest.raises(InputError):
        parse_query_request(bad)


# -- in-process agents (fast) ---------------------------------------------------------------------

def test_agent_follows_updates_and_answers_like_a_fresh_planner(store_path, model,
                                                                 gardiner_terrain):
    grid = gardiner_terrain.grid
    pairs = _pairs(grid.shape)
    script = _script(grid, 14)
    svc, cfg = _serve(store_path)
    changes: list[int] = []
    try:
        with AgentProcess(cfg, "gardiner", "jackal", cost_model=model) as ag, \
                StatusWatcher(cfg, "gardiner") as watch:
            ag.on_change.append(lambda cs: changes.append(cs.seq))
            _apply_all(svc, script)
            final = svc.seq
            assert final == len(script)
            watch.wait_for(["jackal"], final, timeout_s=30)
            got = _remote_answers(cfg, "jackal", pairs, final)
            with pytest.raises(RemoteError, match="not yet at"):
                with AgentClient(cfg, "gardiner", timeout_s=10) as c:
                    c.query("jackal", pairs[0][0], pairs[0][1], min_seq=final + 1, wait_s=0.2)
            _assert_history_clean(ag.history, final)
            st = ag.stats()
            assert st["queries"] == len(pairs) and st["applied"] == final and st["duplicates"] == 0
            assert watch.latest["jackal"]["seq"] == final
    finally:
        svc.close()
    assert changes == list(range(1, final + 1))
    _assert_same(got, _fresh_answers(store_path, "jackal", model, pairs))


def test_agent_that_drops_messages_detects_the_gap_and_resyncs(store_path, model,
                                                               gardiner_terrain):
    grid = gardiner_terrain.grid
    pairs = _pairs(grid.shape)[:2]
    svc, cfg = _serve(store_path)
    try:
        with AgentProcess(cfg, "gardiner", "warthog", cost_model=model,
                          drop_filter=lambda seq: seq % 4 == 0) as ag:
            _apply_all(svc, _script(grid, 12))  # 12 is dropped too: the heartbeat shows it
            final = svc.seq
            assert ag.wait_for_seq(final, timeout_s=30)
            st = ag.stats()
            assert st["dropped"] >= 1 and st["gaps"] >= 1
            assert st["changelog_fetches"] >= 1 and st["snapshots"] == 1
            _assert_history_clean(ag.history, final)
            assert [s for w, s in ag.history if w == "apply"] == list(range(1, final + 1))
            got = _remote_answers(cfg, "warthog", pairs, final)
    finally:
        svc.close()
    _assert_same(got, _fresh_answers(store_path, "warthog", model, pairs))


def test_unknown_agent_and_bad_query_are_clear_errors(store_path, model):
    svc, cfg = _serve(store_path)
    try:
        with pytest.raises(Exception, match="not in map"):
            AgentProcess(cfg, "gardiner", "hovercraft", cost_model=model).start()
        with AgentProcess(cfg, "gardiner", "jackal", cost_model=model), \
                AgentClient(cfg, "gardiner", timeout_s=10) as c:
            r = c.query("jackal", (8, 8), (10_000, 5), with_path=False)
            assert r["path"]["status"] == "INVALID_GOAL"
            with pytest.raises(RemoteError, match="unknown method"):
                c.query("jackal", (5, 5), (20, 20), method="teleport")
    finally:
        svc.close()


# -- real agent processes -------------------------------------------------------------------------

def _spawn_agent(ep: str, agent: str, name: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hophy.cli", "agent", "--connect", ep,
                             "--map", "gardiner", "--agent", agent, "--name", name,
                             "--status-interval", "0.5", "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_two_agent_processes_after_50_updates_with_a_kill_and_restart(store_path, model,
                                                                      gardiner_terrain):
    """A service, two agent processes; one is killed mid-stream and restarted; after 54
    updates both answer exactly like a fresh planner on the file, with no update lost or
    applied twice."""
    grid = gardiner_terrain.grid
    pairs = _pairs(grid.shape)
    script = _script(grid, 54)
    svc, cfg = _serve(store_path)
    ep = cfg.connect[0]
    procs: list[subprocess.Popen] = []
    try:
        a = _spawn_agent(ep, "jackal", "alpha")
        b = _spawn_agent(ep, "warthog", "bravo")
        procs += [a, b]
        assert read_json_line(a, 90)["seq"] == 0 and read_json_line(b, 90)["seq"] == 0
        with StatusWatcher(cfg, "gardiner") as watch:
            _apply_all(svc, script[:20])
            watch.wait_for(["alpha", "bravo"], 20, timeout_s=60)
            assert stop_process(b, kill=True) != 0  # killed mid-stream
            _apply_all(svc, script[20:35])
            b = _spawn_agent(ep, "warthog", "bravo")
            procs.append(b)
            assert read_json_line(b, 90)["seq"] >= 35  # caught up from the snapshot
            _apply_all(svc, script[35:])
            final = svc.seq
            assert final == len(script)
            watch.wait_for(["alpha", "bravo"], final, timeout_s=60)
            got_a = _remote_answers(cfg, "alpha", pairs, final)
            got_b = _remote_answers(cfg, "bravo", pairs, final)
            time.sleep(0.7)  # one more periodic status with the query counts
            st_a, st_b = watch.latest["alpha"], watch.latest["bravo"]
        # alpha applied every change set exactly once, from its first snapshot on
        assert (st_a["seq"], st_a["applied"], st_a["snapshots"], st_a["duplicates"]) == (
            final, final, 1, 0)
        assert st_a["queries"] == len(pairs) and st_b["queries"] == len(pairs)
        # the restarted bravo: one snapshot at >= 35, then each later change once
        assert st_b["seq"] == final and st_b["snapshots"] == 1 and st_b["reset_seq"] >= 35
        assert st_b["applied"] == final - st_b["reset_seq"] and st_b["duplicates"] == 0
        for p in (a, b):
            assert stop_process(p) == 0  # SIGTERM: clean exit, sessions closed
    finally:
        for p in procs:
            stop_process(p, kill=True)
        svc.close()
    want_a = _fresh_answers(store_path, "jackal", model, pairs)
    want_b = _fresh_answers(store_path, "warthog", model, pairs)
    _assert_same(got_a, want_a)
    _assert_same(got_b, want_b)



def test_agent_uses_the_stores_landmark_tables_when_it_can_read_them(store_path, model,
                                                                     gardiner_terrain):
    from planner import Planner

    with_tables = Planner(str(store_path), model, "jackal", landmarks=None)
    with_tables.build_landmarks(4, save=True)  # sidecar tables beside the store
    pairs = _pairs(gardiner_terrain.grid.shape)[:2]
    svc, cfg = _serve(store_path)
    try:
        # one planner per test process: the planner's warning filters are process-wide
        with AgentProcess(cfg, "gardiner", "jackal", cost_model=model, tables=store_path) as ag:
            assert ag.stats()["landmarks"]
            _apply_all(svc, _script(gardiner_terrain.grid, 6))
            final = svc.seq
            got = _remote_answers(cfg, "jackal", pairs, final)
            assert ag.planner.landmarks is not None  # rain and blockage keep them admissible
    finally:
        svc.close()
    want = _fresh_answers(store_path, "jackal", model, pairs)  # loads the same tables
    no_tables = Planner(str(store_path), model, "jackal", landmarks=None)
    plain = [(r.status, r.cost if r.feasible else None)
             for r in (no_tables.query(s, g) for s, g in pairs)]
    _assert_same(got, want)
    _assert_same(got, plain)  # exact either way


def test_agent_process_refreshes_landmarks_after_rain(store_path, model, gardiner_terrain):
    """``hophy agent --refresh-landmarks`` (a real process) rebuilds its tables on the rainy
    costs in the background, reports the kept context, and answers exactly meanwhile and
    after."""
    from agents.process import StatusWatcher
    from planner import Planner

    Planner(str(store_path), model, "jackal", landmarks=None).build_landmarks(4, save=True)
    pairs = _pairs(gardiner_terrain.grid.shape)[:3]
    svc, cfg = _serve(store_path)
    ep = cfg.connect[0]
    proc = subprocess.Popen([sys.executable, "-m", "hophy.cli", "agent", "--connect", ep,
                             "--map", "gardiner", "--agent", "jackal", "--tables", str(store_path),
                             "--refresh-landmarks", "--status-interval", "0.3", "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = read_json_line(proc, 60)
        assert ready["landmarks"] and ready["landmark_contexts"] == 0
        with StatusWatcher(cfg, "gardiner") as watch:
            _apply_all(svc, [{"op": "rain", "level": "medium"}])
            final = svc.seq
            during = _remote_answers(cfg, "jackal", pairs, final)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                st = watch.latest.get("jackal", {})
                if st.get("seq") == final and st.get("landmark_contexts", 0) >= 1:
                    break
                time.sleep(0.2)
            else:
                raise AssertionError(f"no refreshed tables reported: {watch.latest}")
        after = _remote_answers(cfg, "jackal", pairs, final)
    finally:
        assert stop_process(proc) in (0, -15)
        svc.close()
    want = _fresh_answers(store_path, "jackal", model, pairs)
    _assert_same(during, want)
    _assert_same(after, want)


def test_closure_through_the_bus_reroutes_only_the_named_agent(store_path, model,
                                                              gardiner_terrain, tmp_path):
    """`hophy update --connect … agent --infeasible` through the service: once each agent
    process reports the closure's seq, jackal routes around the closed GSNodes (as a fresh
    planner on the file does) and warthog answers as before."""
    from hophy_store.service import apply_request
    from planner import Planner

    start, goal = (30, 20), (340, 300)
    route = Planner(str(store_path), model, "jackal").query(start, goal)
    r, c = (int(v) for v in route.cells[len(route.cells) // 2])
    x, y = gardiner_terrain.grid.cell_to_map(np.array([r - 15, r + 15]), np.array([c - 15, c + 15]))
    area = _area_of_box(gardiner_terrain.grid, x, y)
    svc, cfg = _serve(store_path)
    ep = cfg.connect[0]
    procs: list[subprocess.Popen] = []
    try:
        a = _spawn_agent(ep, "jackal", "alpha")
        b = _spawn_agent(ep, "warthog", "bravo")
        procs += [a, b]
        assert read_json_line(a, 90)["seq"] == 0 and read_json_line(b, 90)["seq"] == 0
        before_b = _remote_path(cfg, "bravo", start, goal, 0)
        with StatusWatcher(cfg, "gardiner") as watch:
            out = apply_request(str(store_path), {"op": "agent", "agent": "jackal",
                                                  "feasible": False, "area": area},
                                connect=[ep])
            assert out["via"] == "service" and out["agent_cells"]["jackal"]["impassable"] > 0
            watch.wait_for(["alpha", "bravo"], out["seq"], timeout_s=60)
            got_a = _remote_path(cfg, "alpha", start, goal, out["seq"])
            got_b = _remote_path(cfg, "bravo", start, goal, out["seq"])
    finally:
        for p in procs:
            stop_process(p, kill=True)
        svc.close()
    fresh = Planner(str(store_path), model, "jackal")
    want = fresh.query(start, goal)
    closed = fresh._closed[fresh.snapshot.hierarchy.node_of_cell]
    cells = np.asarray(got_a["path_cells"])
    assert got_a["status"] == "EXACT" and not closed[cells[:, 0], cells[:, 1]].any()
    assert abs(got_a["cost"] - want.cost) <= REL_TOL * want.cost
    assert got_a["cost"] > route.cost * (1 + 1e-6)  # it did go around
    assert got_b["cost"] == before_b["cost"] and got_b["path_cells"] == before_b["path_cells"]


def _area_of_box(grid, xs, ys) -> dict:
    from rasterio.warp import transform

    x0, x1 = sorted(float(v) for v in xs)
    y0, y1 = sorted(float(v) for v in ys)
    lon, lat = transform(grid.crs, "EPSG:4326", [x0, x1, x1, x0], [y0, y0, y1, y1])
    ring = [[float(a), float(b)] for a, b in zip(lon, lat)]
    return {"type": "Polygon", "coordinates": [ring + [ring[0]]]}


def _remote_path(cfg: BusConfig, name: str, start, goal, min_seq: int) -> dict:
    with AgentClient(cfg, "gardiner", timeout_s=60) as c:
        r = c.query(name, start, goal, min_seq=min_seq, with_path=True)
    assert r["seq"] == min_seq
    return r["path"]
