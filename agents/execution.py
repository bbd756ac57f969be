"""Route execution for an agent process: follow a route, publish progress, replan on a block.

A :class:`RouteExecutor` attaches to a running :class:`agents.process.AgentProcess`.  It holds
the agent's route (``(n, 2)`` cells on the store grid, e.g. one agent's path of a
:class:`agents.mission.plan.MissionPlan`), advances along it in simulated time with
:meth:`RouteExecutor.step` (each move takes the cost model's ``time_s`` for it), and publishes
JSON events on ``hophy/<map>/agents/<name>/progress``::

    {"event": "progress"|"route"|"replanned"|"no_path"|"arrived", "seq": 12, "agent": "alpha",
     "position_index": 40, "cell": [r, c], "goal": [r, c], "remaining_cells": 88,
     "remaining_m": 231.5, "remaining_cost": 310.2, ...}

``"replanned"`` adds ``change_seq``, ``old_remaining_cost`` (the old route's remaining move
costs after the change, null when a move became infeasible; blocked cells are not priced, so
``blocked_ahead`` counts them), ``new_remaining_cost`` and the new ``route``.  After every
change set the agent applies, the executor checks the cells ahead: when they lie in GSNodes
the change touched and a cell ahead is now blocked or a move ahead is now infeasible, it
replans from the current cell to the goal with the agent's own planner
(:func:`agents.mission.plan.replan_route`) through the task waypoints still ahead and swaps
the remaining route.  Other changes (rain raising costs ahead) keep the route.  After a resync
from a snapshot (a gap in the change stream) the same check runs with every GSNode ahead
counted as touched, since a snapshot does not say what changed.

Routes can be handed to a running executor over the bus on ``.../agents/<name>/route``
(:func:`send_route`): a JSON request ``{"cells": [[r, c], ...]}`` (a path, optionally with
``"waypoints": [i, ...]``, indices of task cells in it that a replanned route keeps) or
``{"goal": [r, c]}`` (planned from the current cell) is answered with ``{"ok": true,
"position_index", "cell", "goal", "remaining_cells", ...}`` or ``{"ok": false, "error",
"message"}``.
"""

from __future__ import annotations

import concurrent.futures
import json
import logging
import math
import threading
import time
from typing import Any

import numpy as np
import zenoh

from hophy_store.bus import BusConfig, BusTimeoutError, Keys, RemoteError
from hophy_store.endpoint import Lifecycle, Reply, WorkerQueryable, decode_json_request, release
from hophy_store.changes import ChangeSet
from hophy_store.errors import HophyError, InputError
from hophy_store.grid import step_dirs

from .mission.plan import replan_route
from .process import AgentProcess

__all__ = ["RouteExecutor", "progress_key", "route_key", "send_route", "parse_route_request",
           "MAX_ROUTE_REQUEST_BYTES"]

logger = logging.getLogger(__name__)

_EVENTS_MAX = 10_000
MAX_ROUTE_REQUEST_BYTES = 4 * 1024 * 1024


def progress_key(process: AgentProcess) -> str:
    """The key an agent process's route progress is published on."""
    return f"{process.keys.root}/agents/{process.name}/progress"


def route_key(map_name: str, name: str) -> str:
    """Queryable of an agent process's executor: new routes (see :func:`send_route`)."""
    return f"{Keys(map_name).root}/agents/{name}/route"


def send_route(bus_config: BusConfig, map_name: str, name: str, request: dict[str, Any], *,
               timeout_s: float = 10.0) -> dict[str, Any]:
    """Hand a route (``{"cells": ...}``) or a goal (``{"goal": [r, c]}``) to the executor of
    agent process ``name``; returns its reply.  Raises :class:`BusTimeoutError` when nothing
    answers and :class:`RemoteError` when the executor refused the request."""
    body = json.dumps(request).encode()
    key = route_key(map_name, name)
    deadline = time.monotonic() + timeout_s
    with bus_config.open_session() as session:
        while time.monotonic() < deadline:  # the queryable may not be matched yet
            left = max(deadline - time.monotonic(), 0.1)
            for reply in session.get(key, payload=body, timeout=left):
                if reply.ok is None:
                    continue
                out = json.loads(reply.ok.payload.to_bytes())
                if not out.get("ok"):
                    raise RemoteError(f"agent {name} refused the route: {out.get('message')}",
                                      str(out.get("error", "")), str(out.get("message", "")))
                return out
            time.sleep(0.1)
    raise BusTimeoutError(f"no route executor answered on {key} within {timeout_s:g} s; is "
                          f"`hophy agent --name {name}` running with a route executor?")


def parse_route_request(data: bytes) -> dict[str, np.ndarray]:
    """``{"cells": (n, 2)}`` (plus ``"waypoints": (k,)`` when given) or ``{"goal": (2,)}``
    int64 arrays from a route request."""
    obj = decode_json_request(data, MAX_ROUTE_REQUEST_BYTES, "route request")
    shapes = ({"cells"}, {"goal"}, {"cells", "waypoints"})
    if not isinstance(obj, dict) or set(obj) not in shapes:
        raise InputError('a route request is {"cells": [[r, c], ...]} (optionally with '
                         '"waypoints": [i, ...]) or {"goal": [r, c]}')
    out: dict[str, np.ndarray] = {}
    for what, value in obj.items():
        try:
            arr = np.asarray(value, dtype=np.int64)
        except (TypeError, ValueError, OverflowError):
            raise InputError(f"route {what} must be integers, got {value!r:.60}") from None
        want = {"goal": "(2,)", "cells": "(n, 2)", "waypoints": "(k,)"}[what]
        ok = {"goal": arr.shape == (2,), "cells": arr.ndim == 2 and arr.shape[1:] == (2,),
              "waypoints": arr.ndim == 1}[what]
        if not ok:
            raise InputError(f"route {what} has shape {arr.shape}; expected {want}")
        out[what] = arr
    return out


def _move_dirs(cells: np.ndarray) -> np.ndarray:
    """Direction indices (into ``DIRS``) of the moves along ``cells``; InputError if a step
    is not an 8-neighbour move."""
    d = np.diff(cells, axis=0)
    if len(d) and (np.abs(d).max() > 1 or (np.abs(d).sum(axis=1) == 0).any()):
        raise InputError("route has a step that is not an 8-neighbour move; pass path cells")
    return step_dirs(d)


def _finite(msg: dict[str, Any]) -> dict[str, Any]:
    """``inf`` costs as JSON null (strict JSON has no infinity)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in msg.items()}


def _check_route(planner: Any, cells: Any) -> np.ndarray:
    arr = np.asarray(cells, dtype=np.int64)
    if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) == 0:
        raise InputError(f"a route must be (n, 2) cells (row, col), got shape {arr.shape}")
    h, w = planner.grid.shape
    if (arr < 0).any() or (arr[:, 0] >= h).any() or (arr[:, 1] >= w).any():
        raise InputError(f"route leaves the {h} x {w} map grid")
    _move_dirs(arr)
    return arr.copy()


def _refusal(exc: BaseException) -> Reply:
    """The reply refusing a route request: ``{"ok": false, "error", "message"}``."""
    return Reply(json.dumps({"ok": False, "error": type(exc).__name__,
                             "message": str(exc)}).encode())


class RouteExecutor(Lifecycle):
    """Drives one agent process along a route and replans it when a block lies ahead.

    Use as a context manager (opens its own Zenoh session for the progress publisher and
    registers on ``process.on_change``).  :meth:`step` is called by the owner (a test, a
    simulation loop); change sets arrive on the follower thread, so the state is locked.
    """

    opens_with = "start"

    def __init__(self, process: AgentProcess) -> None:
        self.process = process
        self.key = progress_key(process)
        #: every event published, oldest first
        self.events: list[dict[str, Any]] = []
        self._lock = threading.RLock()
        self._cells = np.zeros((0, 2), dtype=np.int64)
        self._move_time_s = np.zeros(0)
        self._waypoints = np.zeros(0, dtype=np.int64)  # task cells of the route (indices)
        self._index = 0
        self._elapsed_s = 0.0  # time already spent on the current move
        self._stopped = False  # no path remains
        self._session: zenoh.Session | None = None
        self._publisher: zenoh.Publisher | None = None
        self._queryable: WorkerQueryable | None = None
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._driver: threading.Thread | None = None
        self._halt = threading.Event()
        self._seq = 0

    # -- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        """Open the progress publisher and follow the process's change sets."""
        if self._session is not None:
            return
        self._session = self.process.bus_config.open_session()
        self._publisher = self._session.declare_publisher(
            self.key, reliability=zenoh.Reliability.RELIABLE)
        self._pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix=f"hophy-route-{self.process.name}")
        self._queryable = WorkerQueryable(
            self._session, route_key(self.process.keys.map_name, self.process.name),
            self._serve_route, executor=self._pool, refuse=_refusal,
            shutdown_error=HophyError("the route executor is shutting down"))
        self.process.on_change.append(self.on_change)
        self.process.on_resync.append(self.on_resync)

    def close(self) -> None:
        """Stop driving and following change sets; close the session.  Idempotent."""
        self._halt.set()
        if self._driver is not None:
            self._driver.join()
            self._driver = None
        if self.on_change in self.process.on_change:
            self.process.on_change.remove(self.on_change)
        if self.on_resync in self.process.on_resync:
            self.process.on_resync.remove(self.on_resync)
        self._queryable = release(self._queryable)
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        with self._lock:
            self._publisher = release(self._publisher)
            self._session = release(self._session)

    # -- state ------------------------------------------------------------------------------
    @property
    def route(self) -> np.ndarray:
        """The current route's cells (the remaining part starts at :attr:`position_index`)."""
        with self._lock:
            return self._cells.copy()

    @property
    def position_index(self) -> int:
        with self._lock:
            return self._index

    @property
    def cell(self) -> tuple[int, int]:
        """The cell the agent stands on."""
        with self._lock:
            if len(self._cells) == 0:
                raise InputError("the executor has no route; call set_route first")
            r, c = self._cells[self._index]
            return int(r), int(c)

    @property
    def remaining(self) -> np.ndarray:
        """Cells from the current cell to the goal."""
        with self._lock:
            return self._cells[self._index:].copy()

    @property
    def waypoints(self) -> np.ndarray:
        """Indices into :attr:`route` of the task cells still to visit."""
        with self._lock:
            return self._waypoints[self._waypoints > self._index].copy()

    @property
    def arrived(self) -> bool:
        with self._lock:
            return len(self._cells) > 0 and self._index == len(self._cells) - 1

    @property
    def stopped(self) -> bool:
        """True when a change left no path to the goal."""
        with self._lock:
            return self._stopped

    # -- route ------------------------------------------------------------------------------
    def set_route(self, cells: Any, waypoints: Any = ()) -> None:
        """Take a new route (``(n, 2)`` path cells); the agent starts at its first cell.
        ``waypoints``: indices into ``cells`` of task cells that a replanned route must still
        visit in order (:func:`agents.mission.plan.task_waypoints` of a mission plan)."""
        arr = self.process.with_planner(lambda p: _check_route(p, cells))
        wp = np.asarray(waypoints, dtype=np.int64).reshape(-1)
        if len(wp) and ((wp < 0).any() or (wp >= len(arr)).any() or (np.diff(wp) <= 0).any()):
            raise InputError(f"waypoints must be increasing indices into the route of "
                             f"{len(arr)} cells, got {wp.tolist()[:10]}")
        with self._lock:
            self._replace(arr, 0, wp)
            self._stopped = False
            self._publish("route")

    def route_to(self, goal_rc: tuple[int, int]) -> bool:
        """Plan from the current cell to ``goal_rc`` and take that route; False (and the
        route unchanged) when the planner finds no path."""
        with self._lock:
            start = self.cell

        def plan(p: Any) -> Any:
            return p.query(start, (int(goal_rc[0]), int(goal_rc[1])))

        path = self.process.with_planner(plan)
        if not path.feasible:
            return False
        self.set_route(path.cells)
        return True

    def step(self, dt_s: float) -> int:
        """Advance ``dt_s`` simulated seconds along the route; returns the position index.
        Publishes ``"progress"`` (or ``"arrived"`` on reaching the goal)."""
        if not dt_s >= 0 or not math.isfinite(dt_s):
            raise InputError(f"dt_s must be a finite number of seconds >= 0, got {dt_s!r}")
        with self._lock:
            if len(self._cells) == 0:
                raise InputError("the executor has no route; call set_route first")
            if self._stopped or self.arrived:
                return self._index
            budget = self._elapsed_s + float(dt_s)
            while self._index < len(self._move_time_s):
                t = self._move_time_s[self._index]
                if budget < t:
                    break
                budget -= t
                self._index += 1
            self._elapsed_s = budget if self._index < len(self._move_time_s) else 0.0
            self._publish("arrived" if self.arrived else "progress")
            return self._index

    def drive(self, rate: float = 1.0, interval_s: float = 0.5) -> None:
        """Step in the background: every ``interval_s`` real seconds, ``rate * interval_s``
        simulated seconds (until :meth:`close`).  Idle while there is no route."""
        if not (rate > 0 and interval_s > 0 and math.isfinite(rate * interval_s)):
            raise InputError(f"drive rate and interval must be positive, got {rate}, "
                             f"{interval_s}")
        if self._driver is not None:
            raise InputError("the executor is already driving")
        self._halt.clear()

        def loop() -> None:
            while not self._halt.wait(interval_s):
                with self._lock:
                    has_route = len(self._cells) > 0
                if has_route:
                    try:
                        self.step(rate * interval_s)
                    except HophyError as exc:  # keep driving; the next step may succeed
                        logger.warning("step of %s failed: %s", self.process.name, exc)

        self._driver = threading.Thread(target=loop, daemon=True,
                                        name=f"hophy-drive-{self.process.name}")
        self._driver.start()

    # -- routes over the bus (Zenoh thread, then the pool) -------------------------------------
    def _serve_route(self, request: bytes) -> bytes:
        """A route request -> the JSON reply (pool thread; a failure becomes :func:`_refusal`)."""
        req = parse_route_request(request)
        if "cells" in req:
            self.set_route(req["cells"], req.get("waypoints", ()))
        elif not self.route_to((int(req["goal"][0]), int(req["goal"][1]))):
            raise InputError(f"no path from {self.cell} to {req['goal'].tolist()}")
        with self._lock:
            reply = {"ok": True, "agent": self.process.name, **self._figures()}
        return json.dumps(_finite(reply)).encode()

    # -- change sets (follower thread) ----------------------------------------------------------
    def on_change(self, cs: ChangeSet) -> None:
        """Replan the remaining route if ``cs`` blocks it (called after the planner applied
        ``cs``)."""
        self._check_ahead(cs.seq, cs.affected_nodes())

    def on_resync(self, seq: int) -> None:
        """After the process reloaded a snapshot (a gap in the change stream): the same check
        as :meth:`on_change`, with every GSNode ahead counted as touched."""
        self._check_ahead(seq, None)

    def _check_ahead(self, seq: int, touched: np.ndarray | None) -> None:
        with self._lock:
            if len(self._cells) == 0 or self._stopped or self.arrived:
                return
            cells, index, wp = self._cells, self._index, self._waypoints
            outcome = self.process.with_planner(
                lambda p: self._replan(p, cells, index, wp, touched))
            if outcome is None:
                return
            new_cells, new_wp, old_cost, n_blocked, new_cost = outcome
            old = {"change_seq": seq, "old_remaining_cost": old_cost,
                   "blocked_ahead": n_blocked}
            if len(new_cells) == 0:
                self._stopped = True
                self._publish("no_path", **old)
                return
            self._replace(new_cells, 0, new_wp)
            self._publish("replanned", **old, new_remaining_cost=new_cost)

    @staticmethod
    def _replan(planner: Any, cells: np.ndarray, index: int, waypoints: np.ndarray,
                touched: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray, float, int, float] | None:
        """``(new_cells, new_waypoints, old_cost, n_blocked_ahead, new_cost)`` if the state
        blocks the route ahead, else None.  ``touched``: the GSNodes a change set affected
        (None: all of them).  Runs holding the planner, which is at the new state."""
        ahead = cells[index:]
        if touched is not None:
            nodes = np.unique(planner.snapshot.hierarchy.node_of_cell[ahead[:, 0], ahead[:, 1]])
            if not np.isin(nodes, touched).any():
                return None
        old_cost = planner.path_figures(ahead)["cost"]
        n_blocked = int(planner.inputs.blocked[ahead[:, 0], ahead[:, 1]].sum())
        if n_blocked == 0 and math.isfinite(old_cost):
            return None  # touched, but still passable: keep the route
        new, new_wp = replan_route(planner, cells, index, waypoints)
        new_cost = planner.path_figures(new)["cost"] if len(new) else math.inf
        return new, new_wp, old_cost, n_blocked, new_cost

    # -- helpers ----------------------------------------------------------------------------
    def _replace(self, cells: np.ndarray, index: int, waypoints: np.ndarray) -> None:
        def times(p: Any) -> np.ndarray:
            dirs = _move_dirs(cells)
            if len(dirs) == 0:
                return np.zeros(0)
            terms = p.model.move_terms(p.inputs, p.agent, cells[:-1, 0], cells[:-1, 1], dirs)
            return np.asarray(terms.time_s, dtype=np.float64)

        self._cells = cells
        self._waypoints = np.asarray(waypoints, dtype=np.int64)
        self._move_time_s = self.process.with_planner(times)
        self._index = index
        self._elapsed_s = 0.0

    def _figures(self) -> dict[str, Any]:
        rest = self._cells[self._index:]
        figs = self.process.with_planner(lambda p: p.path_figures(rest))
        r, c = rest[0]
        g = self._cells[-1]
        return {"position_index": self._index, "cell": [int(r), int(c)],
                "goal": [int(g[0]), int(g[1])], "remaining_cells": int(len(rest)),
                "remaining_m": figs["length_m"], "remaining_cost": figs["cost"],
                "remaining_time_s": figs["time_s"]}

    def _publish(self, event: str, **extra: Any) -> None:
        self._seq += 1
        msg = {"event": event, "seq": self._seq, "agent": self.process.name,
               "planner_seq": self.process.seq, **self._figures(), **extra}
        if event in ("replanned", "route"):
            msg["route"] = self._cells[self._index:].tolist()
            msg["waypoints"] = (self._waypoints[self._waypoints >= self._index]
                                - self._index).tolist()
        if len(self.events) < _EVENTS_MAX:
            self.events.append(msg)
        if self._publisher is not None:
            try:
                self._publisher.put(json.dumps(_finite(msg)).encode())
            except zenoh.ZError as exc:  # session closing
                logger.debug("progress not sent: %s", exc)
