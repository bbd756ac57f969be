"""Arrays over memory-mapped files: advice to the kernel, and a file's pages mapped in place.

Derived data beside a store (cost banks, landmark tables) is read through ``np.load(...,
mmap_mode=...)``, so every process on a machine shares one copy in the page cache.  A
planner's live costs start as such a private (copy-on-write) map.  When many cells of a live
array must take the values another file holds at the same offsets (a banked weather level
over part of the map), :class:`FilePages` maps that file's pages over them instead of copying:
the pages stay shared and file-backed, and only the partial pages at the ends of a range are
copied into private memory.
"""

from __future__ import annotations

import ctypes
import mmap
import os
import sys

import numpy as np

__all__ = ["FilePages", "advise", "cached_share", "memmap_of", "read_in"]

#: Linux's ``MAP_FIXED`` (Python's ``mmap`` module does not export it).
_MAP_FIXED = 0x10
_PAGE = mmap.PAGESIZE
#: Bytes :func:`read_in` reads at a time.
_READ_CHUNK = 8 * 2**20
#: Fewest whole pages a range must hold to be mapped rather than copied (smaller ones cost
#: about as much to copy, and every mapping counts against the process's map limit).
MIN_MAP_PAGES = 8


def memmap_of(a: np.ndarray) -> np.memmap | None:
    """The ``np.memmap`` under ``a`` (itself, or reached through its ``base`` chain, as for
    ``np.asarray(memmap)`` and views), or None."""
    obj = a
    while obj is not None and getattr(obj, "_mmap", None) is None:
        obj = getattr(obj, "base", None)
    return obj if isinstance(obj, np.memmap) else None


def advise(m: np.ndarray, advice: str) -> None:
    """Give the kernel ``advice`` (``"MADV_WILLNEED"``, ``"MADV_DONTNEED"``, ...) about the
    memory map under ``m`` (an ``np.memmap``, or an array whose ``base`` chain reaches one); a
    no-op for other arrays or where the platform lacks it (advice only)."""
    mm = memmap_of(m)
    flag = getattr(mmap, advice, None)
    if mm is None or flag is None:
        return
    try:
        mm._mmap.madvise(flag)
    except (OSError, ValueError):
        pass


def _page_span(a: np.ndarray) -> tuple[int, int]:
    """(page-aligned start address, length in bytes) of the pages under ``a``'s data."""
    start = a.ctypes.data
    lo = start - start % _PAGE
    return lo, start + a.nbytes - lo


def cached_share(a: np.ndarray) -> float:
    """The share of the pages under ``a`` (a C-contiguous array over a memory-mapped file)
    that are in the page cache now (``mincore``): 1.0 where it cannot tell (not a file map,
    not Linux), so that callers then act as if the pages were there."""
    if _LIBC is None or memmap_of(a) is None or a.nbytes == 0 or not a.flags.c_contiguous:
        return 1.0
    lo, length = _page_span(a)
    pages = (length + _PAGE - 1) // _PAGE
    vec = (ctypes.c_ubyte * pages)()
    if _LIBC.mincore(ctypes.c_void_p(lo), ctypes.c_size_t(length), vec) != 0:
        return 1.0
    return float(np.frombuffer(vec, dtype=np.uint8).__and__(1).sum()) / pages


def read_in(a: np.ndarray) -> bool:
    """Read the file bytes under ``a`` (an array over a memory-mapped file) into the page
    cache, in order, 8 MB at a time, with the interpreter lock released: later page faults
    on them then find them there.  Nothing is mapped into this process, so its resident
    memory does not grow (the kernel's read-ahead for ``MADV_WILLNEED`` stops after a few
    MB).  Returns False for an array that is not a file map or a file that cannot be read."""
    mm = memmap_of(a)
    if mm is None or a.nbytes == 0 or not a.flags.c_contiguous:
        return False
    start = int(mm.offset) + (a.ctypes.data - mm.ctypes.data)
    buf = memoryview(bytearray(_READ_CHUNK))
    try:
        with open(mm.filename, "rb", buffering=0) as f:
            f.seek(start)
            left = a.nbytes
            while left > 0:
                got = f.readinto(buf[:min(left, _READ_CHUNK)])
                if not got:
                    break
                left -= got
    except OSError:
        return False
    return True


def _libc() -> ctypes.CDLL | None:
    """libc with ``mmap`` and ``mincore`` typed (ctypes releases the interpreter lock around
    each call), or None off Linux."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None
    libc.mmap.restype = ctypes.c_void_p
    libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int,
                          ctypes.c_int, ctypes.c_long]
    libc.mincore.restype = ctypes.c_int
    libc.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
    return libc


_LIBC = _libc()
_MMAP = None if _LIBC is None else _LIBC.mmap


class FilePages:
    """Copies rows of ``src`` (a C-contiguous array over a file, ``np.load(...,
    mmap_mode=...)``) into arrays of the same row layout, mapping the file's whole pages in
    place where the destination allows (:meth:`fill`).  Use as a context manager: the file
    stays open for the batch of fills."""

    def __init__(self, src: np.ndarray) -> None:
        self.src = src
        self.row_bytes = int(src.strides[0]) if src.ndim else 0
        mm = memmap_of(src)
        self._path = None if mm is None else mm.filename
        # byte offset in the file of src's row 0
        self._offset = (None if mm is None else
                        int(mm.offset) + (src.ctypes.data - mm.ctypes.data))
        self._fd: int | None = None
        self.rows_mapped = 0
        self.rows_copied = 0
        self.maps = 0  # mappings made

    def __enter__(self) -> "FilePages":
        if self._path is not None and _MMAP is not None and _src_mappable(self.src):
            try:
                self._fd = os.open(self._path, os.O_RDONLY)
            except OSError:
                self._fd = None
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def _can_map(self, dst: np.ndarray) -> bool:
        """True when ``dst`` is a private (copy-on-write) file map laid out like ``src`` and
        congruent with the file modulo the page size (its row ``i`` and the file's row ``i``
        start at the same offset within a page)."""
        if self._fd is None or dst.strides != self.src.strides or not dst.flags.c_contiguous:
            return False
        mm = memmap_of(dst)
        if mm is None or mm.mode != "c" or not dst.flags.writeable:
            return False
        return (dst.ctypes.data - self._offset) % _PAGE == 0 and _PAGE % self.row_bytes == 0

    def fill(self, dst: np.ndarray, lo: int, hi: int) -> int:
        """``dst[lo:hi] = src[lo:hi]``: the whole pages of the range are the file's own pages
        mapped copy-on-write over ``dst``'s (shared with the page cache; the private pages
        they replace are freed), the rest is copied.  Returns the rows mapped."""
        return self.fill_ranges(dst, [(lo, hi)])

    def fill_ranges(self, dst: np.ndarray, spans: "list[tuple[int, int]]",
                    max_maps: int | None = None) -> int:
        """:meth:`fill` for each ``(lo, hi)`` of ``spans`` (row ranges), with the arrays'
        addresses read once.  Each mapping splits the destination's map (the kernel counts
        them per process, ``vm.max_map_count``), so a range is mapped only when it holds at
        least ``MIN_MAP_PAGES`` whole pages, and at most ``max_maps`` ranges are (the rest
        are copied; :attr:`maps` counts the mappings made).  Returns the rows mapped."""
        if dst.shape[1:] != self.src.shape[1:] or dst.dtype != self.src.dtype:
            raise ValueError(f"FilePages: rows of {dst.dtype} {dst.shape[1:]} cannot take "
                             f"rows of {self.src.dtype} {self.src.shape[1:]}")
        rb = self.row_bytes
        contiguous = dst.flags.c_contiguous and self.src.flags.c_contiguous
        can_map = self._can_map(dst)
        d0 = dst.ctypes.data
        s0 = self.src.ctypes.data
        off0 = self._offset if can_map else 0
        prot = mmap.PROT_READ | mmap.PROT_WRITE
        flags = mmap.MAP_PRIVATE | _MAP_FIXED
        mapped = total = 0
        for lo, hi in spans:
            if hi <= lo:
                continue
            total += hi - lo
            start, end = d0 + lo * rb, d0 + hi * rb
            a = -(-start // _PAGE) * _PAGE
            b = end // _PAGE * _PAGE
            if can_map and b - a >= MIN_MAP_PAGES * _PAGE and \
                    (max_maps is None or self.maps < max_maps):
                got = _MMAP(a, b - a, prot, flags, self._fd, off0 + (a - d0))
                if got != a:  # MAP_FIXED failed before replacing anything
                    err = ctypes.get_errno()
                    raise OSError(err, f"mapping file pages in place failed: {os.strerror(err)}")
                ctypes.memmove(start, s0 + lo * rb, a - start)
                ctypes.memmove(b, s0 + (b - d0), end - b)
                mapped += (b - a) // rb
                self.maps += 1
            elif contiguous:
                ctypes.memmove(start, s0 + lo * rb, end - start)
            else:
                dst[lo:hi] = self.src[lo:hi]
        self.rows_mapped += mapped
        self.rows_copied += total - mapped
        return mapped


def _src_mappable(src: np.ndarray) -> bool:
    """True when ``src``'s rows can be mapped from its file: C-contiguous rows over an
    ``np.memmap`` of a named file."""
    mm = memmap_of(src)
    return (mm is not None and mm.filename is not None and src.ndim >= 1
            and src.flags.c_contiguous)
