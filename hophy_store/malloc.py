"""The C allocator's settings for the long-running processes (a store service, an agent).

glibc's ``malloc`` gives every thread that allocates its own arena (up to eight per core)
and raises its threshold for serving a block from ``mmap`` each time a large block is
freed, up to 32 MB.  A process whose zenoh, numba and Python threads allocate and free
arrays of a few MB each keeps those freed blocks inside 64 MB arenas, one per thread: on
zion-xl an agent after 100 queries had 766 MB resident in 23 arenas, and capping the arenas
alone took about 600 MB off its anonymous memory.  :func:`tune_malloc`
caps the arenas and fixes the threshold, so freed arrays of ``MMAP_THRESHOLD`` or more go
back to the system at once.  It changes the whole process, so the command line calls it for
``hophy serve`` and ``hophy agent``; a library import never does.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["ARENAS", "MMAP_THRESHOLD", "release_free_memory", "tune_malloc"]

#: Arenas the process may use (glibc's default: 8 per core).
ARENAS = 2
#: Blocks of this many bytes or more are mapped on their own and unmapped when freed.
MMAP_THRESHOLD = 1 << 20
#: Free memory at the top of a heap past this is given back to the system.
TRIM_THRESHOLD = 16 << 20

# mallopt parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
        libc.mallopt  # noqa: B018 - glibc only (musl has no mallopt)
        return libc
    except (OSError, AttributeError):
        return None


def tune_malloc() -> bool:
    """Cap the arenas and fix the mmap and trim thresholds (see the module docstring);
    False where the C library is not glibc (nothing changed).  Call it early, before the
    process starts its threads: arenas made before it stay."""
    libc = _libc()
    if libc is None:
        return False
    ok = bool(libc.mallopt(_M_ARENA_MAX, ARENAS))
    ok &= bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))
    ok &= bool(libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return ok


def release_free_memory() -> None:
    """Give the free pages inside the heaps back to the system (``malloc_trim``), after a
    large piece of work that freed much (a snapshot decoded, a planner built)."""
    libc = _libc()
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)
