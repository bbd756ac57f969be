"""Agent processes: a planner that follows a map's store service over Zenoh and answers queries.

:class:`AgentProcess` is a :class:`~hophy_store.bus.BusFollower` whose ``reset`` builds a
:class:`~planner.Planner` from the service's snapshot and whose ``apply`` hands each change set,
strictly in sequence, to ``Planner.apply``.  It serves path queries on
``hophy/<map>/agents/<name>/query`` and publishes its status on ``.../status`` after every
change and every ``status_interval_s``.  Missions (routes, progress, replanning when a change
touches the GSNodes ahead) attach through :attr:`AgentProcess.on_change`.

:class:`AgentClient` sends path queries to running agents; :class:`StatusWatcher` follows their
status.  Query request (JSON)::

    {"start": [x, y], "goal": [x, y], "crs": "cell"|"map"|"lonlat", "method": "hophy",
     "time_limit_s": 5.0, "min_seq": 12, "with_path": true}

``method`` is any name of ``planner.methods.METHODS`` (hophy, the astar oracle, or a
baseline, whose structure the process builds on first use and keeps for its planner).

``min_seq`` makes the agent wait (up to ``wait_s``, default 10 s) until it has applied that
change set, so a caller can read its own update.  The reply is ``{"seq", "agent", "path"}`` with
``path = Path.to_dict()``; with ``crs="cell"`` points are ``(row, col)``.
"""

from __future__ import annotations

import concurrent.futures
import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path as FilePath
from typing import Any, Callable

import zenoh

from hophy_store.bus import (BusClient, BusConfig, BusFollower, BusTimeoutError, Frame,
                             FrameError, FrameKind, Keys, declare_framed_queryable, decode_frame,
                             encode_frame, validate_name)
from hophy_store.endpoint import (Lifecycle, WorkerQueryable, decode_json_request, release,
                                  run_until_stopped)
from hophy_store.changes import ChangeSet
from hophy_store.derived import LayerCache, read_layer_cache
from hophy_store.errors import HophyError, InputError
from hophy_store.malloc import release_free_memory
from hophy_store.service import info_key, snapshot_request
from hophy_store.snapshot import Snapshot
from planner import Planner
from planner.methods import MethodRunner, get_method
from planner.planner import PlannerConfig
from planner.search import Landmarks

__all__ = ["AgentProcess", "AgentClient", "StatusWatcher", "parse_query_request",
           "MAX_QUERY_REQUEST_BYTES"]

logger = logging.getLogger(__name__)

MAX_QUERY_REQUEST_BYTES = 64 * 1024
#: Path queries waiting or running at once; more are refused at once ("busy"), never dropped.
MAX_PENDING_QUERIES = 64
_QUERY_KEYS = {"start", "goal", "crs", "method", "time_limit_s", "min_seq", "wait_s", "with_path"}
_HISTORY_MAX = 100_000


# -- query requests ------------------------------------------------------------------------------

@dataclass(frozen=True)
class QueryRequest:
    """A validated path query sent to an agent."""

    start: tuple[float, float]
    goal: tuple[float, float]
    crs: str = "cell"
    method: str = "hophy"
    time_limit_s: float | None = None
    min_seq: int = 0
    wait_s: float = 10.0
    with_path: bool = True

    def to_json(self) -> bytes:
        return json.dumps({"start": list(self.start), "goal": list(self.goal), "crs": self.crs,
                           "method": self.method, "time_limit_s": self.time_limit_s,
                           "min_seq": self.min_seq, "wait_s": self.wait_s,
                           "with_path": self.with_path}).encode()


def _point(v: Any, what: str) -> tuple[float, float]:
    def number(x: Any) -> bool:
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

    if not isinstance(v, (list, tuple)) or len(v) != 2 or not all(number(x) for x in v):
        raise InputError(f"query {what} must be a pair of finite numbers, got {v!r:.60}")
    return float(v[0]), float(v[1])


def parse_query_request(data: bytes) -> QueryRequest:
    """Decode and validate a query request; raises :class:`InputError` naming the problem."""
    obj = decode_json_request(data, MAX_QUERY_REQUEST_BYTES, "query request")
    if not isinstance(obj, dict):
        raise InputError("query request must be a JSON object with start and goal")
    unknown = sorted(set(obj) - _QUERY_KEYS)
    if unknown:
        raise InputError(f"unknown key(s) {unknown} in query request; "
                         f"allowed: {sorted(_QUERY_KEYS)}")
    crs, method = obj.get("crs", "cell"), obj.get("method", "hophy")
    if crs not in ("cell", "map", "lonlat"):
        raise InputError(f"query crs must be cell, map or lonlat, got {crs!r:.40}")
    if not isinstance(method, str):
        raise InputError(f"query method must be a string, got {method!r:.40}")
    get_method(method)  # InputError naming the registered methods
    limit = obj.get("time_limit_s")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, (int, float))
                              or not limit > 0):
        raise InputError(f"time_limit_s must be a positive number, got {limit!r:.40}")
    min_seq, wait_s = obj.get("min_seq", 0), obj.get("wait_s", 10.0)
    if isinstance(min_seq, bool) or not isinstance(min_seq, int) or min_seq < 0:
        raise InputError(f"min_seq must be an integer >= 0, got {min_seq!r:.40}")
    if isinstance(wait_s, bool) or not isinstance(wait_s, (int, float)) or not 0 <= wait_s <= 300:
        raise InputError(f"wait_s must be a number of seconds in [0, 300], got {wait_s!r:.40}")
    with_path = obj.get("with_path", True)
    if not isinstance(with_path, bool):
        raise InputError(f"with_path must be true or false, got {with_path!r:.40}")
    return QueryRequest(_point(obj.get("start"), "start"), _point(obj.get("goal"), "goal"), crs,
                        method, None if limit is None else float(limit), min_seq, float(wait_s),
                        with_path)


# -- the agent process -----------------------------------------------------------------------------

#: How long an agent starting up waits for the service to say where its store is, before its
#: first snapshot (it then maps the store's layer cache instead of receiving the cell layers).
LAYER_CACHE_WAIT_S = 1.0


class AgentProcess(Lifecycle):
    """A planner for ``agent_name`` on ``map_name`` that follows the store service.

    ``name`` (default ``agent_name``) names the process on the bus, so two processes can
    plan for the same vehicle.  ``tables`` is a store path whose landmark tables and cost bank
    (``hophy prepare``) this process may read; by default (``find_tables``) the service's own
    store file when this machine can read it.  They are used when made for this build of the
    map (the landmark tables only while no relabel has been committed); without them queries
    run on the octile bound and score tiles as they need them, still exact.  Past
    ``max_pending_queries`` queries waiting, more are refused at once with a ``BusyError``
    reply.  ``cost_model`` defaults to
    :class:`agents.costmodel.MLPCostModel`.  ``drop_filter`` is the follower's test hook.
    Use as a context manager; :meth:`run_forever` serves until SIGINT/SIGTERM.

    Queries run one at a time and hold the planner while they search, so a change set that
    arrives meanwhile is applied right after the query (never under it); a new snapshot's
    planner is built beside the old one, which keeps answering until the swap.
    """

    opens_with = "start"

    def __init__(self, bus_config: BusConfig, map_name: str, agent_name: str, *,
                 tables: str | os.PathLike | None = None, find_tables: bool = True,
                 cost_model: Any = None,
                 planner_config: PlannerConfig | None = None, status_interval_s: float = 1.0,
                 drop_filter: Callable[[int], bool] | None = None,
                 start_timeout_s: float = 30.0, request_timeout_s: float = 10.0,
                 name: str | None = None,
                 max_pending_queries: int = MAX_PENDING_QUERIES) -> None:
        self.bus_config = bus_config
        self.keys = Keys(map_name)
        self.agent_name = validate_name("agent", agent_name)
        #: the process's name on the bus (its query and status keys); default: the agent's
        self.name = validate_name("agent", name or agent_name)
        self.tables = None if tables is None else str(tables)
        self.max_pending_queries = int(max_pending_queries)
        self.find_tables = bool(find_tables)
        self._model = cost_model
        self.planner_config = planner_config
        self.status_interval_s = float(status_interval_s)
        self.on_change: list[Callable[[ChangeSet], None]] = []
        #: called with the seq after a snapshot replaced the planner (a resync after a gap,
        #: or the first load): listeners must re-check their state, nothing says what changed
        self.on_resync: list[Callable[[int], None]] = []
        #: ("reset", seq) and ("apply", seq) in the order they happened.
        self.history: list[tuple[str, int]] = []
        self.planner: Planner | None = None
        self._methods: MethodRunner | None = None  # answers queries; made for self.planner
        self.queries = 0
        #: change sets applied and snapshots loaded by this planner; ``in_order`` stays True
        #: while every apply was the seq right after the last apply or snapshot
        self.applies = 0
        self.resets = 0
        self.in_order = True
        self.last_update_ms = 0.0
        self.reset_seq: int | None = None  # seq of the last snapshot loaded
        self.snapshot_bytes = 0  # size of the last snapshot loaded
        self._layers: LayerCache | None = None  # the layer cache snapshots may leave layers to
        self._cond = threading.Condition()
        self._status_lock = threading.Lock()
        self._stop = threading.Event()
        # (stamp key, dry tables, rain tables by level) last loaded
        self._landmarks: tuple[tuple, Landmarks | None, dict[str, Landmarks]] | None = None
        # the follower has a session of its own; only the endpoint session listens (two
        # sessions cannot bind one endpoint)
        self._follower = BusFollower(replace(bus_config, listen=()), map_name, self._apply,
                                     self._reset,
                                     drop_filter=drop_filter, start_timeout_s=start_timeout_s,
                                     request_timeout_s=request_timeout_s)
        self._session: zenoh.Session | None = None
        self._queryable: WorkerQueryable | None = None
        self._publisher: zenoh.Publisher | None = None
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._status_thread: threading.Thread | None = None

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the endpoint session, load the first snapshot, serve queries and status."""
        if self._session is not None:
            return
        self._stop.clear()
        if self._model is None:
            from .costmodel import MLPCostModel

            self._model = MLPCostModel()
        self._session = self.bus_config.open_session()
        try:
            self._publisher = self._session.declare_publisher(
                self.keys.agent_status(self.name), reliability=zenoh.Reliability.RELIABLE)
            self._find_layer_cache()
            self._follower.start()
            self._executor = concurrent.futures.ThreadPoolExecutor(
                max_workers=1, thread_name_prefix=f"hophy-agent-{self.name}")
            self._queryable = declare_framed_queryable(
                self._session, self.keys.agent_query(self.name), FrameKind.AGENT_QUERY_REQUEST,
                self._serve_query, executor=self._executor, closing=self._stop,
                shutdown_error=InputError("the agent process is shutting down"),
                max_request_bytes=MAX_QUERY_REQUEST_BYTES,
                max_pending=self.max_pending_queries)
            self._status_thread = threading.Thread(target=self._status_loop, daemon=True,
                                                   name=f"hophy-status-{self.name}")
            self._status_thread.start()
            self.publish_status()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Undeclare everything and close both sessions.  Idempotent."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._status_thread is not None:
            self._status_thread.join()
            self._status_thread = None
        self._queryable = release(self._queryable)
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        self._follower.close()
        if self.planner is not None:
            self.planner.close()
        with self._status_lock:
            self._publisher = release(self._publisher)
        self._session = release(self._session)

    def run_forever(self, *, ready: Callable[[], None] | None = None) -> None:
        """Serve until SIGINT/SIGTERM (main thread) or :meth:`stop`; then close cleanly."""
        self.start()
        try:
            run_until_stopped(self._stop, ready=ready, check=self._raise_follower_error)
        finally:
            self.close()

    def _raise_follower_error(self) -> None:
        if self._follower.error is not None:
            raise self._follower.error

    def stop(self) -> None:
        """Make :meth:`run_forever` return."""
        self._stop.set()

    # -- state -------------------------------------------------------------------------------
    @property
    def seq(self) -> int | None:
        """The change-set seq the planner answers for (None before the first snapshot)."""
        p = self.planner
        return None if p is None else p.seq

    def stats(self) -> dict[str, Any]:
        """Status fields: seq, the newest seq heard of (``head_seq``; more than ``seq`` while
        catching up), seconds since the service was last heard (``silent_s``: growing when
        cut off), queries answered, last update ms, follower counters, and the wall-clock
        ``time`` the status was made."""
        fs = self._follower.stats()
        silent = self._follower.silent_s
        return {"agent": self.name, "vehicle": self.agent_name, "map": self.keys.map_name,
                "seq": self.seq, "reset_seq": self.reset_seq,
                "head_seq": max(self._follower.head_seq, self.seq or 0),
                "silent_s": None if silent is None else round(silent, 3),
                "time": time.time(),
                "queries": self.queries, "last_update_ms": round(self.last_update_ms, 3),
                "applied": self.applies, "snapshots": self.resets, "in_order": self.in_order,
                "gaps": fs.gaps,
                "changelog_fetches": fs.changelog_fetches, "duplicates": fs.duplicates,
                "dropped": fs.dropped, "landmarks": bool(self.planner and self.planner.landmarks),
                "landmark_contexts": self.planner.landmark_contexts if self.planner else 0,
                "landmark_level": self.planner.landmark_level if self.planner else None,
                "context_landmarks": (self.planner.context_set.n_landmarks
                                      if self.planner and self.planner.context_set is not None
                                      else 0),
                "context_landmark_count": (self.planner.context_landmark_count
                                           if self.planner else 0),
                "context_error": self.planner.context_error if self.planner else "",
                "background": bool(self.planner and self.planner.background_running),
                # the context landmarks and tables put in use since the last change, in order
                "context_stages": ([[kind, n, round(t, 3)] for kind, n, t
                                    in self.planner.context_stages] if self.planner else []),
                "cost_bank": bool(self.planner and self.planner.costs.bank is not None),
                "snapshot_bytes": self.snapshot_bytes,
                "layers_mapped": self._layers is not None, "pid": os.getpid()}

    def wait_for_seq(self, seq: int, timeout_s: float) -> bool:
        """Block until the planner has applied ``seq``; False on timeout."""
        return self._follower.wait_for_seq(seq, timeout_s)

    def with_planner(self, fn: Callable[[Planner], Any]) -> Any:
        """Run ``fn(planner)`` holding the planner (no change set or query runs meanwhile);
        raises :class:`InputError` before the first snapshot."""
        with self._cond:
            if self.planner is None:
                raise InputError(f"agent {self.name} has no snapshot yet; start it first")
            return fn(self.planner)

    def publish_status(self) -> None:
        """Publish the status now (also done after every change and periodically)."""
        st = self.stats()
        frame = encode_frame(FrameKind.AGENT_STATUS, st["seq"] or 0, json.dumps(st).encode())
        with self._status_lock:
            if self._publisher is not None:
                try:
                    self._publisher.put(frame)
                except zenoh.ZError as exc:  # session closing
                    logger.debug("status not sent: %s", exc)

    def _status_loop(self) -> None:
        while not self._stop.wait(self.status_interval_s):
            self.publish_status()

    # -- follower callbacks (follower thread) ---------------------------------------------------
    def _find_layer_cache(self, info: dict[str, Any] | None = None) -> None:
        """Map the layer cache beside the service's store when this machine can read it, and
        ask for snapshots without the cell layers it holds (the service sends them whole
        when its cache is not for its store as it is now).  Without ``info`` the service is
        asked for it, briefly: one that is not up yet sends its first snapshot whole."""
        if not self._tables_wanted():
            return
        if info is None:
            info = self._service_info(LAYER_CACHE_WAIT_S, quiet=True)
        path = self._tables_path(info)
        cache = read_layer_cache(path) if path is not None else None
        if cache is not None:
            self._layers = cache
            self._follower.snapshot_request = snapshot_request(cache.stamp)

    def _reset(self, seq: int, payload: bytes) -> None:
        t0 = time.perf_counter()
        snap = Snapshot.from_bytes(payload, layers=self._layers)
        self.snapshot_bytes = len(payload)
        if snap.seq != seq:
            raise InputError(f"snapshot says seq {snap.seq} but arrived as {seq}")
        info = self._service_info() if self._tables_wanted() else None
        if self._layers is None:
            self._find_layer_cache(info)  # for the snapshots of later resyncs
        landmarks, rain = self._landmarks_for(snap, info)
        planner = Planner(snap, self._model, self.agent_name, self.planner_config,
                          landmarks=landmarks, cost_bank=self._bank_for(snap, info),
                          rain_landmarks=rain)
        with self._cond:
            replaced, self.planner = self.planner, planner
            self._methods = None  # its baselines go with the replaced planner
            self.reset_seq = seq
            self.resets += 1
            self._record("reset", seq)
            self.last_update_ms = 1000.0 * (time.perf_counter() - t0)
            self._cond.notify_all()
        if replaced is not None:
            replaced.close()  # its search worker thread; no query can hold it any more
        release_free_memory()  # the snapshot's decoding and the build's temporaries
        self.publish_status()
        for callback in list(self.on_resync):
            try:
                callback(seq)
            except Exception:  # noqa: BLE001 - a mission hook must not stop the follower
                logger.exception("on_resync callback failed for snapshot %d", seq)

    def _apply(self, seq: int, payload: bytes) -> None:
        t0 = time.perf_counter()
        cs = ChangeSet.from_bytes(payload)
        if cs.seq != seq:
            raise InputError(f"change set says seq {cs.seq} but arrived as {seq}")
        with self._cond:
            assert self.planner is not None
            if seq != self.planner.seq + 1:
                self.in_order = False
            self.planner.apply(cs, restore_tiles=False)
            self.applies += 1
            self._record("apply", seq)
            self.last_update_ms = 1000.0 * (time.perf_counter() - t0)
            self._cond.notify_all()
        self.publish_status()
        with self._cond:  # after the status: tile copies need not delay the new seq's report
            if self.planner is not None and self.planner.seq == seq:
                self.planner.restore_tiles()
        for callback in list(self.on_change):
            try:
                callback(cs)
            except Exception:  # noqa: BLE001 - a mission hook must not stop the follower
                logger.exception("on_change callback failed for change set %d", cs.seq)

    def _record(self, what: str, seq: int) -> None:
        if len(self.history) < _HISTORY_MAX:
            self.history.append((what, seq))

    def _tables_wanted(self) -> bool:
        return self.tables is not None or self.find_tables

    def _tables_path(self, info: dict[str, Any] | None) -> str | None:
        """Where this agent reads landmark tables and the cost bank: ``tables`` if given,
        else the service's own store file when this machine can read it (a service on the
        same host or a shared disk; the stamps check it is the same build)."""
        if self.tables is not None:
            return self.tables
        path = (info or {}).get("store") if self.find_tables else None
        if path and FilePath(path).is_file():
            return str(path)
        return None

    def _bank_for(self, snap: Snapshot, info: dict[str, Any] | None) -> Any:
        """The cost bank beside the tables' store for this agent and build, or None."""
        path = self._tables_path(info)
        if path is None or info is None:
            return None
        from planner.costbank import CostBank
        from planner.costcache import TILE

        bank = CostBank.open(path, self.agent_name, self._stamp(snap, info), snap.grid.shape,
                             TILE)
        if bank is None:
            logger.info("no cost bank for %s beside %s; tiles are scored as queries need them "
                        "(run `hophy prepare`)", self.agent_name, path)
        return bank

    def _stamp(self, snap: Snapshot, info: dict[str, Any]) -> dict[str, object]:
        """The build this process's tables and bank must have been made for: the service's
        store build and this process's cost model."""
        from planner.landmarks import build_stamp

        return build_stamp(snap.map_name, info.get("built_at"), snap.grid.shape,
                           self._model.fingerprint(snap.agent(self.agent_name)))

    def _landmarks_for(self, snap: Snapshot, info: dict[str, Any] | None
                       ) -> tuple[Landmarks | None, Callable[[], dict[str, Landmarks]]]:
        """The sidecar tables for this agent if they fit this map and no relabel happened:
        the dry ones (None without) and a function returning the rain tables found beside
        the store by level (``hophy build`` writes them last: levels missing are looked for
        again at each call, those found are kept)."""
        path = self._tables_path(info)
        if path is None:
            return None, dict
        if info is None or int(info.get("relabels", 1)) > 0:
            return None, dict  # tables made on as-built costs may overestimate after a relabel
        stamp = self._stamp(snap, info)
        key = tuple(json.dumps(stamp, sort_keys=True))
        if self._landmarks is None or self._landmarks[0] != key:
            from planner.landmarks import load_landmarks, rain_tables_loader

            lm = load_landmarks(path, self.agent_name, stamp)
            if lm is None:
                logger.warning("no landmark tables for %s beside %s; queries use the octile "
                               "bound (run `hophy prepare`)", self.agent_name, path)
            self._landmarks = (key, lm, rain_tables_loader(path, self.agent_name, stamp)
                               if lm is not None else dict)
        return self._landmarks[1], self._landmarks[2]

    def _service_info(self, timeout_s: float = 5.0, *, quiet: bool = False
                      ) -> dict[str, Any] | None:
        assert self._session is not None
        deadline = time.monotonic() + timeout_s
        body = encode_frame(FrameKind.SQL_REQUEST, 0, b"")
        while time.monotonic() < deadline:
            for reply in self._session.get(info_key(self.keys.map_name), payload=body,
                                           timeout=min(2.0, timeout_s)):
                if reply.ok is not None:
                    try:
                        frame = decode_frame(reply.ok.payload.to_bytes(),
                                             expect=FrameKind.SQL_REPLY)
                        return json.loads(frame.payload)
                    except (FrameError, ValueError):
                        return None
            time.sleep(0.05)
        if not quiet:
            logger.warning("the store service did not describe itself; running without landmarks")
        return None

    # -- queries ------------------------------------------------------------------------------
    def _serve_query(self, request: Frame) -> bytes:
        """A path query frame -> its reply frame (executor thread; errors become ERROR replies)."""
        reply = self.answer(parse_query_request(request.payload))
        return encode_frame(FrameKind.AGENT_QUERY_REPLY, request.seq, json.dumps(reply).encode())

    def answer(self, req: QueryRequest) -> dict[str, Any]:
        """Plan ``req`` on the current state (after waiting for ``req.min_seq``)."""
        deadline = time.monotonic() + req.wait_s
        with self._cond:
            while self.planner is None or self.planner.seq < req.min_seq:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set():
                    raise HophyError(f"agent {self.name} is at seq {self.seq}, not yet at "
                                     f"{req.min_seq} after {req.wait_s:g} s")
                self._cond.wait(remaining)
            if self._methods is None or self._methods.planner is not self.planner:
                self._methods = MethodRunner(self.planner)  # baselines follow the planner
            path = self._methods.query(req.method, req.start, req.goal, crs=req.crs,
                                       time_limit_s=req.time_limit_s)
            self.queries += 1
            seq = self.planner.seq
        return {"seq": seq, "agent": self.name, "path": path.to_dict(with_path=req.with_path)}


# -- clients -----------------------------------------------------------------------------------

class AgentClient:
    """Send path queries to agent processes of one map (``hophy query --connect``)."""

    def __init__(self, bus_config: BusConfig, map_name: str, *, timeout_s: float = 30.0) -> None:
        self._client = BusClient(bus_config, map_name, timeout_s=timeout_s)
        self.keys = Keys(map_name)

    def __enter__(self) -> "AgentClient":
        self._client.open()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._client.close()

    def query(self, agent: str, start: Any, goal: Any, *, crs: str = "cell",
              method: str = "hophy", time_limit_s: float | None = None, min_seq: int = 0,
              wait_s: float = 10.0, with_path: bool = True) -> dict[str, Any]:
        """Ask ``agent``'s process; returns ``{"seq", "agent", "path"}``.

        Raises ``BusTimeoutError`` when no such agent runs, ``RemoteError`` when it refuses.
        """
        req = QueryRequest(_point(list(start), "start"), _point(list(goal), "goal"), crs, method,
                           time_limit_s, int(min_seq), float(wait_s), bool(with_path))
        key = self.keys.agent_query(agent)
        try:
            frame = self._client.request(key, FrameKind.AGENT_QUERY_REQUEST,
                                         FrameKind.AGENT_QUERY_REPLY, req.to_json(),
                                         idempotent=True)
        except BusTimeoutError:
            raise BusTimeoutError(
                f"no agent process {agent!r} answered on {key} within {self._client.timeout_s:g} s "
                f"via {self._client.config.describe()}: start `hophy agent --connect ENDPOINT "
                f"--map {self.keys.map_name} --agent {agent}`, or check the names") from None
        return json.loads(frame.payload)


class StatusWatcher(Lifecycle):
    """Keep the latest status of every agent of a map; wait for one to reach a seq."""

    def __init__(self, bus_config: BusConfig, map_name: str) -> None:
        self.bus_config = bus_config
        self.keys = Keys(map_name)
        self.latest: dict[str, dict[str, Any]] = {}
        #: (monotonic time received, agent, seq) of every status seen
        self.events: list[tuple[float, str, int]] = []
        #: every status seen, in arrival order (the most recent 100,000)
        self.history: list[dict[str, Any]] = []
        self._cond = threading.Condition()
        self._session: zenoh.Session | None = None
        self._sub: zenoh.Subscriber | None = None

    def open(self) -> None:
        """Open the session and subscribe to every agent's status (done by ``with``)."""
        self._session = self.bus_config.open_session()
        try:
            self._sub = self._session.declare_subscriber(self.keys.all_agent_status, self._on)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self._sub = release(self._sub)
        self._session = release(self._session)

    def _on(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter()
        try:
            frame = decode_frame(sample.payload.to_bytes(), expect=FrameKind.AGENT_STATUS)
            st = json.loads(frame.payload)
        except (FrameError, ValueError):
            return
        with self._cond:
            self.latest[str(st.get("agent"))] = st
            self.events.append((t, str(st.get("agent")), int(st.get("seq") or 0)))
            self.history.append(st)
            if len(self.history) > _HISTORY_MAX:
                del self.history[: len(self.history) - _HISTORY_MAX]
            self._cond.notify_all()

    def wait_for(self, agents: list[str], seq: int, timeout_s: float) -> dict[str, float]:
        """Block until each agent reported ``seq`` or later; their arrival times (perf_counter).

        Raises ``TimeoutError`` naming the agents that did not get there."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                seen: dict[str, float] = {}
                for t, a, s in self.events:
                    if a in agents and s >= seq and a not in seen:
                        seen[a] = t
                if len(seen) == len(agents):
                    return seen
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    late = {a: self.latest.get(a, {}).get("seq") for a in agents if a not in seen}
                    raise TimeoutError(f"agents {late} did not reach seq {seq} in {timeout_s:g} s")
                self._cond.wait(min(remaining, 0.5))
