"""The store service: the one process that writes a map's DuckDB file, serving it over Zenoh.

``StoreService(store_path, bus_config)`` opens the store for writing, builds an
:class:`~hophy_store.updates.Updater` and a :class:`~hophy_store.bus.BusServer` whose handlers
answer

- ``hophy/<map>/snapshot``  — the full state at the current seq (encoded once per seq),
- ``hophy/<map>/changelog`` — change sets after a seq (from the store's change tables),
- ``hophy/<map>/update``    — typed JSON update requests (:func:`parse_update_request`),
- ``hophy/<map>/sql``       — one read-only SELECT with row and time limits,
- ``hophy/<map>/info``      — what is served: map, store path, seq, build time (JSON).

Every handler and every update runs on the server's single worker thread: an update commits
and is published there, so no snapshot is answered between a commit and its publication, and
nothing uncommitted is ever published.  The DuckDB connection runs with external access
disabled (no file reads from SQL).  A lock file beside the store (``<store>.serve.lock``) makes
a second service on the same file fail at once with a clear message.
"""

from __future__ import annotations

import concurrent.futures
import fcntl
import json
import logging
import math
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from .bus import BusClient, BusServer, Frame, FrameKind, Keys, encode_frame, validate_name
from .bus_config import BusConfig
from .changes import ChangeSet
from .endpoint import Lifecycle, decode_json_request, run_until_stopped
from .errors import InputError, StoreError
from .snapshot import from_store
from .sqlworker import DEFAULT_SQL_MEMORY_MB, SqlWorker, json_value
from .sqlworker import sql_reply as encode_sql_reply
from .store import Store, open_store
from .updates import Block, Clear, Operator, Rain, Relabel, SetAgentFeasibility, Updater

__all__ = ["StoreService", "apply_request", "parse_update_request", "parse_sql_request", "info_key",
           "sql_reply", "json_value",
           "find_services", "resolve_map",
           "MAX_UPDATE_REQUEST_BYTES", "MAX_SQL_REQUEST_BYTES", "MAX_SQL_REPLY_BYTES",
           "MAX_SQL_PENDING"]

logger = logging.getLogger(__name__)

#: Ceiling on one update request (JSON with an optional GeoJSON area).
MAX_UPDATE_REQUEST_BYTES = 1024 * 1024
#: Ceiling on one SQL request.
MAX_SQL_REQUEST_BYTES = 64 * 1024
#: Ceiling on the result of one SQL request (Arrow bytes, checked before it is encoded).
MAX_SQL_REPLY_BYTES = 64 * 1024 * 1024
#: SQL requests waiting or running at once; more are refused at once with a BusyError reply.
MAX_SQL_PENDING = 32
#: Most change sets one changelog reply carries; older followers load a snapshot instead.
MAX_CHANGELOG_ENTRIES = 2000

_MAX_LIST = 100_000  # node ids in one request
_MAX_WITHIN = 16
_MAX_KEY_CHARS = 128


def info_key(map_name: str) -> str:
    """``hophy/<map>/info``: queryable describing the service (framed like SQL replies)."""
    return f"{Keys(map_name).root}/info"


# -- update requests ---------------------------------------------------------------------------

_AREA = "area"
#: Allowed keys per operator (besides "op"), with their checkers.
_SCHEMA: dict[str, dict[str, str]] = {
    "rain": {"level": "level", "area": "area", "within": "within"},
    "block": {"area": "area", "min_cells": "count", "min_fraction": "fraction"},
    "clear": {"what": "what", "area": "area", "min_cells": "count", "min_fraction": "fraction"},
    "agent": {"agent": "name", "feasible": "bool", "nodes": "nodes", "area": "area",
              "within": "within"},
    "relabel": {"landcover": "landcover", "nodes": "nodes", "area": "area", "within": "within"},
}
_REQUIRED = {"rain": ("level",), "block": ("area",), "clear": (), "agent": ("agent", "feasible"),
             "relabel": ("landcover",)}


def _fail(msg: str) -> InputError:
    return InputError(f"update request refused: {msg}")


def _check_value(op: str, key: str, kind: str, v: Any) -> Any:
    where = f"{op}.{key}"
    if kind in ("level", "what", "name"):
        if not isinstance(v, str) or not v or len(v) > 64:
            raise _fail(f"{where} must be a short string, got {type(v).__name__}")
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            raise _fail(f"{where} must be true or false, got {v!r:.40}")
        return v
    if kind == "count":
        if isinstance(v, bool) or not isinstance(v, int):
            raise _fail(f"{where} must be an integer, got {v!r:.40}")
        return v
    if kind == "fraction":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise _fail(f"{where} must be a number, got {v!r:.40}")
        return float(v)
    if kind == "landcover":
        if isinstance(v, bool) or not isinstance(v, (str, int)):
            raise _fail(f"{where} must be a class name or code, got {v!r:.40}")
        return v
    if kind == "nodes":
        if not isinstance(v, list) or len(v) > _MAX_LIST or not all(
                isinstance(x, int) and not isinstance(x, bool) for x in v):
            raise _fail(f"{where} must be a list of at most {_MAX_LIST} integer GSNode ids")
        return v
    if kind == "within":
        if not isinstance(v, list) or len(v) > _MAX_WITHIN or not all(
                isinstance(x, str) and 0 < len(x) <= _MAX_KEY_CHARS for x in v):
            raise _fail(f"{where} must be a list of at most {_MAX_WITHIN} hyperedge keys "
                        f"(strings up to {_MAX_KEY_CHARS} characters)")
        return tuple(v)
    if kind == "area":
        if v is None:
            return None
        if not isinstance(v, dict):
            raise _fail(f"{where} must be a GeoJSON object in lon/lat, got {type(v).__name__}")
        return v
    raise AssertionError(kind)


def parse_update_request(data: bytes | str | dict, *,
                         max_bytes: int = MAX_UPDATE_REQUEST_BYTES) -> Operator:
    """Decode a typed update request into an operator, refusing anything off-schema.

    A request is a JSON object ``{"op": "rain"|"block"|"clear"|"agent"|"relabel", …}`` with
    exactly the keys that operator takes (``rain``: level, area, within; ``block``: area,
    min_cells, min_fraction; ``clear``: what, area, min_cells, min_fraction; ``agent``: agent,
    feasible, nodes, area, within; ``relabel``: landcover, nodes, area, within).  Areas are
    GeoJSON geometries (or Features) in lon/lat.  Unknown keys or operators, wrong types,
    payloads over ``max_bytes`` and values the operator rejects raise :class:`InputError`.
    Nothing in a request is evaluated or pasted into SQL.
    """
    if isinstance(data, dict):
        obj = data
    else:
        raw = data.encode() if isinstance(data, str) else bytes(data)
        if len(raw) > max_bytes:
            raise _fail(f"{len(raw)} bytes is over the limit of {max_bytes} bytes; send a "
                        "simpler area polygon")
        try:
            obj = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise _fail(f"not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise _fail(f"expected a JSON object, got {type(obj).__name__}")
    op = obj.get("op")
    if not isinstance(op, str) or op not in _SCHEMA:
        raise _fail(f"'op' must be one of {sorted(_SCHEMA)}, got {op!r:.40}")
    schema = _SCHEMA[op]
    unknown = sorted(set(obj) - set(schema) - {"op"})
    if unknown:
        raise _fail(f"unknown key(s) {unknown} for op {op!r}; allowed: {sorted(schema)}")
    missing = [k for k in _REQUIRED[op] if obj.get(k) is None]
    if missing:
        raise _fail(f"op {op!r} needs {missing}")
    kw = {k: _check_value(op, k, schema[k], v) for k, v in obj.items() if k != "op"}
    kw = {k: v for k, v in kw.items() if v is not None}
    cls: Callable[..., Operator] = {"rain": Rain, "block": Block, "clear": Clear,
                                    "agent": SetAgentFeasibility, "relabel": Relabel}[op]
    try:
        return cls(**kw)
    except InputError as exc:
        raise _fail(str(exc)) from None


def parse_sql_request(data: bytes, *, max_bytes: int = MAX_SQL_REQUEST_BYTES,
                      max_rows: int = 10_000, timeout_s: float = 10.0) -> tuple[str, int, float]:
    """``{"sql": "SELECT …", "max_rows": n, "timeout_s": t}`` -> (sql, rows, seconds).

    The client may lower the service's row and time limits, never raise them.
    """
    obj = decode_json_request(data, max_bytes, "SQL request", 'send {"sql": "SELECT …"}')
    if not isinstance(obj, dict) or not isinstance(obj.get("sql"), str):
        raise InputError("SQL request must be a JSON object with a string 'sql'")
    unknown = sorted(set(obj) - {"sql", "max_rows", "timeout_s"})
    if unknown:
        raise InputError(f"unknown key(s) {unknown} in SQL request; "
                         "allowed: sql, max_rows, timeout_s")
    rows, secs = obj.get("max_rows", max_rows), obj.get("timeout_s", timeout_s)
    if isinstance(rows, bool) or not isinstance(rows, int) or rows < 1:
        raise InputError(f"max_rows must be a positive integer, got {rows!r:.40}")
    if isinstance(secs, bool) or not isinstance(secs, (int, float)) or not (secs > 0):
        raise InputError(f"timeout_s must be a positive number, got {secs!r:.40}")
    return obj["sql"], min(rows, max_rows), min(float(secs), timeout_s)


# -- SQL store copies ----------------------------------------------------------------------------

def _remove_stale_replicas() -> None:
    """Delete the SQL store copies of services that died without closing (SIGKILL): their
    folders in the temp directory carry the pid."""
    root = Path(tempfile.gettempdir())
    for d in root.glob("hophy-sql-*-*"):
        pid = d.name.split("-")[2]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(d, ignore_errors=True)
        except PermissionError:
            pass


def sql_reply(store: Store, request: bytes, *, max_rows: int = 10_000,
              timeout_s: float = 10.0) -> bytes:
    """Answer one SQL request (:func:`parse_sql_request`) on an open store, in this process:
    the JSON reply ``{"columns": [...], "rows": [[...], ...]}`` the service sends, under the
    same refusals and row, time and byte limits (:data:`MAX_SQL_REPLY_BYTES`; the service
    itself runs requests in its SQL worker process, under a memory budget)."""
    query, rows, secs = parse_sql_request(request, max_rows=max_rows, timeout_s=timeout_s)
    tab = store.sql(query, max_rows=rows, timeout_s=secs, max_bytes=MAX_SQL_REPLY_BYTES)
    return encode_sql_reply(tab, MAX_SQL_REPLY_BYTES)


# -- the lock file -------------------------------------------------------------------------------

class _ServeLock:
    """An exclusive ``flock`` on ``<store>.serve.lock`` held while the service runs."""

    def __init__(self, store_path: Path) -> None:
        self.store_path = store_path
        self.path = store_path.with_name(store_path.name + ".serve.lock")
        self._fd: int | None = None

    def acquire(self) -> None:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreError(f"cannot create the lock file {self.path}: {exc.strerror}; the "
                             "store's folder must be writable to serve it") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.read(fd, 64).decode(errors="replace").strip()
            os.close(fd)
            who = f" (pid {other})" if other else ""
            raise StoreError(f"store {self.store_path} is already "
                             f"served by another process{who}; use `--connect ENDPOINT` to work "
                             "through it, or stop it first") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


# -- the service -----------------------------------------------------------------------------------

class StoreService(Lifecycle):
    """Serve one store file over the bus (see the module docstring).  Use as a context manager.

    ``map_name`` overrides the key prefix (default: the store's map name).  ``sql_max_rows``
    and ``sql_timeout_s`` cap every SQL request; ``sql_memory_mb`` is the memory one SQL
    request may take: SQL runs in a child process capped at that much address space
    (:class:`~hophy_store.sqlworker.SqlWorker`), on a copy of the store at the current seq,
    off the worker thread, so updates go on meanwhile.  ``max_update_bytes`` caps update
    requests; ``max_changelog_entries`` is the longest changelog reply (a follower further
    behind loads a snapshot); past ``sql_max_pending`` SQL requests waiting, more are refused
    at once ("busy", a ``BusyError`` reply), never dropped.
    Raises :class:`StoreError` when another process serves or writes the file.
    """

    def __init__(self, store_path: str | os.PathLike, bus_config: BusConfig, *,
                 map_name: str | None = None, sql_max_rows: int = 10_000,
                 sql_timeout_s: float = 10.0, sql_memory_mb: int = DEFAULT_SQL_MEMORY_MB,
                 max_update_bytes: int = MAX_UPDATE_REQUEST_BYTES,
                 heartbeat_s: float = 1.0,
                 max_changelog_entries: int = MAX_CHANGELOG_ENTRIES,
                 sql_max_pending: int = MAX_SQL_PENDING) -> None:
        self.store_path = Path(store_path)
        self.bus_config = bus_config
        self._map_name = None if map_name is None else validate_name("map", map_name)
        self.sql_max_rows = int(sql_max_rows)
        self.sql_timeout_s = float(sql_timeout_s)
        self.sql_memory_mb = int(sql_memory_mb)
        self.sql_max_pending = int(sql_max_pending)
        self._sql_worker = SqlWorker(self.sql_memory_mb)  # checks the budget
        self._sql_executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._replica_dir: str | None = None
        self._replica: tuple[int, str] | None = None
        self.max_update_bytes = int(max_update_bytes)
        self.heartbeat_s = float(heartbeat_s)
        if isinstance(max_changelog_entries, bool) or not isinstance(max_changelog_entries, int) \
                or max_changelog_entries < 1:
            raise InputError(f"max_changelog_entries must be a positive integer, got "
                             f"{max_changelog_entries!r}")
        self.max_changelog_entries = max_changelog_entries
        self.store: Store | None = None
        self.updater: Updater | None = None
        self.server: BusServer | None = None
        self._lock = _ServeLock(self.store_path)
        self._snapshot: tuple[int, bool, bytes] | None = None  # seq, without layers, bytes
        self._stop = threading.Event()
        self.updates_applied = 0
        #: apply (SQL + commit), encode and publish times of the last update, in ms
        self.last_update_timing: dict[str, float] = {}

    # -- lifecycle ------------------------------------------------------------------------------
    @property
    def map_name(self) -> str:
        if self._map_name is None:
            raise StoreError("StoreService is not open")
        return self._map_name

    def open(self) -> None:
        """Lock, open the store for writing, start serving."""
        if self.server is not None:
            return
        if not self.store_path.exists():
            raise StoreError(f"store {self.store_path} does not exist; build one with "
                             f"`hophy build --map gardiner --store {self.store_path}`")
        self._lock.acquire()
        try:
            self.store = self._open_store()
            # file reads from SQL stay off for the service's lifetime (cannot be re-enabled)
            self.store.con.execute("SET enable_external_access = false")
            self.updater = Updater(self.store)
            if self._map_name is None:
                self._map_name = validate_name("map", self.store.map_name)
            self.server = BusServer(
                self.bus_config, self._map_name, head_seq=self.store.seq(),
                changelog=self._changelog, snapshot=self._snapshot_bytes,
                update=self._update, heartbeat_s=self.heartbeat_s,
                max_request_bytes=max(self.max_update_bytes, MAX_SQL_REQUEST_BYTES) + 1024)
            self.server.open()
            self.server.add_queryable(info_key(self._map_name), FrameKind.SQL_REQUEST,
                                      self._answer_info)
            self._sql_executor = concurrent.futures.ThreadPoolExecutor(
                max_workers=1, thread_name_prefix=f"hophy-sql-{self._map_name}")
            self.server.add_queryable(Keys(self._map_name).sql, FrameKind.SQL_REQUEST,
                                      self._answer_sql, executor=self._sql_executor,
                                      max_pending=self.sql_max_pending)
        except BaseException:
            self.close()
            raise

    def _open_store(self) -> Store:
        try:
            return open_store(self.store_path, write=True)
        except StoreError as exc:
            if "another process" in str(exc):
                raise StoreError(f"store {self.store_path} is open for writing in another "
                                 "process; stop it (only one process may write a store) or "
                                 "use `--connect ENDPOINT` to reach its service") from None
            raise

    def close(self) -> None:
        """Stop serving, close the store, release the lock.  Idempotent."""
        if self.server is not None:
            self.server.close()
            self.server = None
        if self._sql_executor is not None:
            self._sql_executor.shutdown(wait=True)
            self._sql_executor = None
        self._sql_worker.close()
        if self._replica_dir is not None:
            shutil.rmtree(self._replica_dir, ignore_errors=True)
            self._replica_dir, self._replica = None, None
        if self.store is not None:
            self.store.close()
            self.store = None
        self.updater = None
        self._snapshot = None
        self._lock.release()

    def stop(self) -> None:
        """Make :meth:`serve_forever` return (thread- and signal-safe)."""
        self._stop.set()

    def serve_forever(self, *, ready: Callable[[], None] | None = None) -> None:
        """Serve until SIGINT/SIGTERM (main thread) or :meth:`stop`; then close cleanly."""
        self.open()
        try:
            run_until_stopped(self._stop, ready=ready)
        finally:
            self.close()

    # -- in-process use --------------------------------------------------------------------------
    @property
    def seq(self) -> int:
        """The last committed (and published) sequence number."""
        return self._server().head_seq

    def apply(self, op: Operator) -> ChangeSet:
        """Apply ``op``, commit, publish; on the worker thread like bus requests."""
        return self._server().call(self._apply_and_publish, op)  # type: ignore[return-value]

    def _server(self) -> BusServer:
        if self.server is None:
            raise StoreError("StoreService is not open: use `with StoreService(...) as svc:`")
        return self.server

    # -- handlers (worker thread) --------------------------------------------------------------
    def _apply_and_publish(self, op: Operator) -> ChangeSet:
        assert self.updater is not None and self.server is not None
        t0 = time.perf_counter()
        cs = self.updater.apply(op)
        self._snapshot = None  # the encoded snapshot of the seq before: no join can use it
        t1 = time.perf_counter()
        payload = cs.to_bytes()
        t2 = time.perf_counter()
        self.server.publish_change(cs.seq, payload)
        t3 = time.perf_counter()
        self.updates_applied += 1
        self.last_update_timing = {"seq": cs.seq, "apply_ms": 1000 * (t1 - t0),
                                   "encode_ms": 1000 * (t2 - t1), "publish_ms": 1000 * (t3 - t2),
                                   "bytes": len(payload)}
        return cs

    def _snapshot_bytes(self, request: bytes = b"") -> tuple[int, bytes]:
        """The snapshot at the head, encoded once per seq (and kind): without its cell layers
        when the request names the stamp of the layer cache the requester maps and that cache
        holds this store's layers as they are now (:func:`layers_wanted`), else whole."""
        assert self.store is not None
        seq = self.store.seq()
        want = layers_wanted(request)
        thin = want is not None and want == self.store.current_layer_cache()
        if self._snapshot is None or self._snapshot[:2] != (seq, thin):
            self._snapshot = None  # the older encoding goes before the new one is made
            snap = from_store(self.store)
            self._snapshot = (snap.seq, thin, snap.to_bytes(layers_stamp=want if thin else None))
        return self._snapshot[0], self._snapshot[2]

    def _changelog(self, since: int) -> list[tuple[int, bytes]]:
        assert self.updater is not None and self.store is not None
        head = self.store.seq()
        if head - since > self.max_changelog_entries:
            raise InputError(f"changelog since {since} holds {head - since} change sets, over "
                             f"{self.max_changelog_entries}; load a snapshot instead")
        return [(cs.seq, cs.to_bytes()) for cs in self.updater.changes_since(since)]

    def _update(self, request: bytes) -> bytes:
        op = parse_update_request(request, max_bytes=self.max_update_bytes)
        cs = self._apply_and_publish(op)
        return json.dumps(json_value(cs.summary())).encode()

    def _answer_sql(self, request: Frame) -> bytes:
        """An SQL request (SQL thread): the store copy at the current seq (made on the worker
        thread, between updates), the query in the SQL worker process, its JSON reply."""
        query, rows, secs = parse_sql_request(request.payload, max_rows=self.sql_max_rows,
                                              timeout_s=self.sql_timeout_s)
        path = self._server().call(self._replica_path)
        body = self._sql_worker.run(str(path), query, max_rows=rows, timeout_s=secs,
                                    max_bytes=MAX_SQL_REPLY_BYTES)
        return encode_frame(FrameKind.SQL_REPLY, request.seq, body)

    def _replica_path(self) -> str:
        """A read-only copy of the store at the current seq for the SQL worker (worker
        thread): after a CHECKPOINT the file holds every commit, so a byte copy is whole."""
        assert self.store is not None
        seq = self.store.seq()
        if self._replica is not None and self._replica[0] == seq:
            return self._replica[1]
        if self._replica_dir is None:
            _remove_stale_replicas()
            self._replica_dir = tempfile.mkdtemp(prefix=f"hophy-sql-{os.getpid()}-")
        self.store.con.execute("CHECKPOINT")
        path = os.path.join(self._replica_dir, f"seq-{seq}.duckdb")
        shutil.copyfile(self.store_path, path)
        old, self._replica = self._replica, (seq, path)
        if old is not None and old[1] != path:
            try:
                os.unlink(old[1])  # the worker may still hold it open: that is fine on POSIX
            except OSError:
                pass
        return path

    def info(self) -> dict[str, Any]:
        """What this service serves (map, store, seq, build time, relabels so far)."""
        assert self.store is not None
        relabels = self.store.sql("SELECT count(*) AS n FROM changelog WHERE kind = 'relabel'"
                                  ).to_pylist()[0]["n"]
        return {"map": self.map_name, "store": str(self.store_path.resolve()),
                "seq": self.store.seq(), "built_at": self.store.map_info.built_at,
                "relabels": int(relabels), "pid": os.getpid(),
                "agents": [a.name for a in self.store.agents()]}

    def _answer_info(self, request: Frame) -> bytes:
        return encode_frame(FrameKind.SQL_REPLY, request.seq, json.dumps(self.info()).encode())


def snapshot_request(layers_stamp: dict[str, Any] | None) -> bytes:
    """The snapshot request payload of a follower that maps the layer cache stamped
    ``layers_stamp`` (empty, for the whole snapshot, when None)."""
    return b"" if layers_stamp is None else json.dumps({"layers": layers_stamp}).encode()


def layers_wanted(request: bytes) -> dict[str, Any] | None:
    """The layer cache stamp a snapshot request names (None: an empty or unreadable request,
    which gets the whole snapshot)."""
    if not request:
        return None
    try:
        got = json.loads(request)
    except (ValueError, UnicodeDecodeError):
        return None
    stamp = got.get("layers") if isinstance(got, dict) else None
    return stamp if isinstance(stamp, dict) else None


# -- discovery ----------------------------------------------------------------------------------

def find_services(bus_config: BusConfig, *, timeout_s: float = 5.0,
                  prefix: str = "hophy") -> list[dict[str, Any]]:
    """Ask every reachable store service to describe itself (``hophy/*/info``).

    Returns their :meth:`StoreService.info` dicts (possibly empty after ``timeout_s``).
    """
    from .bus import decode_frame

    body = encode_frame(FrameKind.SQL_REQUEST, 0, b"")
    deadline = time.monotonic() + timeout_s
    with bus_config.open_session() as session:
        while True:
            found: dict[str, dict[str, Any]] = {}
            remaining = max(0.1, deadline - time.monotonic())
            for reply in session.get(f"{validate_name('prefix', prefix)}/*/info", payload=body,
                                     timeout=min(remaining, 2.0)):
                if reply.ok is None:
                    continue
                try:
                    frame = decode_frame(reply.ok.payload.to_bytes(), expect=FrameKind.SQL_REPLY)
                    info = json.loads(frame.payload)
                except ValueError:  # FrameError is a ValueError too
                    continue
                found[f"{info.get('map')}|{info.get('store')}"] = info
            if found or time.monotonic() >= deadline:
                return sorted(found.values(), key=lambda i: str(i.get("map")))
            time.sleep(0.05)


def resolve_map(bus_config: BusConfig, store: str | None, *, timeout_s: float = 5.0) -> str:
    """The map name served for ``store`` (a store path or a map name) at ``bus_config``.

    With ``store`` None the one service reachable is used.  Raises :class:`StoreError` when no
    service answers or none serves that store.
    """
    services = find_services(bus_config, timeout_s=timeout_s)
    if not services:
        raise StoreError(f"no HOPHY store service answered via {bus_config.describe()} within "
                         f"{timeout_s:g} s; start one with `hophy serve STORE --listen ENDPOINT`")
    if store is None:
        if len(services) > 1:
            raise StoreError(f"{len(services)} services answer ({[s['map'] for s in services]}); "
                             "name the store or map")
        return str(services[0]["map"])
    wanted = str(Path(store).resolve()) if os.path.exists(store) else None
    for s in services:
        if s.get("store") == wanted or s.get("map") == store:
            return str(s["map"])
    served = ", ".join(f"{s.get('map')} ({s.get('store')})" for s in services)
    raise StoreError(f"no service at {bus_config.describe()} serves {store}; served: {served}")


def apply_request(store: str | os.PathLike, request: dict[str, Any], *,
                  connect: Sequence[str] = (), map_name: str | None = None,
                  config_file: str | None = None, timeout_s: float = 10.0) -> dict[str, Any]:
    """Apply one update request (the JSON object :func:`parse_update_request` reads) to the
    store file, or through the service at ``connect`` (``store`` then names the served store
    or map; ``map_name`` skips asking).  Returns the change set summary plus ``via`` and
    ``map``.  The request is validated here either way, so bad input never reaches the bus."""
    op = parse_update_request(request)
    if connect:
        # a lossy link can take seconds to connect: opening shares the command's timeout
        cfg = BusConfig.from_env(connect=connect, config_file=config_file,
                                 connect_timeout_s=max(2.0, timeout_s / 2))
        name = map_name or resolve_map(cfg, str(store), timeout_s=timeout_s)
        with BusClient(cfg, name, timeout_s=timeout_s) as client:
            out = json.loads(client.update(json.dumps(request).encode()))
        return {**out, "via": "service", "map": name}
    with open_store(store, write=True) as s:
        cs = Updater(s).apply(op)
    return {**cs.summary(), "via": "file", "map": s.map_name}
