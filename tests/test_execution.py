"""Route execution over real Zenoh on loopback: progress, and replanning after a blockage.

A real store service and agent process on gardiner; the agent drives a route in simulated
time; a Block update sent through the service over the bus lands on cells ahead.  The
replacement route must avoid every blocked cell, start at the agent's cell, end at the goal
and cost what a fresh query from there costs.  A change that does not block the route ahead
(rain on it, a block elsewhere) must not replan.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agents.execution import RouteExecutor, parse_route_request, progress_key, send_route
from agents.process import AgentProcess
from hophy_store.bus import BusClient, RemoteError
from hophy_store.bus_config import BusConfig, free_tcp_endpoint
from hophy_store.errors import InputError
from hophy_store.service import StoreService

REL_TOL = 1e-9


@pytest.fixture()
def served(catalog_store, tmp_path):
    """A store service on a free loopback port: ``(service, client config, store path)``."""
    store = tmp_path / "gardiner.duckdb"
    shutil.copy(catalog_store, store)
    ep = free_tcp_endpoint()
    svc = StoreService(store, BusConfig(mode="router", listen=(ep,)), heartbeat_s=0.2)
    svc.open()
    try:
        yield svc, BusConfig(mode="client", connect=(ep,)), store
    finally:
        svc.close()


@pytest.fixture()
def bus(served) -> BusConfig:
    return served[1]


def _box_lonlat(grid, r: int, c: int, half: int) -> dict:
    """A GeoJSON polygon (lon/lat) around the cells (r +- half, c +- half)."""
    from rasterio.warp import transform

    r0, r1 = max(r - half, 0), min(r + half + 1, grid.height)
    c0, c1 = max(c - half, 0), min(c + half + 1, grid.width)
    a, _, x0, _, e, y0 = grid.transform[:6]
    xs = [a * c0 + x0, a * c1 + x0, a * c1 + x0, a * c0 + x0]
    ys = [e * r0 + y0, e * r0 + y0, e * r1 + y0, e * r1 + y0]
    lon, lat = transform(grid.crs, "EPSG:4326", xs, ys)
    ring = [[float(x), float(y)] for x, y in zip(lon, lat)]
    return {"type": "Polygon", "coordinates": [ring + [ring[0]]]}


class _Events:
    """Collects the JSON messages on a progress key (a real subscriber on its own session)."""

    def __init__(self, cfg: BusConfig, key: str) -> None:
        self.items: list[dict] = []
        self._cond = threading.Condition()
        self._session = cfg.open_session()
        self._sub = self._session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.items.append(json.loads(sample.payload.to_bytes()))
            self._cond.notify_all()

    def wait_for(self, event: str, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for m in self.items:
                    if m["event"] == event:
                        return m
                left = deadline - time.monotonic()
                seen = [m["event"] for m in self.items]
                assert left > 0, f"no {event!r} event within {timeout_s} s: {seen}"
                self._cond.wait(left)

    def close(self) -> None:
        self._sub.undeclare()
        self._session.close()


def _update(cfg: BusConfig, request: dict) -> int:
    with BusClient(cfg, "gardiner", timeout_s=20) as c:
        return int(json.loads(c.update(json.dumps(request).encode()))["seq"])


def _start_route(cfg: BusConfig, ag: AgentProcess, ex: RouteExecutor, shape) -> np.ndarray:
    """Plan a route across the map and hand it to the executor over the bus."""
    h, w = shape
    path = ag.with_planner(lambda p: p.query((8, 8), (h - 9, w - 9)))
    assert path.feasible and len(path.cells) > 60
    reply = send_route(cfg, "gardiner", ag.name, {"cells": path.cells.tolist()})
    assert reply["ok"] and reply["remaining_cells"] == len(path.cells)
    assert np.array_equal(ex.route, path.cells) and ex.position_index == 0
    return path.cells


def _total_time_s(ag: AgentProcess, cells: np.ndarray) -> float:
    return ag.with_planner(lambda p: p.path_figures(cells))["time_s"]


def test_a_block_ahead_makes_the_agent_replan_around_it(bus, model, gardiner_terrain):
    grid = gardiner_terrain.grid
    with AgentProcess(bus, "gardiner", "jackal", cost_model=model, name="alpha") as ag, \
            RouteExecutor(ag) as ex:
        events = _Events(bus, progress_key(ag))
        try:
            route = _start_route(bus, ag, ex, grid.shape)
            goal = tuple(int(x) for x in route[-1])
            ex.step(0.3 * _total_time_s(ag, route))
            idx = ex.position_index
            assert 0 < idx < len(route) - 1 and ex.cell == tuple(route[idx])
            events.wait_for("progress", 10)
            # block the route well ahead of the agent
            r, c = (int(x) for x in route[idx + (len(route) - idx) // 2])
            seq = _update(bus, {"op": "block", "area": _box_lonlat(grid, r, c, 4)})
            assert ag.wait_for_seq(seq, timeout_s=20)
            msg = events.wait_for("replanned", 10)
            here = ex.cell
            assert here == tuple(route[idx])  # replanning does not move the agent
            new = ex.remaining
            blocked = ag.with_planner(lambda p: p.inputs.blocked.copy())
            assert blocked[r, c] and blocked[route[idx:, 0], route[idx:, 1]].any()
            assert not blocked[new[:, 0], new[:, 1]].any()
            assert tuple(new[0]) == here and tuple(new[-1]) == goal
            fresh = ag.with_planner(lambda p: p.query(here, goal))
            new_cost = ag.with_planner(lambda p: p.path_figures(new))["cost"]
            assert abs(new_cost - fresh.cost) <= REL_TOL * fresh.cost
            n_blocked = int(blocked[route[idx:, 0], route[idx:, 1]].sum())
            assert msg["change_seq"] == seq and msg["blocked_ahead"] == n_blocked
            # the way through the block was no dearer
            assert msg["old_remaining_cost"] <= fresh.cost * (1 + REL_TOL)
            assert abs(msg["new_remaining_cost"] - fresh.cost) <= REL_TOL * fresh.cost
            assert msg["route"] == new.tolist() and msg["cell"] == list(here)
            # it keeps going on the new route and arrives
            ex.step(1e9)
            assert ex.arrived and ex.cell == goal
            events.wait_for("arrived", 10)
            assert [m["event"] for m in ex.events] == ["route", "progress", "replanned",
                                                       "arrived"]
        finally:
            events.close()


def test_a_closure_ahead_reroutes_the_named_agent_only(bus, model, gardiner_terrain):
    """Closing the GSNodes ahead for jackal: its executor replans around them as soon as its
    process has the closure's seq; warthog's executor on the same route keeps it."""
    grid = gardiner_terrain.grid
    with AgentProcess(bus, "gardiner", "jackal", cost_model=model, name="alpha") as ag, \
            AgentProcess(bus, "gardiner", "warthog", cost_model=model, name="bravo") as bg, \
            RouteExecutor(ag) as ex, RouteExecutor(bg) as bx:
        events = _Events(bus, progress_key(ag))
        try:
            route = _start_route(bus, ag, ex, grid.shape)
            other = bg.with_planner(lambda p: p.query(tuple(route[0]), tuple(route[-1]))).cells
            assert send_route(bus, "gardiner", bg.name, {"cells": other.tolist()})["ok"]
            goal = tuple(int(x) for x in route[-1])
            r, c = (int(x) for x in route[len(route) // 2])
            seq = _update(bus, {"op": "agent", "agent": "jackal", "feasible": False,
                                "area": _box_lonlat(grid, r, c, 4)})
            assert ag.wait_for_seq(seq, timeout_s=20) and bg.wait_for_seq(seq, timeout_s=20)
            msg = events.wait_for("replanned", 10)
            closed = ag.with_planner(lambda p: p._closed[p.snapshot.hierarchy.node_of_cell])
            new = ex.remaining
            assert closed[r, c] and not closed[new[:, 0], new[:, 1]].any()
            assert msg["change_seq"] == seq and msg["blocked_ahead"] > 0
            fresh = ag.with_planner(lambda p: p.query(tuple(route[0]), goal))
            assert abs(msg["new_remaining_cost"] - fresh.cost) <= REL_TOL * fresh.cost
            assert closed[other[:, 0], other[:, 1]].any()  # through jackal's closure
            assert np.array_equal(bx.route, other) and not bx.stopped  # warthog keeps it
            assert [m["event"] for m in bx.events] == ["route"]
        finally:
            events.close()


def test_changes_that_do_not_block_the_route_ahead_do_not_replan(bus, model, gardiner_terrain):
    grid = gardiner_terrain.grid
    with AgentProcess(bus, "gardiner", "jackal", cost_model=model, name="bravo") as ag, \
            RouteExecutor(ag) as ex:
        seen: list = []
        ag.on_change.append(seen.append)
        route = _start_route(bus, ag, ex, grid.shape)
        ex.step(0.2 * _total_time_s(ag, route))
        idx = ex.position_index
        ahead = route[idx:]
        node_of_cell = ag.with_planner(lambda p: p.snapshot.hierarchy.node_of_cell)
        ahead_nodes = set(np.unique(node_of_cell[ahead[:, 0], ahead[:, 1]]).tolist())
        # a block in a corner whose GSNodes are off the route ahead
        h, w = grid.shape
        far = next((r, c) for r, c in ((h - 8, 8), (8, w - 8), (h // 2, w - 8), (h - 8, w // 2))
                   if not ahead_nodes & set(np.unique(
                       node_of_cell[r - 6:r + 7, c - 6:c + 7]).tolist()))
        seq1 = _update(bus, {"op": "block", "area": _box_lonlat(grid, *far, 3)})
        # rain over the route ahead: touches its GSNodes, raises costs, blocks nothing
        mid = ahead[len(ahead) // 2]
        seq2 = _update(bus, {"op": "rain", "level": "medium",
                             "area": _box_lonlat(grid, int(mid[0]), int(mid[1]), 10)})
        assert ag.wait_for_seq(seq2, timeout_s=20) and seq2 == seq1 + 1
        assert [cs.seq for cs in seen] == [seq1, seq2]
        assert not ahead_nodes & set(seen[0].affected_nodes().tolist())
        assert ahead_nodes & set(seen[1].affected_nodes().tolist())  # rain touched the route
        assert [m["event"] for m in ex.events] == ["route", "progress"]
        assert np.array_equal(ex.remaining, ahead) and ex.position_index == idx
        blocked = ag.with_planner(lambda p: p.inputs.blocked)
        assert blocked[far] and not blocked[ahead[:, 0], ahead[:, 1]].any()


def test_routes_over_the_bus_and_bad_routes_are_refused(bus, model):
    with AgentProcess(bus, "gardiner", "jackal", cost_model=model) as ag, \
            RouteExecutor(ag) as ex:
        with pytest.raises(InputError, match="no route"):
            ex.step(1.0)
        with pytest.raises(InputError, match="8-neighbour"):
            ex.set_route([[5, 5], [5, 7]])
        with pytest.raises(InputError, match="leaves"):
            ex.set_route([[5, 5], [-1, 5]])
        with pytest.raises(RemoteError, match="8-neighbour"):
            send_route(bus, "gardiner", "jackal", {"cells": [[5, 5], [5, 7]]})
        with pytest.raises(RemoteError, match="no route"):  # a goal needs a position first
            send_route(bus, "gardiner", "jackal", {"goal": [40, 40]})
        send_route(bus, "gardiner", "jackal", {"cells": [[10, 10], [10, 11]]})
        reply = send_route(bus, "gardiner", "jackal", {"goal": [60, 80]})
        want = ag.with_planner(lambda p: p.query((10, 10), (60, 80)))
        assert reply["ok"] and reply["cell"] == [10, 10] and reply["goal"] == [60, 80]
        assert abs(reply["remaining_cost"] - want.cost) <= REL_TOL * want.cost
        assert np.array_equal(ex.route, want.cells)
        with pytest.raises(InputError, match="dt_s"):
            ex.step(-1.0)


def _detour_route(ag: AgentProcess, shape) -> tuple[np.ndarray, int]:
    """A two-task route: corner -> a waypoint off the straight way -> the far corner;
    returns ``(cells, index of the waypoint)``."""
    h, w = shape
    start, via, goal = (8, 8), (h - 9, 8), (h - 9, w - 9)
    a = ag.with_planner(lambda p: p.query(start, via))
    b = ag.with_planner(lambda p: p.query(via, goal))
    assert a.feasible and b.feasible
    return np.concatenate([a.cells, b.cells[1:]]), len(a.cells) - 1


def test_replanning_a_multi_task_route_keeps_the_remaining_tasks(bus, model, gardiner_terrain):
    grid = gardiner_terrain.grid
    with AgentProcess(bus, "gardiner", "jackal", cost_model=model, name="delta") as ag, \
            RouteExecutor(ag) as ex:
        route, wp = _detour_route(ag, grid.shape)
        reply = send_route(bus, "gardiner", ag.name, {"cells": route.tolist(), "waypoints": [wp]})
        assert reply["ok"] and ex.waypoints.tolist() == [wp]
        ex.step(0.1 * _total_time_s(ag, route[:wp + 1]))
        idx = ex.position_index
        assert 0 < idx < wp
        r, c = (int(x) for x in route[(idx + wp) // 2])  # block the first leg, before the task
        seq = _update(bus, {"op": "block", "area": _box_lonlat(grid, r, c, 3)})
        assert ag.wait_for_seq(seq, timeout_s=20)
        deadline = time.monotonic() + 10
        while not any(m["event"] == "replanned" for m in ex.events):
            assert time.monotonic() < deadline, [m["event"] for m in ex.events]
            time.sleep(0.05)
        new, new_wp = ex.remaining, ex.waypoints
        task = tuple(int(x) for x in route[wp])
        assert len(new_wp) == 1 and tuple(ex.route[new_wp[0]]) == task  # still visits the task
        here, goal = tuple(new[0]), tuple(int(x) for x in route[-1])
        assert tuple(new[-1]) == goal
        blocked = ag.with_planner(lambda p: p.inputs.blocked.copy())
        assert not blocked[new[:, 0], new[:, 1]].any()
        # the new route is the optimum through the task: here -> task -> goal
        want = sum(ag.with_planner(lambda p, s=s, g=g: p.query(s, g)).cost
                   for s, g in ((here, task), (task, goal)))
        got = ag.with_planner(lambda p: p.path_figures(new))["cost"]
        assert abs(got - want) <= 1e-9 * want
        msg = [m for m in ex.events if m["event"] == "replanned"][-1]
        assert msg["waypoints"] == [int(new_wp[0])]


def test_a_resync_from_a_snapshot_runs_the_same_replan_check(bus, model, gardiner_terrain):
    """A block the executor never saw as a change set (it arrived while the stream had a
    gap) is found after the snapshot resync, and the route is replanned."""
    grid = gardiner_terrain.grid
    with AgentProcess(bus, "gardiner", "jackal", cost_model=model, name="echo") as ag, \
            RouteExecutor(ag) as ex:
        route, wp = _detour_route(ag, grid.shape)
        ex.set_route(route, [wp])
        ag.on_change.remove(ex.on_change)  # live change sets do not reach the executor
        r, c = (int(x) for x in route[wp // 2])
        seq = _update(bus, {"op": "block", "area": _box_lonlat(grid, r, c, 3)})
        assert ag.wait_for_seq(seq, timeout_s=20)
        assert [m["event"] for m in ex.events] == ["route"]  # not replanned yet
        with BusClient(bus, "gardiner", timeout_s=20) as client:
            snap_seq, payload = client.snapshot()
        assert snap_seq >= seq
        ag._reset(snap_seq, payload)  # what the follower does to resync after a gap
        assert [m["event"] for m in ex.events] == ["route", "replanned"]
        new = ex.remaining
        blocked = ag.with_planner(lambda p: p.inputs.blocked.copy())
        assert blocked[route[:, 0], route[:, 1]].any() and not blocked[new[:, 0], new[:, 1]].any()
        assert tuple(ex.route[ex.waypoints[0]]) == tuple(route[wp])


@pytest.mark.parametrize("bad", [b"[]", b'{"cells": [1, 2]}', b'{"goal": [1]}',
                                 b'{"goal": [1, 2], "cells": [[1, 2]]}', b'{"goal": ["a", 2]}',
                                 b'{"route": [[1, 2]]}', b"\xff",
                                 b'{"goal": [1, 2], "waypoints": [1]}',
                                 b'{"cells": [[1, 2]], "waypoints": [[1]]}'])
def test_route_request_refused(bad):
    with pytest.raises(InputError):
        parse_route_request(bad)


# -- a real `hophy agent` process driving a route ----------------------------------------------

ROOT = Path(__file__).resolve().parents[1]


def test_hophy_agent_process_drives_its_route_and_replans_after_a_block(
        catalog_store, served, model, gardiner_terrain, tmp_path):
    import selectors
    import subprocess
    import sys

    from agents.process import AgentClient
    from planner import Planner

    svc, bus, store = served
    grid = gardiner_terrain.grid
    h, w = grid.shape
    route = Planner(str(catalog_store), model, "jackal").query((8, 8), (h - 9, w - 9)).cells
    goal = [int(x) for x in route[-1]]
    route_file = tmp_path / "route.json"
    route_file.write_text(json.dumps({"cells": route.tolist()}))
    events = _Events(bus, "hophy/gardiner/agents/delta/progress")
    proc = subprocess.Popen([sys.executable, "-m", "hophy.cli", "agent", "--connect",
                             bus.connect[0], "--map", "gardiner", "--agent", "jackal", "--name",
                             "delta", "--route", str(route_file), "--sim-rate", "100", "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        assert sel.select(timeout=90), "the agent process did not get ready"
        sel.close()
        ready = json.loads(proc.stdout.readline())
        assert ready["ready"] and ready["executor"] and ready["agent"] == "delta"
        first = events.wait_for("progress", 10)
        assert first["goal"] == goal and first["position_index"] > 0
        # block the last fifth of the route: far enough ahead at 100x
        r, c = (int(x) for x in route[int(0.8 * len(route))])
        seq = _update(bus, {"op": "block", "area": _box_lonlat(grid, r, c, 4)})
        msg = events.wait_for("replanned", 20)
        new = np.asarray(msg["route"])
        assert msg["change_seq"] == seq and msg["blocked_ahead"] > 0
        assert list(new[0]) == msg["cell"] and list(new[-1]) == goal
        with AgentClient(bus, "gardiner", timeout_s=20) as client:
            fresh = client.query("delta", tuple(msg["cell"]), tuple(goal), min_seq=seq,
                                 with_path=False)["path"]
        assert abs(msg["new_remaining_cost"] - fresh["cost"]) <= REL_TOL * fresh["cost"]
        proc.terminate()
        assert proc.wait(timeout=20) == 0
    finally:
        events.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        proc.stdout.close()
        proc.stderr.close()
    # the replacement avoids every blocked cell of the final state (independent planner)
    svc.close()
    blocked = Planner(str(store), model, "jackal").inputs.blocked
    assert blocked[r, c] and not blocked[new[:, 0], new[:, 1]].any()
