"""What the operator view shows and does: a store file read-only, or a running service.

:class:`FileSource` reads a store file: the map and its state at start, routes planned in
this process (as ``hophy query`` does), SQL on the file; it refuses operator actions.
:class:`BusSource` follows a store service over Zenoh (a :class:`BusFollower` for the
snapshot and every change set, subscriptions to the agents' status and progress keys, a
watch on the heartbeat), sends updates and SQL to the service and route queries to the agent
processes.  Both publish what happens to an :class:`Events` hub that the live feed reads.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents.render import ChangeHighlight, MapLayers, display_stride
from hophy_store.errors import InputError, NotFoundError, ReadOnlyError, StoreError

__all__ = ["Events", "Source", "FileSource", "BusSource", "layers_of", "highlight_of",
           "SQL_MAX_ROWS", "SQL_TIMEOUT_S"]

logger = logging.getLogger(__name__)

#: Row and time limits of the SQL box (those of ``hophy serve``'s SQL endpoint).
SQL_MAX_ROWS = 10_000
SQL_TIMEOUT_S = 10.0
_RECENT_CHANGES = 50
_QUEUE_MAX = 2000


# -- the live feed hub -----------------------------------------------------------------------

class Events:
    """Fan-out of live-feed messages ``(type, data)`` from any thread to asyncio queues.

    Keeps what a page opened later needs first: the latest status and progress of each agent
    (and the last progress event that carried a route), the recent change sets and the bus
    state; :meth:`replay` returns them in that order.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: list[tuple[asyncio.AbstractEventLoop, asyncio.Queue]] = []
        self.status: dict[str, dict[str, Any]] = {}
        self.progress: dict[str, dict[str, Any]] = {}
        self.routes: dict[str, dict[str, Any]] = {}
        self.changes: collections.deque[dict[str, Any]] = collections.deque(maxlen=_RECENT_CHANGES)
        self.bus: dict[str, Any] | None = None
        self.closed = False

    def publish(self, kind: str, data: dict[str, Any]) -> None:
        """Remember ``data`` where a late page needs it and send it to every open feed."""
        with self._lock:
            if kind == "status":
                self.status[str(data.get("agent"))] = data
            elif kind == "progress":
                name = str(data.get("agent"))
                self.progress[name] = data
                if "route" in data:
                    self.routes[name] = data
            elif kind == "change":
                self.changes.append(data)
            elif kind == "bus":
                self.bus = data
            subs = list(self._subs)
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(_offer, q, (kind, data))
            except RuntimeError:  # that loop has closed
                self.unsubscribe(q)

    def replay(self) -> list[tuple[str, dict[str, Any]]]:
        """Messages that bring a new page up to date."""
        with self._lock:
            out: list[tuple[str, dict[str, Any]]] = []
            if self.bus is not None:
                out.append(("bus", self.bus))
            out += [("status", s) for s in self.status.values()]
            names = set(self.routes) | set(self.progress)
            for name in sorted(names):
                if name in self.routes:
                    out.append(("progress", self.routes[name]))
                if name in self.progress and self.progress[name] is not self.routes.get(name):
                    out.append(("progress", self.progress[name]))
            out += [("change", c) for c in self.changes]
            return out

    def subscribe(self) -> asyncio.Queue:
        """A queue of the messages from now on (call from the event loop that reads it)."""
        q: asyncio.Queue = asyncio.Queue(maxsize=_QUEUE_MAX)
        with self._lock:
            self._subs.append((asyncio.get_running_loop(), q))
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        with self._lock:
            self._subs = [(lp, x) for lp, x in self._subs if x is not q]

    def close(self) -> None:
        """Tell every open feed to end."""
        self.closed = True
        self.publish("closing", {})


def _offer(q: asyncio.Queue, msg: tuple[str, dict[str, Any]]) -> None:
    try:
        q.put_nowait(msg)
    except asyncio.QueueFull:  # a page that stopped reading: it reloads its state on reconnect
        pass


# -- helpers ------------------------------------------------------------------------------------

def layers_of(snap: Any) -> MapLayers:
    """The picture rasters of a ``hophy_store.snapshot.Snapshot``."""
    t, h = snap.terrain, snap.hierarchy
    return MapLayers(grid=t.grid, elevation_m=t.elevation_m, landcover=t.landcover,
                     grade_pct=t.grade_pct, valid=t.valid, node_of_cell=h.node_of_cell,
                     node_coarse=h.node_coarse, map_name=snap.map_name)


def highlight_of(cs: Any) -> ChangeHighlight:
    """What a change set (``hophy_store.changes.ChangeSet``) touched, as ``render`` draws it."""
    nodes = np.unique(np.asarray(cs.nodes.ids["node_id"], dtype=np.int64)).astype(np.int32)
    ids, _old, new = cs.nodes.part("feasible")
    closed = np.unique(np.asarray(ids, dtype=np.int64)[np.asarray(new) == 0]).astype(np.int32)
    cells = np.unique(np.asarray(cs.cells.ids["cell_id"], dtype=np.int64))
    attrs = tuple(sorted({str(a) for a, _ in cs.nodes.groups()}))
    return ChangeHighlight(seq=int(cs.seq), operator=str(cs.operator), kind=str(cs.kind),
                           node_ids=nodes, closed_node_ids=closed, cell_ids=cells,
                           attributes=attrs)


def change_message(summary: dict[str, Any], highlight: ChangeHighlight, layers: MapLayers,
                   applied_at: str = "") -> dict[str, Any]:
    """The live feed's ``change`` message: the summary, and the cell box it touched."""
    box = None
    if highlight.cell_ids.size:
        r, c = np.divmod(highlight.cell_ids, layers.grid.width)
        box = [int(c.min()), int(r.min()), int(c.max()) + 1, int(r.max()) + 1]
    elif highlight.node_ids.size:
        mask = np.isin(layers.node_of_cell, highlight.node_ids)
        rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
        if rows.size:
            box = [int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1]
    from hophy_store.service import json_value

    return {"seq": int(summary["seq"]), "operator": str(summary.get("operator", "")),
            "kind": str(summary.get("kind", "")), "summary": json_value(summary),
            "applied_at": applied_at, "box": box, "image": f"/api/change/{int(summary['seq'])}.png"}


# -- sources ------------------------------------------------------------------------------------

class Source:
    """What :mod:`hophy.web.app` needs of a map (see the two implementations)."""

    mode = "none"
    writable = False

    def __init__(self) -> None:
        self.events = Events()
        self.version = 0  # bumped when the map's rasters change (a new snapshot)
        self._layers: MapLayers | None = None
        self._lock = threading.RLock()
        self._vehicles: list[str] = []
        self._seq = 0
        self._blocked = np.zeros(0, dtype=np.int64)

    # -- state ------------------------------------------------------------------------------
    @property
    def layers(self) -> MapLayers:
        if self._layers is None:
            raise StoreError("the map is not loaded yet")
        return self._layers

    @property
    def seq(self) -> int:
        return self._seq

    def blocked(self) -> tuple[int, np.ndarray]:
        """(seq, sorted blocked cell ids) now."""
        with self._lock:
            return self._seq, self._blocked

    def vehicles(self) -> list[str]:
        """Agent (vehicle) names in the store."""
        return list(self._vehicles)

    def route_agents(self) -> list[str]:
        """Names a route may be asked of."""
        return self.vehicles()

    def info(self) -> dict[str, Any]:
        """What the page needs to draw the map and fill its menus."""
        from hophy_store.grid import to_lonlat
        from planner.methods import METHODS

        g = self.layers.grid
        n = 16
        cols = np.linspace(0, g.width, n + 1)
        rows = np.linspace(0, g.height, n + 1)
        cc, rr = np.meshgrid(cols, rows)
        a, b, c, d, e, f = g.transform
        x, y = a * cc + b * rr + c, d * cc + e * rr + f
        ll = to_lonlat(g.crs, np.stack([x.ravel(), y.ravel()], axis=1))
        return {"map": self.layers.map_name, "mode": self.mode, "writable": self.writable,
                "seq": self.seq, "width": g.width, "height": g.height,
                "cell_size_m": g.cell_size_m, "crs": str(g.crs),
                "stride": display_stride(g.shape),
                "lonlat_lattice": {"n": n, "lon": ll[:, 0].round(7).tolist(),
                                   "lat": ll[:, 1].round(7).tolist()},
                "vehicles": self.vehicles(), "agents": self.route_agents(),
                "methods": list(METHODS), "sql_max_rows": SQL_MAX_ROWS,
                "sql_timeout_s": SQL_TIMEOUT_S, "version": self.version}

    def area_geojson(self, cells: Any) -> dict[str, Any]:
        """A GeoJSON Polygon in lon/lat from vertices ``[[x, y], ...]`` in cell coordinates
        (x = column, y = row; cell corners at integers, as the page draws them)."""
        from hophy_store.grid import to_lonlat

        if not isinstance(cells, list) or not 3 <= len(cells) <= 1000:
            raise InputError("area_cells must be a list of 3 to 1000 [x, y] vertices "
                             "(column, row); draw at least three points")
        try:
            pts = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
        except (TypeError, ValueError):
            raise InputError("area_cells must hold [x, y] pairs of numbers") from None
        if pts.shape[0] != len(cells) or not np.isfinite(pts).all():
            raise InputError("area_cells must hold [x, y] pairs of finite numbers")
        g = self.layers.grid
        a, b, c, d, e, f = g.transform
        x, y = a * pts[:, 0] + b * pts[:, 1] + c, d * pts[:, 0] + e * pts[:, 1] + f
        ll = to_lonlat(g.crs, np.stack([x, y], axis=1))
        ring = [[float(lon), float(lat)] for lon, lat in ll]
        return {"type": "Polygon", "coordinates": [ring + [ring[0]]]}

    def request_of(self, body: Any) -> dict[str, Any]:
        """An update request of the service's schema from the page's: ``area_cells`` (a
        polygon in cell coordinates) becomes ``area`` (GeoJSON in lon/lat)."""
        from hophy_store.service import parse_update_request

        if not isinstance(body, dict):
            raise InputError('an action is a JSON object such as {"op": "block", '
                             '"area_cells": [[x, y], ...]}')
        req = dict(body)
        if "area_cells" in req:
            if "area" in req:
                raise InputError("give area_cells or area, not both")
            req["area"] = self.area_geojson(req.pop("area_cells"))
        parse_update_request(req)  # refused here, before it reaches the service
        return req

    # -- to implement --------------------------------------------------------------------------
    def open(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def route(self, start_rc: tuple[float, float], goal_rc: tuple[float, float], agent: str,
              method: str, min_seq: int = 0) -> dict[str, Any]:  # pragma: no cover
        raise NotImplementedError

    def sql(self, query: str) -> dict[str, Any]:  # pragma: no cover - interface
        raise NotImplementedError

    def update(self, body: Any) -> dict[str, Any]:  # pragma: no cover - interface
        raise NotImplementedError

    def highlight(self, seq: int) -> ChangeHighlight:  # pragma: no cover - interface
        raise NotImplementedError

    def mission_source(self) -> Any:  # pragma: no cover - interface
        raise NotImplementedError

    def drive(self, plan: dict[str, Any]) -> dict[str, Any]:
        """Hand a mission plan's routes to running route executors (bus only)."""
        raise ReadOnlyError("driving a mission needs agent processes: open this view with "
                            "`hophy web STORE --connect ENDPOINT` on a running `hophy serve`, "
                            "with `hophy agent ... --executor` for each robot")

    def __enter__(self) -> "Source":
        self.open()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _sql_body(query: str) -> bytes:
    if not isinstance(query, str):
        raise InputError('SQL must be a string: send {"sql": "SELECT …"}')
    return json.dumps({"sql": query, "max_rows": SQL_MAX_ROWS,
                       "timeout_s": SQL_TIMEOUT_S}).encode()


class FileSource(Source):
    """A store file, read-only.  The map, its state and the recent changelog are read at
    :meth:`open` and the file is closed again (so ``hophy serve`` or ``hophy update`` can
    still open it); SQL and change highlights open it read-only for each request.  Routes are
    planned here with the planner ``hophy query`` uses (one per agent, made on first use)."""

    mode = "file"
    writable = False

    def __init__(self, store_path: str | Path) -> None:
        super().__init__()
        self.store_path = Path(store_path)
        self._runners: dict[str, Any] = {}
        self._runner_locks: dict[str, threading.Lock] = collections.defaultdict(threading.Lock)

    def open(self) -> None:
        """Read the map, its state and the recent changelog; the file is closed again."""
        from hophy_store.snapshot import from_store
        from hophy_store.store import open_store

        if not self.store_path.is_file():
            raise StoreError(f"store {self.store_path} does not exist; build one with "
                             f"`hophy build --map gardiner --store {self.store_path}`")
        with open_store(self.store_path) as s:
            snap = from_store(s)
            log = s.sql("SELECT seq, operator, kind, applied_at, n_nodes, n_edges, n_cells, "
                        "elapsed_ms FROM changelog WHERE seq > 0 ORDER BY seq DESC LIMIT ?",
                        [_RECENT_CHANGES]).to_pylist()
        self._layers = layers_of(snap)
        self._seq = int(snap.seq)
        self._blocked = snap.blocked_cell_ids
        self._vehicles = [a.name for a in snap.agents]
        for r in reversed(log):
            summary = {"seq": r["seq"], "operator": r["operator"], "kind": r["kind"],
                       "nodes": r["n_nodes"], "edges": r["n_edges"], "cells": r["n_cells"],
                       "elapsed_ms": r["elapsed_ms"]}
            self.events.changes.append({"seq": int(r["seq"]), "operator": str(r["operator"]),
                                        "kind": str(r["kind"]), "summary": summary,
                                        "applied_at": str(r["applied_at"]), "box": None,
                                        "image": f"/api/change/{int(r['seq'])}.png"})

    def close(self) -> None:
        """End the live feeds and close the planners."""
        self.events.close()
        for runner in self._runners.values():
            runner.planner.close()
        self._runners.clear()

    def _runner(self, agent: str) -> Any:
        from planner import Planner
        from planner.methods import MethodRunner

        from agents.costmodel import MLPCostModel

        if agent not in self._vehicles:
            raise NotFoundError(f"agent {agent!r} is not in {self.store_path}; known agents: "
                                f"{self._vehicles}")
        r = self._runners.get(agent)
        if r is None:
            r = MethodRunner(Planner(str(self.store_path), MLPCostModel(), agent))
            self._runners[agent] = r
        return r

    def route(self, start_rc: tuple[float, float], goal_rc: tuple[float, float], agent: str,
              method: str, min_seq: int = 0) -> dict[str, Any]:
        """``Path.to_dict()`` of the query, as ``hophy query STORE --json`` prints it."""
        with self._runner_locks[agent]:
            path = self._runner(agent).query(method, start_rc, goal_rc, crs="cell")
        return path.to_dict(with_path=True)

    def sql(self, query: str) -> dict[str, Any]:
        """One read-only SELECT on the file, under the service's refusals and limits."""
        from hophy_store.service import sql_reply
        from hophy_store.store import open_store

        body = _sql_body(query)
        with open_store(self.store_path) as s:
            s.con.execute("SET enable_external_access = false")  # no file reads from SQL
            return json.loads(sql_reply(s, body, max_rows=SQL_MAX_ROWS, timeout_s=SQL_TIMEOUT_S))

    def update(self, body: Any) -> dict[str, Any]:
        """Refused: a file is shown read-only (``ReadOnlyError`` saying what to run)."""
        raise ReadOnlyError(
            f"{self.store_path} is shown read-only: operator actions go through a store "
            f"service. Start one with `hophy serve {self.store_path} --listen "
            f"tcp/127.0.0.1:7447` and open this view with `hophy web {self.store_path} "
            "--connect tcp/127.0.0.1:7447`")

    def highlight(self, seq: int) -> ChangeHighlight:
        """What change set ``seq`` touched, from the file's change rows."""
        from agents.render import change_highlight
        from hophy_store.store import open_store

        with open_store(self.store_path) as s:
            return change_highlight(s, seq)

    def mission_source(self) -> Any:
        """The store path (missions plan on the file as ``hophy mission`` does)."""
        return str(self.store_path)


class BusSource(Source):
    """A store service followed over the bus (``hophy web STORE --connect ENDPOINT``).

    ``bus_config`` is a :class:`hophy_store.bus_config.BusConfig`; ``store`` names the served
    store or map (asked of the service unless ``map_name`` is given).  The bus is "lost" when
    neither a heartbeat nor a change set arrived for ``lost_after_s``, and "back" at the next.
    """

    mode = "bus"
    writable = True

    def __init__(self, bus_config: Any, store: str | None, *, map_name: str | None = None,
                 timeout_s: float = 10.0, lost_after_s: float = 3.5) -> None:
        super().__init__()
        self.bus_config = bus_config
        self.store = store
        self.map_name = map_name
        self.timeout_s = float(timeout_s)
        self.lost_after_s = float(lost_after_s)
        self._snap: Any = None
        self._highlights: collections.OrderedDict[int, ChangeHighlight] = collections.OrderedDict()
        self._follower: Any = None
        self._client: Any = None
        self._agents: Any = None
        self._session: Any = None
        self._subs: list[Any] = []
        self._stop = threading.Event()
        self._watch: threading.Thread | None = None
        self._client_lock = threading.Lock()
        self.connected = True

    # -- lifecycle ------------------------------------------------------------------------------
    def open(self) -> None:
        """Find the map, follow it from a snapshot, open the clients and subscriptions.

        Raises ``StoreError`` / ``BusTimeoutError`` naming the endpoint when no service
        answers."""
        from hophy_store.bus import BusClient, BusFollower, Keys
        from hophy_store.service import resolve_map

        from agents.process import AgentClient

        if self.map_name is None:
            self.map_name = resolve_map(self.bus_config, self.store, timeout_s=self.timeout_s)
        try:
            self._follower = BusFollower(self.bus_config, self.map_name, self._apply,
                                         self._reset, start_timeout_s=self.timeout_s)
            self._follower.start()
            self._client = BusClient(self.bus_config, self.map_name, timeout_s=self.timeout_s)
            self._client.open()
            self._agents = AgentClient(self.bus_config, self.map_name, timeout_s=30.0)
            self._agents.__enter__()
            self._session = self.bus_config.open_session()
            keys = Keys(self.map_name)
            self._subs.append(self._session.declare_subscriber(keys.all_agent_status,
                                                               self._on_status))
            self._subs.append(self._session.declare_subscriber(f"{keys.root}/agents/*/progress",
                                                               self._on_progress))
            self._watch = threading.Thread(target=self._watch_loop, daemon=True,
                                           name="hophy-web-bus-watch")
            self._watch.start()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """End the live feeds, undeclare the subscriptions, close every session.  Idempotent."""
        self._stop.set()
        self.events.close()
        if self._watch is not None:
            self._watch.join(timeout=5)
            self._watch = None
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing already
                pass
        self._subs = []
        if self._session is not None:
            self._session.close()
            self._session = None
        if self._agents is not None:
            self._agents.close()
            self._agents = None
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._follower is not None:
            self._follower.close()
            self._follower = None

    # -- follower callbacks (its thread) ------------------------------------------------------
    def _reset(self, seq: int, payload: bytes) -> None:
        from hophy_store.snapshot import Snapshot

        snap = Snapshot.from_bytes(payload)
        with self._lock:
            self._snap = snap
            self._layers = layers_of(snap)
            self._blocked = snap.blocked_cell_ids
            self._state = snap.state
            self._vehicles = [a.name for a in snap.agents]
            self.version += 1
            self._seq = int(snap.seq)  # last, as in _apply
        self.events.publish("snapshot", {"seq": int(seq), "version": self.version})

    def _apply(self, seq: int, payload: bytes) -> None:
        from hophy_store.changes import ChangeSet

        cs = ChangeSet.from_bytes(payload)
        with self._lock:
            self._state, self._blocked = cs.apply_to_state(self._state, self._blocked,
                                                           check=False)
            sel = cs.cells.where("landcover")
            if sel.any():  # a relabel: the land-cover picture changes too
                from dataclasses import replace

                lc = self.layers.landcover.copy()
                lc.reshape(-1)[cs.cells.ids["cell_id"][sel]] = cs.cells.new[sel].astype(lc.dtype)
                self._layers = replace(self.layers, landcover=lc)
                self.version += 1
            hl = highlight_of(cs)
            self._highlights[hl.seq] = hl
            while len(self._highlights) > _RECENT_CHANGES:
                self._highlights.popitem(last=False)
            layers = self.layers
            self._seq = int(cs.seq)  # last: a reader of the new seq sees its layers' version
        msg = change_message(cs.summary(), hl, layers, cs.applied_at)
        msg["version"] = self.version
        self.events.publish("change", msg)

    # -- subscriptions (Zenoh's threads) -------------------------------------------------------
    def _on_status(self, sample: Any) -> None:
        from hophy_store.bus import FrameError, FrameKind, decode_frame

        try:
            frame = decode_frame(sample.payload.to_bytes(), expect=FrameKind.AGENT_STATUS)
            st = json.loads(frame.payload)
        except (FrameError, ValueError):
            return
        if isinstance(st, dict) and isinstance(st.get("agent"), str):
            st["received_at"] = time.time()
            self.events.publish("status", st)

    def _on_progress(self, sample: Any) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if isinstance(msg, dict) and isinstance(msg.get("agent"), str):
            self.events.publish("progress", msg)

    def _watch_loop(self) -> None:
        last_activity, last_t = -1, time.monotonic()
        while not self._stop.wait(0.25):
            follower = self._follower
            if follower is None:
                return
            st = follower.stats()
            activity = st.heartbeats + st.applied + st.snapshots
            now = time.monotonic()
            error = follower.error
            if activity != last_activity and error is None:
                last_activity, last_t = activity, now
                if not self.connected:
                    self.connected = True
                    self.events.publish("bus", {
                        "connected": True, "seq": self.seq,
                        "message": f"the store service is back; the map is at seq {self.seq}"})
            elif self.connected and (error is not None or now - last_t > self.lost_after_s):
                self.connected = False
                why = (f"the follower stopped: {error}" if error is not None else
                       f"no heartbeat from the store service for {now - last_t:.0f} s")
                self.events.publish("bus", {
                    "connected": False, "seq": self.seq,
                    "message": f"bus connection lost ({why}) via {self.bus_config.describe()}; "
                               "the map shows seq " f"{self.seq} until it is back"})

    # -- requests -------------------------------------------------------------------------------
    def route_agents(self) -> list[str]:
        """The agent processes heard on the bus (their status), else the store's agents."""
        live = sorted(self.events.status)
        return live or self.vehicles()

    def info(self) -> dict[str, Any]:
        out = super().info()
        out["connected"] = self.connected
        out["bus"] = self.bus_config.describe()
        return out

    def route(self, start_rc: tuple[float, float], goal_rc: tuple[float, float], agent: str,
              method: str, min_seq: int = 0) -> dict[str, Any]:
        """Ask the agent process ``agent``; the object ``hophy query --connect --json``
        prints (``Path.to_dict()`` with the agent's ``seq`` and ``process``).  The agent
        first applies every change set this view has seen (or ``min_seq``)."""
        r = self._agents.query(agent, start_rc, goal_rc, crs="cell", method=method,
                               min_seq=max(int(min_seq), self.seq), wait_s=10.0)
        return {**r["path"], "seq": r["seq"], "process": r["agent"]}

    def sql(self, query: str) -> dict[str, Any]:
        """One read-only SELECT through the service (its refusals and limits)."""
        body = _sql_body(query)
        with self._client_lock:
            return json.loads(self._client.sql(body))

    def update(self, body: Any) -> dict[str, Any]:
        """Send one update through the service; its change set summary."""
        req = self.request_of(body)
        with self._client_lock:
            out = json.loads(self._client.update(json.dumps(req).encode()))
        return {**out, "via": "service", "map": self.map_name}

    def drive(self, plan: dict[str, Any]) -> dict[str, Any]:
        """Send each mission agent's route (with its task waypoints) to a distinct agent
        process of its vehicle type heard on the bus, in name order; its executor starts
        driving it.  Returns ``{"sent": [...], "refused": [...]}``, one entry per agent."""
        from hophy_store.bus import BusTimeoutError, RemoteError

        from agents.execution import send_route

        free: dict[str, list[str]] = collections.defaultdict(list)
        for name, st in sorted(self.events.status.items()):
            free[str(st.get("vehicle"))].append(name)
        sent, refused = [], []
        for a, path, wp in zip(plan["agents"], plan["paths_rc"], plan["waypoints"]):
            if not free[a["type"]]:
                refused.append({"agent": a["name"], "message":
                                f"no agent process of type {a['type']} is free on the bus; "
                                f"start `hophy agent --connect ENDPOINT --map {self.map_name} "
                                f"--agent {a['type']} --name NAME --executor`"})
                continue
            name = free[a["type"]].pop(0)
            try:
                reply = send_route(self.bus_config, self.map_name, name,
                                   {"cells": path, "waypoints": wp}, timeout_s=self.timeout_s)
            except (BusTimeoutError, RemoteError) as exc:
                refused.append({"agent": a["name"], "process": name, "message": str(exc)})
                continue
            sent.append({"agent": a["name"], "process": name,
                         "remaining_cells": reply.get("remaining_cells"),
                         "remaining_m": reply.get("remaining_m")})
        return {"sent": sent, "refused": refused}

    def highlight(self, seq: int) -> ChangeHighlight:
        """What change set ``seq`` touched (one of the recent ones followed)."""
        with self._lock:
            hl = self._highlights.get(int(seq))
        if hl is None:
            raise NotFoundError(f"change set {seq} is not among the last {_RECENT_CHANGES} "
                                "this view has followed")
        return hl

    def mission_source(self) -> Any:
        """The followed state as a snapshot at the current seq (node state and blocked cells
        brought forward from the last snapshot by the change sets applied since)."""
        from dataclasses import replace

        with self._lock:
            if self._snap is None:
                raise StoreError("no snapshot of the map yet")
            return replace(self._snap, seq=self._seq, state=self._state,
                           blocked_cell_ids=self._blocked)
