"""The HOPHY bus: sequenced, opaque payloads carried over Zenoh.

The store service publishes each committed change set on ``hophy/<map>/changes`` and answers
changelog, snapshot, update and SQL requests; planner processes follow the changes in strict
sequence order.  This module knows nothing of what a change set contains: payloads are bytes.

- :class:`Keys` — the key expressions of one map.
- :func:`encode_frame` / :func:`decode_frame` — the framing every message uses.
- :class:`BusServer` — owns a session, publishes changes, answers queries on one worker thread.
- :class:`BusFollower` — subscribe, snapshot, apply in order, detect gaps, resync.
- :class:`BusClient` — one-shot requests with timeouts.
- :class:`BusRouter` — a router-mode session relaying between clients and other routers.

Sequence numbers are contiguous: change ``n + 1`` follows change ``n``.  ``docs/bus.md`` has the
protocol.
"""

from __future__ import annotations

import concurrent.futures
import enum
import json
import logging
import queue
import re
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field, replace
from typing import Callable, NamedTuple

import zenoh

from .bus_config import BusConfig, BusError, BusTimeoutError, free_tcp_endpoint
from .endpoint import Lifecycle, Reply, WorkerQueryable, release
from .errors import HophyError, InputError
from .limits import largest_snapshot_bytes

__all__ = [
    "BusClient",
    "BusConfig",
    "BusError",
    "BusFollower",
    "BusRouter",
    "BusServer",
    "BusTimeoutError",
    "FollowerError",
    "FollowerStats",
    "Frame",
    "FrameError",
    "FrameKind",
    "Keys",
    "RemoteError",
    "decode_batch",
    "declare_framed_queryable",
    "decode_frame",
    "encode_batch",
    "error_reply",
    "encode_frame",
    "free_tcp_endpoint",
    "validate_name",
]

logger = logging.getLogger(__name__)


class FrameError(InputError):
    """Bytes that are not a well-formed HOPHY frame (bad magic, version, length, checksum, size)."""


class RemoteError(HophyError, RuntimeError):
    """The service answered, with an error (its handler raised, or it refused the request)."""

    def __init__(self, message: str, remote_type: str = "", remote_message: str = "") -> None:
        super().__init__(message)
        self.remote_type = remote_type
        self.remote_message = remote_message


class FollowerError(BusError):
    """A follower stopped because its ``apply`` or ``reset`` callback raised."""


# --------------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------------

_NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def validate_name(what: str, name: str) -> str:
    """Return ``name`` if it is usable as one key-expression chunk, else raise :class:`InputError`.

    Allowed: 1–64 letters, digits, ``-`` and ``_`` (no ``/``, wildcards or ``$``).
    """
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise InputError(
            f"{what} name {name!r} is not valid on the bus: use 1-64 letters, digits, '-' or '_'"
        )
    return name


def _under_root(leaf: str, doc: str) -> property:
    """A :class:`Keys` property: the key ``<root>/<leaf>``."""

    def key(self: Keys) -> str:
        return f"{self.root}/{leaf}"

    return property(key, doc=doc)


@dataclass(frozen=True)
class Keys:
    """The Zenoh key expressions of one map, all under ``hophy/<map>/``."""

    map_name: str
    prefix: str = "hophy"

    def __post_init__(self) -> None:
        validate_name("map", self.map_name)
        validate_name("prefix", self.prefix)

    @property
    def root(self) -> str:
        """``hophy/<map>``."""
        return f"{self.prefix}/{self.map_name}"

    changes = _under_root("changes", "Published change sets and heartbeats.")
    changelog = _under_root("changelog", "Queryable: change sets after a sequence number.")
    snapshot = _under_root("snapshot", "Queryable: the full state at one sequence number.")
    update = _under_root("update", "Queryable: typed update requests.")
    sql = _under_root("sql", "Queryable: read-only SQL requests.")

    @property
    def all_agent_status(self) -> str:
        """Wildcard matching every agent's status key."""
        return f"{self.root}/agents/*/status"

    def agent_status(self, agent: str) -> str:
        """An agent's published status."""
        return f"{self.root}/agents/{validate_name('agent', agent)}/status"

    def agent_query(self, agent: str) -> str:
        """Queryable: path queries answered by an agent's planner."""
        return f"{self.root}/agents/{validate_name('agent', agent)}/query"


# --------------------------------------------------------------------------------------------
# Framing
# --------------------------------------------------------------------------------------------


class FrameKind(enum.IntEnum):
    """What a frame carries.  Requests and their replies are paired by value."""

    CHANGE = 1
    HEARTBEAT = 2
    CHANGELOG_REQUEST = 10
    CHANGELOG_REPLY = 11
    SNAPSHOT_REQUEST = 12
    SNAPSHOT_REPLY = 13
    UPDATE_REQUEST = 14
    UPDATE_REPLY = 15
    SQL_REQUEST = 16
    SQL_REPLY = 17
    AGENT_STATUS = 20
    AGENT_QUERY_REQUEST = 21
    AGENT_QUERY_REPLY = 22
    ERROR = 99


MAGIC = b"HPHY"
FRAME_VERSION = 1
# magic, version, kind, flags (reserved, 0), seq, payload length, crc32(header[:24] + payload)
_HEADER = struct.Struct("<4sBBHQQI")
HEADER_BYTES = _HEADER.size  # 28
_CRC_OFFSET = HEADER_BYTES - 4
MAX_SEQ = 2**64 - 1
#: Default ceiling on one frame's payload (changes, snapshots, replies): 512 MiB, or more when
#: the snapshot of the largest grid ingest accepts needs it (:mod:`hophy_store.limits`).
DEFAULT_MAX_PAYLOAD_BYTES = max(512 * 1024 * 1024, -(-largest_snapshot_bytes() // (1 << 20)) << 20)
#: Default ceiling on a request's payload arriving at a server.
DEFAULT_MAX_REQUEST_BYTES = 16 * 1024 * 1024
_KINDS = frozenset(int(k) for k in FrameKind)
_SHUTTING_DOWN = "the HOPHY service is shutting down"


class Frame(NamedTuple):
    """One decoded message."""

    kind: FrameKind
    seq: int
    payload: bytes


def encode_frame(
    kind: FrameKind,
    seq: int,
    payload: bytes | bytearray | memoryview = b"",
    *,
    max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
) -> bytes:
    """Header + payload as one ``bytes``.  Raises :class:`FrameError` on a bad kind, seq or size."""
    if int(kind) not in _KINDS:
        raise FrameError(f"unknown frame kind {kind!r}; use a FrameKind member")
    if not isinstance(seq, int) or not (0 <= seq <= MAX_SEQ):
        raise FrameError(f"frame seq must be an int in [0, 2**64), got {seq!r}")
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise FrameError(f"frame payload must be bytes-like, got {type(payload).__name__}")
    size = memoryview(payload).nbytes
    if size > max_payload_bytes:
        raise FrameError(
            f"payload of {size} bytes exceeds the limit of {max_payload_bytes} bytes; "
            "raise max_payload_bytes on both ends or send less"
        )
    head = _HEADER.pack(MAGIC, FRAME_VERSION, int(kind), 0, seq, size, 0)[:_CRC_OFFSET]
    crc = zlib.crc32(payload, zlib.crc32(head))
    return b"".join((head, struct.pack("<I", crc), payload))


def _decode_at(
    data: bytes | memoryview, offset: int, max_payload_bytes: int
) -> tuple[Frame, int]:
    """Decode the frame starting at ``offset``; return it and the offset just past it."""
    available = len(data) - offset
    if available < HEADER_BYTES:
        raise FrameError(
            f"frame truncated: {available} bytes where a {HEADER_BYTES}-byte header is needed"
        )
    magic, version, kind, flags, seq, size, crc = _HEADER.unpack_from(data, offset)
    if magic != MAGIC:
        raise FrameError(f"not a HOPHY frame: magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version != FRAME_VERSION:
        raise FrameError(
            f"frame version {version} is not supported (this library speaks version "
            f"{FRAME_VERSION}); run the same HOPHY version on both ends"
        )
    if kind not in _KINDS:
        raise FrameError(f"unknown frame kind {kind}")
    if flags != 0:
        raise FrameError(f"frame flags {flags:#x} are reserved and must be 0")
    if size > max_payload_bytes:
        raise FrameError(
            f"frame announces a payload of {size} bytes, over the limit of {max_payload_bytes}; "
            "refused (raise max_payload_bytes if this is expected)"
        )
    start = offset + HEADER_BYTES
    end = start + size
    if end > len(data):
        raise FrameError(f"frame truncated: header announces {size} payload bytes, {len(data) - start} present")
    view = memoryview(data)
    payload = bytes(view[start:end])
    expected = zlib.crc32(payload, zlib.crc32(view[offset : offset + _CRC_OFFSET]))
    if crc != expected:
        raise FrameError(f"frame checksum mismatch (crc32 {crc:#010x}, computed {expected:#010x}): corrupt message")
    return Frame(FrameKind(kind), seq, payload), end


def decode_frame(
    data: bytes | bytearray | memoryview,
    *,
    expect: FrameKind | tuple[FrameKind, ...] | None = None,
    max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
) -> Frame:
    """Decode exactly one frame; raise :class:`FrameError` if malformed, oversized or unexpected."""
    frame, end = _decode_at(data, 0, max_payload_bytes)
    if end != len(data):
        raise FrameError(f"{len(data) - end} trailing bytes after a {end}-byte frame")
    if expect is not None:
        allowed = (expect,) if isinstance(expect, FrameKind) else expect
        if frame.kind not in allowed:
            names = " or ".join(k.name for k in allowed)
            raise FrameError(f"expected a {names} frame, got {frame.kind.name}")
    return frame


def encode_batch(entries: list[tuple[int, bytes]], *, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> bytes:
    """Concatenate ``(seq, payload)`` entries as CHANGE frames (a changelog reply body)."""
    return b"".join(
        encode_frame(FrameKind.CHANGE, seq, payload, max_payload_bytes=max_payload_bytes)
        for seq, payload in entries
    )


def decode_batch(data: bytes, *, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> list[tuple[int, bytes]]:
    """Inverse of :func:`encode_batch`; every inner frame must be a CHANGE frame."""
    entries: list[tuple[int, bytes]] = []
    offset = 0
    while offset < len(data):
        frame, offset = _decode_at(data, offset, max_payload_bytes)
        if frame.kind != FrameKind.CHANGE:
            raise FrameError(f"changelog batch holds a {frame.kind.name} frame; only CHANGE frames belong there")
        entries.append((frame.seq, frame.payload))
    return entries


def error_reply(exc: BaseException) -> Reply:
    """The error reply telling a requester why its request failed (an ERROR frame)."""
    body = json.dumps({"error": type(exc).__name__, "message": str(exc)}).encode()
    return Reply(encode_frame(FrameKind.ERROR, 0, body), error=True)


def declare_framed_queryable(
    session: zenoh.Session,
    key: str,
    request_kind: FrameKind,
    answer: Callable[[Frame], bytes],
    *,
    executor: concurrent.futures.Executor,
    shutdown_error: BaseException,
    closing: threading.Event | None = None,
    max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
    max_pending: int | None = None,
) -> WorkerQueryable:
    """Serve framed requests on ``key``: each request frame (of ``request_kind``, at most
    ``max_request_bytes``) goes to ``answer`` on ``executor``, which returns the encoded reply
    frame.  Malformed requests, failures, queries while shutting down and (with
    ``max_pending``) queries that find that many waiting get an :func:`error_reply` (see
    :class:`~hophy_store.endpoint.WorkerQueryable`)."""

    def on_request(raw: bytes) -> bytes:
        return answer(decode_frame(raw, expect=request_kind, max_payload_bytes=max_request_bytes))

    return WorkerQueryable(session, key, on_request, executor=executor, refuse=error_reply,
                           shutdown_error=shutdown_error, closing=closing, max_pending=max_pending)


# --------------------------------------------------------------------------------------------
# Requests (shared by the client and the follower)
# --------------------------------------------------------------------------------------------


def _no_service_message(key: str, waited_s: float, config: BusConfig) -> str:
    return (
        f"no HOPHY service answered on {key} within {waited_s:.1f} s via {config.describe()}: "
        "start `hophy serve STORE --listen ENDPOINT` there, or check the endpoint, the map name "
        "and the credentials"
    )


class _Requester:
    """Sends framed requests on one session; one cached querier per key."""

    _POLL_S = 0.005

    def __init__(self, session: zenoh.Session, config: BusConfig, max_reply_bytes: int) -> None:
        self._session = session
        self._config = config
        self._max_reply_bytes = max_reply_bytes
        self._queriers: dict[tuple[str, float], zenoh.Querier] = {}
        self._lock = threading.Lock()

    def _querier(self, key: str, timeout_s: float) -> zenoh.Querier:
        with self._lock:
            q = self._queriers.get((key, timeout_s))
            if q is None:
                q = self._session.declare_querier(
                    key,
                    timeout=timeout_s,
                    consolidation=zenoh.ConsolidationMode.NONE,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                self._queriers[(key, timeout_s)] = q
            return q

    def close(self) -> None:
        with self._lock:
            for q in self._queriers.values():
                q.undeclare()
            self._queriers.clear()

    def request(
        self,
        key: str,
        kind: FrameKind,
        reply_kind: FrameKind,
        payload: bytes = b"",
        *,
        seq: int = 0,
        timeout_s: float,
        idempotent: bool,
    ) -> Frame:
        """Send one request, return the decoded reply frame.

        Raises :class:`BusTimeoutError` when nothing answers, :class:`RemoteError` on an error
        reply, :class:`FrameError` on a malformed reply.  Idempotent requests are resent when
        the service was not reachable yet; others are sent at most once to a matched service.
        """
        body = encode_frame(kind, seq, payload)
        querier = self._querier(key, timeout_s)
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        while True:
            while not querier.matching_status.matching:
                if time.monotonic() >= deadline:
                    raise BusTimeoutError(_no_service_message(key, time.monotonic() - t0, self._config))
                time.sleep(self._POLL_S)
            sent = time.monotonic()
            replies = list(querier.get(payload=body))
            if replies:
                return self._first_reply(key, replies, reply_kind, time.monotonic() - t0)
            # No reply at all: the queryable vanished between matching and sending, or the
            # request timed out at the service.  Only a quick, empty answer is safe to resend.
            quick = time.monotonic() - sent < 0.5 * timeout_s
            if not (idempotent and quick and time.monotonic() < deadline):
                raise BusTimeoutError(_no_service_message(key, time.monotonic() - t0, self._config))
            time.sleep(self._POLL_S)

    def _first_reply(self, key: str, replies: list, reply_kind: FrameKind, waited_s: float) -> Frame:
        reply = replies[0]
        if reply.ok is not None:
            return decode_frame(
                reply.ok.payload.to_bytes(), expect=reply_kind, max_payload_bytes=self._max_reply_bytes
            )
        raw = reply.err.payload.to_bytes()
        try:
            frame = decode_frame(raw, expect=FrameKind.ERROR)
            info = json.loads(frame.payload)
            rtype, rmsg = str(info.get("error", "")), str(info.get("message", ""))
        except (FrameError, ValueError, AttributeError):
            text = raw.decode("utf-8", "replace")
            if "timeout" in text.lower():
                raise BusTimeoutError(
                    f"the HOPHY service on {key} did not answer within {waited_s:.1f} s "
                    f"(Zenoh: {text}); it may be busy: retry with a longer timeout"
                ) from None
            rtype, rmsg = "ZenohError", text
        raise RemoteError(f"the HOPHY service on {key} refused the request: {rtype}: {rmsg}", rtype, rmsg)


def _check_timeout(name: str, value_s: float) -> float:
    if not (isinstance(value_s, (int, float)) and value_s > 0):
        raise InputError(f"{name} must be a positive number of seconds, got {value_s!r}")
    return float(value_s)


# --------------------------------------------------------------------------------------------
# Server
# --------------------------------------------------------------------------------------------

ChangelogHandler = Callable[[int], list[tuple[int, bytes]]]
#: ``(request payload) -> (seq, snapshot bytes)``; the payload is empty for the whole state, or
#: the JSON a follower sets in ``BusFollower.snapshot_request``.
SnapshotHandler = Callable[[bytes], tuple[int, bytes]]
BytesHandler = Callable[[bytes], bytes]


class BusServer(Lifecycle):
    """The store side of the bus: publishes change sets and answers queries.

    Handlers run one at a time on the server's single worker thread (DuckDB connections are
    not shared across threads); run any other store work there too with :meth:`call`.
    A handler that raises produces an error reply; the server keeps serving.

    ``head_seq`` is the store's last committed sequence number; :meth:`publish_change` requires
    ``head_seq + 1`` next.  A heartbeat carrying the head is published every ``heartbeat_s``
    (0 disables) so followers notice a lost *last* change.
    """

    def __init__(
        self,
        config: BusConfig,
        map_name: str,
        *,
        head_seq: int = 0,
        changelog: ChangelogHandler | None = None,
        snapshot: SnapshotHandler | None = None,
        update: BytesHandler | None = None,
        sql: BytesHandler | None = None,
        heartbeat_s: float = 1.0,
        max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
        max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
    ) -> None:
        if not isinstance(head_seq, int) or not (0 <= head_seq <= MAX_SEQ):
            raise InputError(f"head_seq must be an int in [0, 2**64), got {head_seq!r}")
        if heartbeat_s < 0:
            raise InputError(f"heartbeat_s must be >= 0 (0 disables), got {heartbeat_s}")
        self.config = config
        self.keys = Keys(map_name)
        self._head_seq = head_seq
        self._handlers = {"changelog": changelog, "snapshot": snapshot, "update": update, "sql": sql}
        self._heartbeat_s = float(heartbeat_s)
        self._max_request_bytes = max_request_bytes
        self._max_payload_bytes = max_payload_bytes
        self._publish_lock = threading.Lock()
        self._session: zenoh.Session | None = None
        self._publisher: zenoh.Publisher | None = None
        self._queryables: list[WorkerQueryable] = []
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._worker_ident: int | None = None
        self._closing = threading.Event()
        self._heartbeat: threading.Thread | None = None

    # -- lifecycle ---------------------------------------------------------------------------

    def open(self) -> None:
        """Open the session, declare the publisher and queryables, start the worker."""
        if self._session is not None:
            return
        self._closing.clear()
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix=f"hophy-bus-{self.keys.map_name}"
        )
        self._worker_ident = self._executor.submit(threading.get_ident).result()
        self._session = self.config.open_session()
        try:
            self._publisher = self._session.declare_publisher(
                self.keys.changes,
                reliability=zenoh.Reliability.RELIABLE,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            self._declare_queryables()
            if self._heartbeat_s > 0:
                self._heartbeat = threading.Thread(
                    target=self._heartbeat_loop, name="hophy-bus-heartbeat", daemon=True
                )
                self._heartbeat.start()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Undeclare everything, finish in-flight handlers, close the session.  Idempotent."""
        self._closing.set()
        if self._heartbeat is not None:
            self._heartbeat.join()
            self._heartbeat = None
        for q in self._queryables:
            q.undeclare()
        self._queryables.clear()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        with self._publish_lock:
            self._publisher = release(self._publisher)
        self._session = release(self._session)

    # -- publishing --------------------------------------------------------------------------

    @property
    def head_seq(self) -> int:
        """The last sequence number published (or given at construction)."""
        return self._head_seq

    def publish_change(self, seq: int, payload: bytes) -> None:
        """Publish one committed change set (RELIABLE, congestion BLOCK).

        ``seq`` must be ``head_seq + 1``; raises :class:`InputError` otherwise (a store that
        skips or repeats sequence numbers would make every follower resync).
        """
        frame = encode_frame(FrameKind.CHANGE, seq, payload, max_payload_bytes=self._max_payload_bytes)
        with self._publish_lock:
            if self._publisher is None:
                raise BusError("publish_change on a closed BusServer: open it first (use `with BusServer(...)`)")
            if seq != self._head_seq + 1:
                raise InputError(
                    f"publish_change: seq {seq} does not follow head {self._head_seq}; "
                    "sequence numbers must be contiguous (assign seq = last + 1 inside the commit)"
                )
            self._head_seq = seq
            self._publisher.put(frame)

    def _heartbeat_loop(self) -> None:
        while not self._closing.wait(self._heartbeat_s):
            with self._publish_lock:
                if self._publisher is None:
                    return
                try:
                    self._publisher.put(encode_frame(FrameKind.HEARTBEAT, self._head_seq))
                except zenoh.ZError as exc:  # session closing under us
                    logger.debug("heartbeat not sent: %s", exc)

    # -- serialised work ---------------------------------------------------------------------

    def call(self, fn: Callable[..., object], *args: object) -> object:
        """Run ``fn(*args)`` on the worker thread (after queued queries) and return its result."""
        if self._executor is None:
            raise BusError("BusServer.call on a closed server: open it first")
        if threading.get_ident() == self._worker_ident:
            return fn(*args)
        return self._executor.submit(fn, *args).result()

    # -- queries -----------------------------------------------------------------------------

    def _declare_queryables(self) -> None:
        assert self._session is not None
        routes = {
            "changelog": (self.keys.changelog, FrameKind.CHANGELOG_REQUEST, self._answer_changelog),
            "snapshot": (self.keys.snapshot, FrameKind.SNAPSHOT_REQUEST, self._answer_snapshot),
            "update": (self.keys.update, FrameKind.UPDATE_REQUEST, self._answer_update),
            "sql": (self.keys.sql, FrameKind.SQL_REQUEST, self._answer_sql),
        }
        for name, (key, kind, answer) in routes.items():
            if self._handlers[name] is not None:
                self.add_queryable(key, kind, answer)

    def add_queryable(self, key: str, request_kind: FrameKind, answer: Callable[[Frame], bytes],
                      *, executor: concurrent.futures.Executor | None = None,
                      max_pending: int | None = None) -> WorkerQueryable:
        """Serve ``key``: each request frame of ``request_kind`` goes to ``answer`` on the worker
        (or on ``executor``, for answers that must not hold up the store's work; they reach the
        store through :meth:`call`).  With ``max_pending``, a request that finds that many
        waiting is refused at once with a ``BusyError`` reply.

        ``answer`` returns the encoded reply frame; if it raises, the requester gets an error
        reply.  Used for the store endpoints, available for others (an agent's query key).
        """
        if self._session is None or self._executor is None:
            raise BusError("add_queryable on a closed BusServer: open it first")

        def answer_unless_closing(request: Frame) -> bytes:
            if self._closing.is_set():
                raise BusError(_SHUTTING_DOWN)
            return answer(request)

        q = declare_framed_queryable(
            self._session, key, request_kind, answer_unless_closing,
            executor=executor if executor is not None else self._executor,
            shutdown_error=BusError(_SHUTTING_DOWN), closing=self._closing,
            max_request_bytes=self._max_request_bytes, max_pending=max_pending)
        self._queryables.append(q)
        return q

    def _answer_changelog(self, request: Frame) -> bytes:
        since = request.seq
        entries = self._handlers["changelog"](since)
        last = since
        for seq, _payload in entries:
            if not isinstance(seq, int) or seq <= last:
                raise HophyError(
                    f"changelog handler returned seq {seq!r} after {last}: entries must be "
                    f"increasing and newer than the requested seq {since}"
                )
            last = seq
        body = encode_batch(entries, max_payload_bytes=self._max_payload_bytes)
        return encode_frame(FrameKind.CHANGELOG_REPLY, last, body, max_payload_bytes=self._max_payload_bytes)

    def _answer_snapshot(self, request: Frame) -> bytes:
        seq, payload = self._handlers["snapshot"](request.payload)
        return encode_frame(FrameKind.SNAPSHOT_REPLY, seq, payload, max_payload_bytes=self._max_payload_bytes)

    def _answer_update(self, request: Frame) -> bytes:
        reply = self._handlers["update"](request.payload)
        return encode_frame(FrameKind.UPDATE_REPLY, request.seq, reply, max_payload_bytes=self._max_payload_bytes)

    def _answer_sql(self, request: Frame) -> bytes:
        reply = self._handlers["sql"](request.payload)
        return encode_frame(FrameKind.SQL_REPLY, request.seq, reply, max_payload_bytes=self._max_payload_bytes)


# --------------------------------------------------------------------------------------------
# Client
# --------------------------------------------------------------------------------------------


class BusClient(Lifecycle):
    """One-shot requests to a running store service (``hophy update/sql --connect``)."""

    def __init__(
        self,
        config: BusConfig,
        map_name: str,
        *,
        timeout_s: float = 5.0,
        max_reply_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
    ) -> None:
        self.config = config
        self.keys = Keys(map_name)
        self.timeout_s = _check_timeout("timeout_s", timeout_s)
        self._max_reply_bytes = max_reply_bytes
        self._session: zenoh.Session | None = None
        self._requester: _Requester | None = None
        self._request_id = 0

    def open(self) -> None:
        """Open the session (done by ``with``)."""
        if self._session is None:
            self._session = self.config.open_session()
            self._requester = _Requester(self._session, self.config, self._max_reply_bytes)

    def close(self) -> None:
        """Undeclare queriers and close the session.  Idempotent."""
        self._requester = release(self._requester)
        self._session = release(self._session)

    def request(
        self,
        key: str,
        kind: FrameKind,
        reply_kind: FrameKind,
        payload: bytes = b"",
        *,
        seq: int | None = None,
        timeout_s: float | None = None,
        idempotent: bool = False,
    ) -> Frame:
        """Send any framed request on ``key`` and return the reply frame (see :class:`_Requester`)."""
        if self._requester is None:
            raise BusError("BusClient is closed: use `with BusClient(...) as client:`")
        if seq is None:
            self._request_id += 1
            seq = self._request_id
        timeout = self.timeout_s if timeout_s is None else _check_timeout("timeout_s", timeout_s)
        return self._requester.request(
            key, kind, reply_kind, payload, seq=seq, timeout_s=timeout, idempotent=idempotent
        )

    def snapshot(self, *, timeout_s: float | None = None, request: bytes = b""
                 ) -> tuple[int, bytes]:
        """The service's full state: ``(seq, payload)``; ``request`` as for
        ``BusFollower.snapshot_request``."""
        frame = self.request(
            self.keys.snapshot, FrameKind.SNAPSHOT_REQUEST, FrameKind.SNAPSHOT_REPLY, request,
            seq=0, timeout_s=timeout_s, idempotent=True,
        )
        return frame.seq, frame.payload

    def changelog(self, since_seq: int, *, timeout_s: float | None = None) -> list[tuple[int, bytes]]:
        """Change sets with seq > ``since_seq``, in order."""
        frame = self.request(
            self.keys.changelog, FrameKind.CHANGELOG_REQUEST, FrameKind.CHANGELOG_REPLY,
            seq=since_seq, timeout_s=timeout_s, idempotent=True,
        )
        return decode_batch(frame.payload, max_payload_bytes=self._max_reply_bytes)

    def update(self, request: bytes, *, timeout_s: float | None = None) -> bytes:
        """Send a typed update request; sent at most once to a service that was matched."""
        frame = self.request(
            self.keys.update, FrameKind.UPDATE_REQUEST, FrameKind.UPDATE_REPLY, request,
            timeout_s=timeout_s, idempotent=False,
        )
        return frame.payload

    def sql(self, request: bytes, *, timeout_s: float | None = None) -> bytes:
        """Send a read-only SQL request; its reply bytes."""
        frame = self.request(
            self.keys.sql, FrameKind.SQL_REQUEST, FrameKind.SQL_REPLY, request,
            timeout_s=timeout_s, idempotent=True,
        )
        return frame.payload


# --------------------------------------------------------------------------------------------
# Follower
# --------------------------------------------------------------------------------------------

ApplyCallback = Callable[[int, bytes], None]


@dataclass
class FollowerStats:
    """Counters a follower keeps (a copy is returned by :meth:`BusFollower.stats`)."""

    applied: int = 0
    snapshots: int = 0
    changelog_fetches: int = 0
    changelog_entries: int = 0
    gaps: int = 0
    dropped: int = 0
    duplicates: int = 0
    malformed: int = 0
    failed_resyncs: int = 0
    heartbeats: int = 0


_STOP = object()


@dataclass
class _FollowState:
    applied_seq: int | None = None
    head_seen: int = 0
    pending: dict[int, bytes] = field(default_factory=dict)
    # time.monotonic() of the last well-formed frame from the service (change or heartbeat)
    heard_at: float | None = None
    # After a resync that left the gap open, wait until then before the next attempt.
    backoff_until_s: float = 0.0


class BusFollower(Lifecycle):
    """Follow a map's change sets in strict sequence order.

    Protocol: subscribe first, then fetch a snapshot and call ``reset(seq, payload)``; change
    sets that arrived meanwhile are kept and those newer than the snapshot applied with
    ``apply(seq, payload)``, then live ones, each exactly once and in order.  A gap (a change
    set or heartbeat newer than the next expected seq) fetches the changelog since the last
    applied seq; if that fails or leaves a hole, a new snapshot and ``reset``.

    Callbacks run on the follower's one thread, never concurrently.  If a callback raises, the
    follower stops and :meth:`wait_for_seq` raises :class:`FollowerError`.
    ``drop_filter(seq) -> bool`` discards chosen live change sets, as if lost (tests).
    """

    _IDLE_S = 0.1
    opens_with = "start"

    def __init__(
        self,
        config: BusConfig,
        map_name: str,
        apply: ApplyCallback,
        reset: ApplyCallback,
        *,
        drop_filter: Callable[[int], bool] | None = None,
        request_timeout_s: float = 5.0,
        start_timeout_s: float = 10.0,
        retry_interval_s: float = 1.0,
        max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
    ) -> None:
        self.config = config
        self.keys = Keys(map_name)
        self._apply = apply
        self._reset = reset
        self._drop_filter = drop_filter
        self._request_timeout_s = _check_timeout("request_timeout_s", request_timeout_s)
        self._start_timeout_s = _check_timeout("start_timeout_s", start_timeout_s)
        self._retry_interval_s = _check_timeout("retry_interval_s", retry_interval_s)
        self._max_payload_bytes = max_payload_bytes
        #: sent with every snapshot request (a store service reads ``{"layers": stamp}``: the
        #: layer cache this follower can map, so the cell layers may be left out)
        self.snapshot_request = b""
        self._state = _FollowState()
        self._stats = FollowerStats()
        self._cond = threading.Condition()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._ready = threading.Event()
        self._session: zenoh.Session | None = None
        self._subscriber: zenoh.Subscriber | None = None
        self._requester: _Requester | None = None
        self._thread: threading.Thread | None = None

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Subscribe, load the first snapshot, and start following.

        Raises :class:`BusTimeoutError` if no service answers within ``start_timeout_s``.
        """
        if self._session is not None:
            return
        self._session = self.config.open_session()
        try:
            self._requester = _Requester(self._session, self.config, self._max_payload_bytes)
            self._subscriber = self._session.declare_subscriber(self.keys.changes, self._on_sample)
            self._thread = threading.Thread(
                target=self._run, name=f"hophy-follow-{self.keys.map_name}", daemon=True
            )
            self._thread.start()
            self._ready.wait()
            if self._error is not None:
                raise self._error
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop following, undeclare the subscriber, close the session.  Idempotent."""
        self._subscriber = release(self._subscriber)
        if self._thread is not None:
            self._inbox.put(_STOP)
            self._thread.join(timeout=self._request_timeout_s + 5.0)
            self._thread = None
        self._requester = release(self._requester)
        self._session = release(self._session)

    # -- public state ------------------------------------------------------------------------

    @property
    def applied_seq(self) -> int | None:
        """The last seq applied (or loaded by a snapshot); ``None`` before the first snapshot."""
        with self._cond:
            return self._state.applied_seq

    @property
    def error(self) -> BaseException | None:
        """The exception that stopped the follower, if any."""
        return self._error

    @property
    def head_seq(self) -> int:
        """The newest seq heard of (a change set or a heartbeat), applied or not."""
        with self._cond:
            return max(self._state.head_seen, self._state.applied_seq or 0)

    @property
    def silent_s(self) -> float | None:
        """Seconds since the last change set or heartbeat arrived (``None``: none yet).  With
        the service's heartbeat on, more than a few heartbeat intervals means this follower is
        cut off and may be behind."""
        with self._cond:
            heard = self._state.heard_at
        return None if heard is None else time.monotonic() - heard

    def stats(self) -> FollowerStats:
        """A copy of the counters."""
        with self._cond:
            return replace(self._stats)

    def wait_for_seq(self, seq: int, timeout_s: float) -> bool:
        """Block until ``applied_seq >= seq``; False on timeout.  Raises :class:`FollowerError`
        if the follower stopped on a callback error."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._error is not None:
                    raise FollowerError(f"the follower of {self.keys.root} stopped: {self._error}") from self._error
                applied = self._state.applied_seq
                if applied is not None and applied >= seq:
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)

    # -- the follower thread -----------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Zenoh thread: copy out and return; all logic runs on the follower thread.
        self._inbox.put(sample.payload.to_bytes())

    def _run(self) -> None:
        try:
            self._initial_snapshot()
        except BaseException as exc:  # noqa: BLE001 - reported to start()
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001 - callback failure: stop and report
            logger.error("follower of %s stopped: %s", self.keys.root, exc)
            with self._cond:
                self._error = exc
                self._cond.notify_all()

    def _initial_snapshot(self) -> None:
        deadline = time.monotonic() + self._start_timeout_s
        while True:
            try:
                self._load_snapshot(timeout_s=max(0.05, deadline - time.monotonic()))
                return
            except RemoteError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.05)

    def _loop(self) -> None:
        while True:
            try:
                item = self._inbox.get(timeout=self._IDLE_S)
            except queue.Empty:
                self._retry_gap_if_due()
                continue
            if item is _STOP:
                return
            self._handle(item)

    def _handle(self, raw: bytes) -> None:
        try:
            frame = decode_frame(raw, expect=(FrameKind.CHANGE, FrameKind.HEARTBEAT),
                                 max_payload_bytes=self._max_payload_bytes)
        except FrameError as exc:
            logger.warning("ignored a malformed message on %s: %s", self.keys.changes, exc)
            self._count("malformed")
            return
        with self._cond:
            self._state.heard_at = time.monotonic()
        if frame.kind == FrameKind.HEARTBEAT:
            self._count("heartbeats")
            self._note_head(frame.seq)
        else:
            if self._drop_filter is not None and self._drop_filter(frame.seq):
                self._count("dropped")
                return
            self._offer(frame.seq, frame.payload)
        if self._has_gap() and time.monotonic() >= self._state.backoff_until_s:
            self._count("gaps")
            self._resync()

    def _count(self, name: str, n: int = 1) -> None:
        with self._cond:
            setattr(self._stats, name, getattr(self._stats, name) + n)

    def _note_head(self, seq: int) -> None:
        self._state.head_seen = max(self._state.head_seen, seq)

    def _offer(self, seq: int, payload: bytes) -> None:
        st = self._state
        if st.applied_seq is not None and seq <= st.applied_seq or seq in st.pending:
            self._count("duplicates")
            return
        st.pending[seq] = payload
        self._note_head(seq)
        self._drain()

    def _has_gap(self) -> bool:
        st = self._state
        return st.applied_seq is not None and st.head_seen > st.applied_seq

    def _drain(self) -> None:
        """Apply pending change sets while the next expected seq is present."""
        st = self._state
        while st.applied_seq is not None and (st.applied_seq + 1) in st.pending:
            seq = st.applied_seq + 1
            payload = st.pending.pop(seq)
            self._apply(seq, payload)
            with self._cond:
                st.applied_seq = seq
                self._stats.applied += 1
                self._cond.notify_all()

    def _retry_gap_if_due(self) -> None:
        if self._has_gap() and time.monotonic() >= self._state.backoff_until_s:
            self._resync()

    def _resync(self) -> None:
        """Fill the gap (changelog, else snapshot); back off if it stays open."""
        self._fill_gap()
        if self._has_gap():
            self._state.backoff_until_s = time.monotonic() + self._retry_interval_s

    def _fill_gap(self) -> None:
        st = self._state
        since = st.applied_seq
        assert since is not None
        try:
            entries = self._fetch_changelog(since)
        except (BusError, RemoteError, FrameError) as exc:
            logger.info("changelog since %d on %s failed (%s); loading a snapshot", since, self.keys.root, exc)
        else:
            for seq, payload in entries:
                if seq > since and seq not in st.pending:
                    st.pending[seq] = payload
                    self._note_head(seq)
            self._drain()
            if not self._has_gap():
                return
            logger.info("changelog since %d on %s left a hole; loading a snapshot", since, self.keys.root)
        try:
            self._load_snapshot(timeout_s=self._request_timeout_s)
        except (BusError, RemoteError, FrameError) as exc:
            logger.warning("resync of %s failed, will retry: %s", self.keys.root, exc)
            self._count("failed_resyncs")

    def _fetch_changelog(self, since: int) -> list[tuple[int, bytes]]:
        assert self._requester is not None
        frame = self._requester.request(
            self.keys.changelog, FrameKind.CHANGELOG_REQUEST, FrameKind.CHANGELOG_REPLY,
            seq=since, timeout_s=self._request_timeout_s, idempotent=True,
        )
        entries = decode_batch(frame.payload, max_payload_bytes=self._max_payload_bytes)
        with self._cond:
            self._stats.changelog_fetches += 1
            self._stats.changelog_entries += len(entries)
        return entries

    def _load_snapshot(self, timeout_s: float) -> None:
        assert self._requester is not None
        frame = self._requester.request(
            self.keys.snapshot, FrameKind.SNAPSHOT_REQUEST, FrameKind.SNAPSHOT_REPLY,
            self.snapshot_request, seq=0, timeout_s=timeout_s, idempotent=True,
        )
        st = self._state
        self._reset(frame.seq, frame.payload)
        with self._cond:
            st.applied_seq = frame.seq
            st.pending = {s: p for s, p in st.pending.items() if s > frame.seq}
            self._stats.snapshots += 1
            self._cond.notify_all()
        self._drain()


# --------------------------------------------------------------------------------------------
# Router
# --------------------------------------------------------------------------------------------


class BusRouter(Lifecycle):
    """A router-mode Zenoh session: relays between clients connected to it and other routers.

    Across machines run one per site (``listen`` for local processes, ``connect`` to the other
    sites' routers); HOPHY processes connect to their local router with no code change.
    """

    def __init__(self, config: BusConfig) -> None:
        self.config = replace(config, mode="router")
        self._session: zenoh.Session | None = None

    def open(self) -> None:
        """Open the router session."""
        if self._session is None:
            self._session = self.config.open_session()

    def close(self) -> None:
        """Close the router session.  Idempotent."""
        self._session = release(self._session)
