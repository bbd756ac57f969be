"""Integer index arrays: CSR grouping, concatenated id ranges and sorted distinct ids.

A CSR grouping of rows by an integer key ``0..n-1`` is a pointer array ``ptr`` (int64,
``n + 1``) and the rows in key order: key ``i`` owns positions ``ptr[i]:ptr[i + 1]``.
Every package builds its graphs, node -> cell and node -> tile indexes with these helpers.
"""

from __future__ import annotations

import numpy as np

__all__ = ["csr", "csr_gather", "csr_ptr", "distinct_count", "drop_repeats", "lengths_ptr",
           "ranges", "sorted_distinct"]


def csr_ptr(sorted_keys: np.ndarray, n: int) -> np.ndarray:
    """Row pointers (int64, ``n + 1``) of ascending keys: ``ptr[i]`` = how many keys are < i."""
    return np.searchsorted(sorted_keys, np.arange(n + 1)).astype(np.int64)


def lengths_ptr(lens: np.ndarray) -> np.ndarray:
    """Row pointers (int64, ``len(lens) + 1``) of consecutive rows of ``lens`` entries each."""
    lens = np.asarray(lens, dtype=np.int64)
    ptr = np.zeros(lens.size + 1, dtype=np.int64)
    np.cumsum(lens, out=ptr[1:])
    return ptr


def csr(keys: np.ndarray, n: int, minor: np.ndarray | None = None
        ) -> tuple[np.ndarray, np.ndarray]:
    """``(ptr, order)`` grouping rows by ``keys`` in 0..n-1: ``order`` (int64) sorts the rows
    by key, stably or by ``minor`` within a key; key ``i``'s rows are ``order[ptr[i]:ptr[i+1]]``."""
    keys = np.asarray(keys)
    order = np.argsort(keys, kind="stable") if minor is None else np.lexsort((minor, keys))
    return csr_ptr(keys[order], n), order.astype(np.int64, copy=False)


def ranges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The integers (int64) of the half-open ranges ``[lo[i], hi[i])`` concatenated in order."""
    lo = np.asarray(lo, dtype=np.int64)
    lens = np.asarray(hi, dtype=np.int64) - lo
    total = int(lens.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    return np.repeat(lo - np.cumsum(lens) + lens, lens) + np.arange(total, dtype=np.int64)


def csr_gather(ptr: np.ndarray, values: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The ``values`` of CSR rows ``rows`` concatenated, row by row."""
    rows = np.asarray(rows, dtype=np.int64)
    return values[ranges(ptr[rows], ptr[rows + 1])]


def drop_repeats(sorted_values: np.ndarray) -> np.ndarray:
    """The distinct values of an ascending array (the first of each run of equal values)."""
    a = sorted_values
    return a[np.r_[True, a[1:] != a[:-1]]] if a.size else a


def sorted_distinct(ids: np.ndarray) -> np.ndarray:
    """Sorted distinct integers of ``ids``, in their dtype: a mark over their span when it is
    small next to their count (no sort), else a sort (it beats numpy's hashing unique here)."""
    ids = np.asarray(ids)
    if ids.size == 0:
        return ids[:0].copy()
    lo, hi = int(ids.min()), int(ids.max())
    if hi - lo < 16 * ids.size:
        mark = np.zeros(hi - lo + 1, dtype=bool)
        mark[ids - lo] = True
        return (np.flatnonzero(mark) + lo).astype(ids.dtype)
    return drop_repeats(np.sort(ids))


def distinct_count(ids: np.ndarray) -> int:
    """Number of distinct integers in ``ids``."""
    return int(sorted_distinct(ids).size)
