"""Landmark tables computed in a forked child process (Linux), written into memory the
parent shares.

A child made by ``fork`` sees the parent's memory as it was at that instant, copy-on-write:
the costs it reads are a consistent snapshot, however the parent changes them meanwhile, and
the pages it reads (a cost bank's mapped pages, say) become resident in the child, not in the
parent.  When the child exits, the parent holds the tables (in a shared anonymous mapping)
and nothing else: 4 bytes per cell per landmark.  A planner uses this for its context
landmarks (:meth:`planner.Planner.add_context_landmarks`).

Forking a process that runs other threads (the bus's, the search's second side) is safe
here because the child touches nothing those threads own.  It runs only compiled kernels,
which :class:`ForkedLandmarks` loads in the parent before forking (loading one in the child
could wait on a lock another thread held at the fork), it collects no garbage (a
finalizer could reach a socket), prints nothing, and leaves with ``os._exit``.  It dies with
its parent process (``PR_SET_PDEATHSIG``), and a child that fails or is killed leaves
the parent without tables, never with wrong ones: the parent reads the tables only after the
child exited with status 0 and marked them complete.
"""

from __future__ import annotations

import ctypes
import gc
import mmap
import os
import select
import signal
import sys
import threading
import time
import traceback
import warnings

import numpy as np

from hophy_store.errors import InputError

from .kernels.search import QCELLS
from .search import Landmarks, n_qblocks, place_landmarks, table_shape, yield_to_queries

#: Whether this platform can compute landmarks in a forked child (else a thread does).
FORK_AVAILABLE = sys.platform.startswith("linux") and hasattr(os, "fork")

_PR_SET_PDEATHSIG = 1
try:  # resolved here, not in the child: dlopen takes the loader's lock
    _prctl = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # pragma: no cover - not Linux
    _prctl = None

_ALIGN = 64
_ERROR_BYTES = 4096
_HEADER = 4  # float64: done flag, landmark count, finite_max, quantum_max
_DONE = 1.0
_warmed = False
_warm_lock = threading.Lock()


def _sections(nb: int, n: int) -> tuple[dict[str, int], int]:
    """Byte offsets of the shared block's parts for ``n`` landmarks on ``nb`` blocks."""
    sizes = {"header": _HEADER * 8, "error": _ERROR_BYTES, "cells": n * 8,
             "quant": 2 * nb * n * 2 * 8, "fwd": nb * n * QCELLS * 2,
             "rev": nb * n * QCELLS * 2}
    offsets, at = {}, 0
    for name, size in sizes.items():
        offsets[name] = at
        at += -(-size // _ALIGN) * _ALIGN
    return offsets, at


def _warm_kernels() -> None:
    """Run the child's code path once on a tiny grid, so that every kernel it calls is
    compiled (or loaded from numba's cache) in the parent before any fork."""
    global _warmed
    with _warm_lock:
        if _warmed:
            return
        shape = (8, 8)
        lay = np.ones((64, 8), dtype=np.float32)
        Landmarks.from_layouts((lay, lay.copy()), shape, n=1, placement="border", threads=1,
                               progress=False)
        _warmed = True


def unforked_empty(shape: int | tuple[int, ...], dtype, *, huge: bool = True) -> np.ndarray:
    """An uninitialised array in pages of its own that a forked child does not inherit
    (``MADV_DONTFORK``; a plain ``np.empty`` where that cannot be had).

    For the workspaces queries write at every search: pages a child shares copy-on-write
    are copied at the parent's first write to each while the child lives, which made the
    first queries beside a child 2.5 times as slow on zion-fine; pages it never had cost
    nothing.  A child must not touch such an array (it is not mapped there).

    ``huge`` (the default) asks for transparent huge pages (``MADV_HUGEPAGE``; Linux gives
    them to an anonymous map only when asked, as numpy asks for its own large arrays): a
    search reads its labels at random over the whole grid, and 2 MB pages spare it most
    of the address-translation misses of 4 kB ones."""
    dt = np.dtype(dtype)
    shape = (int(shape),) if np.isscalar(shape) else tuple(int(x) for x in shape)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if nbytes < mmap.PAGESIZE or not hasattr(mmap, "MADV_DONTFORK"):
        return np.empty(shape, dtype=dt)
    mm = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    advice = [mmap.MADV_DONTFORK]
    if huge and hasattr(mmap, "MADV_HUGEPAGE"):
        advice.append(mmap.MADV_HUGEPAGE)
    for flag in advice:
        try:
            mm.madvise(flag)
        except OSError:  # advice only (a kernel without huge pages refuses that one)
            pass
    return np.frombuffer(mm, dtype=dt).reshape(shape)


class ForkedLandmarks:
    """One child computing :meth:`Landmarks.from_layouts` on ``layouts`` as they are at
    construction (the fork).  :meth:`result` waits for it; :meth:`kill` stops it.  With
    ``head`` (tables on the same costs) the child's tables start with its columns and search
    for ``cells`` only, or without ``cells`` for those of ``n`` placed landmarks (``n``
    counting head's) that head does not hold."""

    def __init__(self, layouts: tuple[np.ndarray, np.ndarray], shape: tuple[int, int],
                 n: int, *, placement: str = "border", cells: np.ndarray | None = None,
                 threads: int = 2, meta: dict[str, str] | None = None,
                 head: Landmarks | None = None) -> None:
        if not FORK_AVAILABLE:
            raise InputError("landmarks in a forked child need Linux (os.fork); "
                             "compute them in a thread (Landmarks.from_layouts) instead")
        k = head.n_landmarks if head is not None else 0
        if cells is not None:
            cells = np.asarray(cells, dtype=np.int64).ravel()
            n_total = cells.size + k
        else:  # placed in the child; with a head, n counts its landmarks
            n_total = int(n)
            if head is not None and n_total <= k:
                raise InputError(f"{n_total} placed landmarks add none to the {k} already "
                                 "computed: ask for more")
        if n_total - k < 1:
            raise InputError(f"need at least one landmark, got n={n}")
        if head is not None and head.shape != (int(shape[0]), int(shape[1])):
            raise InputError(f"head must be Landmarks on this grid {tuple(shape)}, got "
                             f"{head.shape}")
        self._head = head  # read by the child (its columns come first), not kept after
        _warm_kernels()
        self.shape = (int(shape[0]), int(shape[1]))
        self.n = n_total
        self._nb = n_qblocks(self.shape)
        self._off, size = _sections(self._nb, self.n)
        self._mm = mmap.mmap(-1, size)  # shared and anonymous: the child writes, we read
        self._t0 = time.perf_counter()
        self._status: int | None = None
        self._meta = dict(meta or {})
        self.error = ""  # what the child reported when it failed
        parent = os.getpid()
        with warnings.catch_warnings():  # Python 3.12+ warns of forking beside threads
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
        if pid == 0:  # pragma: no cover - the child (its coverage is not collected)
            self._child(parent, layouts, placement, cells, threads, meta)
        self._head = None
        self.pid = pid
        try:
            self._pidfd = os.pidfd_open(pid)
        except (AttributeError, OSError):
            self._pidfd = None

    def _view(self, name: str, dtype, count: int) -> np.ndarray:
        return np.frombuffer(self._mm, dtype=dtype, count=count, offset=self._off[name])

    def _table_view(self, name: str, n_landmarks: int) -> np.ndarray:
        """The shared block's ``fwd`` or ``rev`` table of ``n_landmarks`` landmarks."""
        shape = table_shape(self.shape, n_landmarks)
        return self._view(name, np.uint16, int(np.prod(shape))).reshape(shape)

    def _child(self, parent: int, layouts, placement: str, cells: np.ndarray | None,
               threads: int, meta: dict[str, str] | None
               ) -> None:  # pragma: no cover - runs in the child
        code = 1
        try:
            gc.disable()
            if _prctl is not None:
                _prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
            if os.getppid() != parent:  # the parent went before the signal was armed
                os._exit(1)
            yield_to_queries()
            head = self._head
            if cells is None:
                cells = place_landmarks(layouts, self.shape, self.n, placement, beyond=head)
            L = int(cells.size) + (head.n_landmarks if head is not None else 0)
            if L > self.n:
                raise RuntimeError(f"placement gave {L} landmarks for {self.n} places")
            # written straight into the shared block: no second copy of the tables
            out = (self._table_view("fwd", L), self._table_view("rev", L),
                   self._view("quant", np.float64, 2 * self._nb * L * 2)
                   .reshape(2, self._nb, L, 2))
            lm = Landmarks.from_layouts(layouts, self.shape, cells=cells, threads=threads,
                                        progress=False, background=True, meta=meta, out=out,
                                        head=head)
            self._view("cells", np.int64, L)[:] = lm.cells
            head = self._view("header", np.float64, _HEADER)
            head[1:] = (L, float(lm.meta["finite_max"]), float(lm.meta["quantum_max"]))
            head[0] = _DONE
            code = 0
        except BaseException:
            try:
                msg = traceback.format_exc().encode("utf-8", "replace")[-_ERROR_BYTES:]
                self._mm[self._off["error"]:self._off["error"] + len(msg)] = msg
            except BaseException:
                pass
        finally:
            os._exit(code)

    def _reap(self, block: bool) -> bool:
        """Collect the child's exit status; True once it has exited."""
        if self._status is not None:
            return True
        pid, status = os.waitpid(self.pid, 0 if block else os.WNOHANG)
        if pid == 0:
            return False
        self._status = status
        if self._pidfd is not None:
            os.close(self._pidfd)
            self._pidfd = None
        return True

    def kill(self) -> None:
        """Stop the child (if it still runs) and collect it."""
        if self._status is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self._reap(block=True)

    def result(self, cancel: threading.Event | None = None,
               timeout_s: float | None = None) -> Landmarks | None:
        """Wait for the child and return its tables, or None when it failed, was killed, or
        ``cancel`` was set or ``timeout_s`` passed first (the child is then killed;
        :attr:`error` says why)."""
        if self._mm is None:  # asked before: the tables went to that caller
            raise InputError("this child's result was taken already; keep the tables "
                             "the first call returned")
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._reap(block=False):
            if cancel is not None and cancel.is_set():
                self.kill()
                self.error = "cancelled"
                return None
            if deadline is not None and time.monotonic() >= deadline:
                self.kill()
                self.error = f"no tables after {timeout_s:.0f} s: the child was killed"
                return None
            if self._pidfd is not None:  # wakes when the child exits
                select.select([self._pidfd], [], [], 0.05)
            else:
                time.sleep(0.02)
        lm = self._tables()
        self._mm = None  # the tables' arrays keep what they map: they go with the tables
        return lm

    def _tables(self) -> Landmarks | None:
        status = self._status
        head = self._view("header", np.float64, _HEADER)
        if not (os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0 and head[0] == _DONE):
            raw = bytes(self._mm[self._off["error"]:self._off["error"] + _ERROR_BYTES])
            why = raw.rstrip(b"\0").decode("utf-8", "replace").strip()
            if os.WIFSIGNALED(status):
                why = f"killed by signal {os.WTERMSIG(status)}" + (f": {why}" if why else "")
            self.error = why or f"exited with status {os.waitstatus_to_exitcode(status)}"
            return None
        L = int(head[1])
        meta = {**self._meta, "finite_max": repr(float(head[2])),
                "quantum_max": repr(float(head[3]))}
        return Landmarks(self.shape, self._view("cells", np.int64, L).copy(),
                         self._table_view("fwd", L), self._table_view("rev", L),
                         self._view("quant", np.float64, 2 * self._nb * L * 2)
                         .reshape(2, self._nb, L, 2),
                         time.perf_counter() - self._t0, meta)
