"""Plumbing shared by every process on the bus: lifecycle, releasing, queryables on a worker.

- :class:`Lifecycle` — ``with x:`` opens ``x`` and closes it on the way out.
- :func:`release` — undeclare a Zenoh entity or close a session, if there is one.
- :class:`Reply` / :func:`send_reply` — answer a query exactly once, then drop it.
- :func:`run_until_stopped` — block a serving process until SIGINT/SIGTERM or a stop event.
- :class:`WorkerQueryable` — a queryable whose queries are answered off the Zenoh thread on a
  caller's executor, with a refusal for every failure, while shutting down, and (optionally)
  when too many are waiting (:class:`BusyError`).
- :func:`decode_json_request` — a request payload's JSON, refused when too large or malformed.

Nothing here knows the HOPHY framing: payloads are bytes (``hophy_store.bus`` adds frames).
"""

from __future__ import annotations

import concurrent.futures
import json
import logging
import signal
import threading
from typing import Any, Callable, NamedTuple, TypeVar

import zenoh

from .errors import HophyError, InputError

__all__ = ["BusyError", "Lifecycle", "Reply", "WorkerQueryable", "decode_json_request",
           "release", "run_until_stopped", "send_reply"]

logger = logging.getLogger(__name__)

_L = TypeVar("_L", bound="Lifecycle")


class Lifecycle:
    """Context-manager plumbing: ``__enter__`` calls the method named by :attr:`opens_with`
    (``open`` unless a subclass says ``start``) and returns ``self``; ``__exit__`` calls
    ``close``.  Subclasses define both methods."""

    #: the name of the method ``with`` calls on entry
    opens_with = "open"

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self: _L) -> _L:
        getattr(self, self.opens_with)()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def release(entity: Any) -> None:
    """Undeclare ``entity`` (a publisher, subscriber, queryable, querier) or close it (a
    session) unless it is None; returns None, so
    ``self._publisher = release(self._publisher)`` forgets it too."""
    if entity is None:
        return None
    if isinstance(entity, zenoh.Session) or not hasattr(entity, "undeclare"):
        entity.close()
    else:
        entity.undeclare()
    return None


class Reply(NamedTuple):
    """What is sent back to one query: ``payload`` as an ok reply, or an error reply."""

    payload: bytes
    error: bool = False


def send_reply(query: zenoh.Query, key: str, reply: Reply) -> None:
    """Send ``reply`` to ``query`` and drop the query; a reply the session can no longer send
    (closing) is logged, not raised."""
    try:
        if reply.error:
            query.reply_err(reply.payload)
        else:
            query.reply(key, reply.payload)
    except zenoh.ZError as exc:
        logger.warning("%s on %s not sent: %s", "error reply" if reply.error else "reply", key, exc)
    finally:
        query.drop()


class BusyError(HophyError, RuntimeError):
    """An endpoint refused a request because too many are already waiting (retry later)."""


class WorkerQueryable:
    """A queryable on ``key`` whose queries run ``answer(payload) -> bytes`` on ``executor``.

    The Zenoh thread only hands each query over.  A query that arrives while ``closing`` is
    set, or after the executor shut down, gets ``refuse(shutdown_error)``; an ``answer`` that
    raises is logged and gets ``refuse(exc)``; with ``max_pending`` set, a query that finds
    that many still waiting or running gets ``refuse(BusyError(…))`` at once.  Every query is
    answered exactly once: none is dropped.
    """

    def __init__(self, session: zenoh.Session, key: str, answer: Callable[[bytes], bytes], *,
                 executor: concurrent.futures.Executor,
                 refuse: Callable[[BaseException], Reply], shutdown_error: BaseException,
                 closing: threading.Event | None = None, max_pending: int | None = None) -> None:
        self.key = key
        self._answer = answer
        self._executor = executor
        self._refuse = refuse
        self._shutdown_error = shutdown_error
        self._closing = closing
        self._max_pending = max_pending
        self._pending = 0
        self._pending_lock = threading.Lock()
        #: queries refused because ``max_pending`` were waiting
        self.refused_busy = 0
        self._queryable: zenoh.Queryable | None = session.declare_queryable(
            key, self._on_query, complete=True)

    def undeclare(self) -> None:
        """Stop receiving queries.  Idempotent."""
        self._queryable = release(self._queryable)

    def _on_query(self, query: zenoh.Query) -> None:
        # Runs on a Zenoh thread: hand over at once, never block the runtime here.
        if self._closing is not None and self._closing.is_set():
            send_reply(query, self.key, self._refuse(self._shutdown_error))
            return
        with self._pending_lock:
            busy = self._max_pending is not None and self._pending >= self._max_pending
            if busy:
                self.refused_busy += 1
            else:
                self._pending += 1
        if busy:
            send_reply(query, self.key, self._refuse(BusyError(
                f"{self.key} is busy: {self._max_pending} requests are already waiting; "
                "retry in a moment")))
            return
        try:
            self._executor.submit(self._serve, query)
        except RuntimeError:  # the executor shut down
            self._done()
            send_reply(query, self.key, self._refuse(self._shutdown_error))

    def _done(self) -> None:
        with self._pending_lock:
            self._pending -= 1

    def _serve(self, query: zenoh.Query) -> None:
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b""
            reply = Reply(self._answer(raw))
        except Exception as exc:  # noqa: BLE001 - every failure becomes a refusal
            logger.warning("request on %s refused: %s: %s", self.key, type(exc).__name__, exc)
            reply = self._refuse(exc)
        finally:
            self._done()
        send_reply(query, self.key, reply)


def run_until_stopped(stop: threading.Event, *, ready: Callable[[], None] | None = None,
                      check: Callable[[], None] | None = None) -> None:
    """Block until ``stop`` is set; on the main thread SIGINT and SIGTERM set it too (the
    previous handlers are restored on return).  ``ready()`` runs once first; ``check()``
    every 0.2 s (raise from it to stop with an error)."""
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_a: stop.set())
    try:
        if ready is not None:
            ready()
        while not stop.wait(0.2):
            if check is not None:
                check()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def decode_json_request(data: bytes, max_bytes: int, what: str, hint: str = "") -> Any:
    """The JSON value of a request payload, refused with ``InputError`` when it is over
    ``max_bytes`` or not UTF-8 JSON; ``what`` names the request ("query request") and
    ``hint`` (optional) says what to send instead."""
    if len(data) > max_bytes:
        raise InputError(f"{what} of {len(data)} bytes is over the limit of {max_bytes}")
    try:
        return json.loads(bytes(data).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"{what} is not JSON ({exc}){'; ' + hint if hint else ''}") from None
