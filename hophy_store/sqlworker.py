"""Read-only SQL in a child process under a memory budget (the store service's SQL endpoint).

DuckDB's ``memory_limit`` does not bound everything a query can build (long strings, lists,
results), and a result's size is only known once it exists.  So the service runs SQL in a
child process whose address space is capped with ``RLIMIT_AS`` at its size with a store
open plus the budget: an allocation past it fails inside that process (DuckDB reports "Out of Memory", the
request is refused, the worker keeps going) and the service's own memory never sees it.  A
worker that dies anyway is restarted and the request refused with the same message.

The child cannot open the served file (DuckDB's lock belongs to the writer), so it reads a
copy the service makes after a ``CHECKPOINT`` whenever the seq moved on (``StoreService``
does this on its worker thread, between updates).  The worker also turns the result into the
JSON reply itself, under the same cap, so the service only passes bytes through.

Protocol on the child's stdin/stdout: 8-byte little-endian length, then JSON (requests) or
one kind byte (``T`` reply body, ``E`` error JSON; lower case: the worker exits after this
reply, because memory its queries freed still holds half its budget) and the body (replies).
The parent starts a new worker for the next request.
"""

from __future__ import annotations

import json
import math
import os
import re
import resource
import selectors
import subprocess
import sys
import threading
import time
from typing import Any

from .errors import HophyError, InputError, ReadOnlyError

__all__ = ["DEFAULT_SQL_MEMORY_MB", "SqlWorker", "json_value", "sql_reply"]

#: Memory one SQL request may take (MiB of address space above the worker's idle size).
DEFAULT_SQL_MEMORY_MB = 512

_LEN = 8


def json_value(v: Any) -> Any:
    """``v`` as plain JSON: bytes as hex, NaN as null, infinities as "inf"/"-inf", unknown
    objects as their ``str``."""
    if isinstance(v, (bytes, bytearray)):
        return v.hex()
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if isinstance(v, (list, tuple)):
        return [json_value(x) for x in v]
    if isinstance(v, dict):
        return {str(k): json_value(x) for k, x in v.items()}
    return str(v)


def sql_reply(tab: Any, max_bytes: int) -> bytes:
    """The JSON reply ``{"columns", "rows"}`` of an Arrow table, refused over ``max_bytes``."""
    body = json.dumps({"columns": tab.column_names,
                       "rows": [json_value(list(r.values())) for r in tab.to_pylist()]}).encode()
    if len(body) > max_bytes:
        raise InputError(f"query returned {len(body)} bytes of JSON, over the limit of "
                         f"{max_bytes}; select fewer or smaller columns")
    return body


def _write(stream: Any, data: bytes) -> None:
    stream.write(len(data).to_bytes(_LEN, "little") + data)
    stream.flush()


def _budget_error(memory_mb: int, detail: str) -> InputError:
    return InputError(f"SQL request exceeded the memory budget of {memory_mb} MiB ({detail}); "
                      "select less, aggregate, or raise `hophy serve --sql-memory-mb`")


class SqlWorker:
    """A child process answering read-only SQL on store copies, within ``memory_mb``.

    :meth:`run` is thread-safe (one request at a time).  The child starts on first use and
    again after it died; :meth:`close` stops it.
    """

    def __init__(self, memory_mb: int = DEFAULT_SQL_MEMORY_MB, *, threads: int = 1) -> None:
        if not isinstance(memory_mb, int) or isinstance(memory_mb, bool) or memory_mb < 64:
            raise InputError(f"the SQL memory budget must be at least 64 MiB, got {memory_mb!r}")
        self.memory_mb = memory_mb
        self.threads = int(threads)
        self._proc: subprocess.Popen | None = None
        self._lock = threading.Lock()
        #: the child's address space (MiB) when it started
        self.baseline_mb: int | None = None
        self.restarts = 0

    def close(self) -> None:
        """Stop the child.  Idempotent."""
        with self._lock:
            self._stop()

    def _stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        for f in (proc.stdin, proc.stdout, proc.stderr):
            if f is not None:
                f.close()

    def _start(self) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-m", "hophy_store.sqlworker",
                                 str(self.memory_mb), str(self.threads)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL)
        self._proc = proc
        kind, body = self._read(proc, time.monotonic() + 60.0)
        if kind != b"T":
            self._stop()
            raise HophyError(f"the SQL worker did not start: {body[:200]!r}")
        self.baseline_mb = json.loads(body)["baseline_mb"]
        return proc

    def _read(self, proc: subprocess.Popen, deadline: float) -> tuple[bytes, bytes]:
        """One reply (kind, body); raises TimeoutError past ``deadline``, EOFError when the
        child died."""
        assert proc.stdout is not None
        fd = proc.stdout.fileno()
        buf = bytearray()
        need = _LEN
        length: int | None = None
        with selectors.DefaultSelector() as sel:
            sel.register(fd, selectors.EVENT_READ)
            while True:
                if len(buf) >= need:
                    if length is None:
                        length = int.from_bytes(buf[:_LEN], "little")
                        need = _LEN + length
                        continue
                    body = bytes(buf[_LEN:need])
                    return body[:1], body[1:]
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError
                if not sel.select(min(remaining, 1.0)):
                    continue
                chunk = os.read(fd, max(65536, need - len(buf)))
                if not chunk:
                    raise EOFError
                buf += chunk

    def run(self, db_path: str, query: str, *, max_rows: int, timeout_s: float,
            max_bytes: int) -> bytes:
        """The JSON reply of ``query`` on the store copy ``db_path``; raises the store's
        errors (``InputError``, ``ReadOnlyError``) and, past the budget, an ``InputError``
        saying so."""
        request = json.dumps({"path": str(db_path), "sql": query, "max_rows": int(max_rows),
                              "timeout_s": float(timeout_s), "max_bytes": int(max_bytes)})
        with self._lock:
            proc = self._proc if self._proc is not None and self._proc.poll() is None else None
            if proc is None:
                if self._proc is not None:
                    self._stop()
                    self.restarts += 1
                proc = self._start()
            assert proc.stdin is not None
            try:
                _write(proc.stdin, request.encode())
                kind, body = self._read(proc, time.monotonic() + timeout_s + 10.0)
            except (BrokenPipeError, EOFError):
                rc = proc.wait()
                self._stop()
                raise _budget_error(self.memory_mb, f"the SQL worker died, exit {rc}") from None
            except TimeoutError:
                self._stop()
                raise InputError(f"query exceeded the time limit of {timeout_s:g} s (the SQL "
                                 "worker did not stop and was restarted)") from None
            if kind in (b"t", b"e"):  # the worker retires after this answer
                self._stop()
                kind = kind.upper()
        if kind == b"T":
            return body
        err = json.loads(body)
        cls = {"ReadOnlyError": ReadOnlyError}.get(err.get("error"), InputError)
        raise cls(err.get("message", "SQL request refused"))


# -- the child ------------------------------------------------------------------------------------

def _vm_mb() -> int:
    with open("/proc/self/status") as f:
        m = re.search(r"VmSize:\s+(\d+)", f.read())
    return int(m.group(1)) // 1024 if m else 0


def _child(memory_mb: int, threads: int) -> None:
    from .store import (
        open_store,  # imported before the limit: it belongs to the idle size
    )

    out = sys.stdout.buffer
    inp = sys.stdin.buffer
    _write(out, b"T" + json.dumps({"baseline_mb": _vm_mb()}).encode())
    unlimited = resource.getrlimit(resource.RLIMIT_AS)
    store = None
    opened = None
    base: int | None = None
    while True:
        head = inp.read(_LEN)
        if len(head) < _LEN:
            return
        req = json.loads(inp.read(int.from_bytes(head, "little")))
        try:
            if opened != req["path"]:
                if store is not None:
                    store.close()
                    store = None
                store = open_store(req["path"])
                opened = req["path"]
                store.con.execute("SET enable_external_access = false")
                store.con.execute(f"SET threads = {threads}")
                store.con.execute(f"SET memory_limit = '{max(32, memory_mb // 2)}MB'")
            if base is None:
                # from here on the worker's address space stays within its size with a
                # store open plus the budget, whatever a query asks for
                base = _vm_mb()
                limit = (base + memory_mb) << 20
                resource.setrlimit(resource.RLIMIT_AS, (limit, unlimited[1]))
            tab = store.sql(req["sql"], max_rows=req["max_rows"], timeout_s=req["timeout_s"],
                            max_bytes=req["max_bytes"])
            body = sql_reply(tab, req["max_bytes"])
            del tab
            kind, reply = b"T", body
        except MemoryError:
            kind, reply = b"E", json.dumps({"error": "InputError", "message": str(
                _budget_error(memory_mb, "allocation refused"))}).encode()
        except HophyError as exc:
            msg = str(exc)
            if "Out of Memory" in msg or "bad allocation" in msg or "failed to allocate" in msg:
                msg = str(_budget_error(memory_mb, msg.splitlines()[0][:200]))
            kind, reply = b"E", json.dumps({"error": type(exc).__name__, "message": msg}).encode()
        # memory freed by a query can stay mapped; once it takes half the budget, retire
        # (lower-case kind: "answered, now exiting") so the next query gets a fresh worker
        retire = base is not None and _vm_mb() - base > memory_mb // 2
        _write(out, (kind.lower() if retire else kind) + reply)
        if retire:
            return


if __name__ == "__main__":
    _child(int(sys.argv[1]), int(sys.argv[2]))
