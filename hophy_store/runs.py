"""Runs of cell ids: half-open id ranges ``[lo, hi)`` of consecutive cells.

The store keeps blocked cells and cell change rows as runs (a blockage of a polygon is a few
runs per raster row).  :func:`cell_runs` encodes rows as runs, :func:`expand_runs` decodes
them; both :mod:`hophy_store.store` and :mod:`hophy_store.changes` use them.
"""

from __future__ import annotations

import numpy as np

from .arrays import ranges
from .errors import InputError

__all__ = ["cell_runs", "expand_runs", "nan_equal"]


def nan_equal(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Elementwise equality that counts two NaNs as equal."""
    return (a == b) | (np.isnan(a) & np.isnan(b))


def cell_runs(ids: np.ndarray, *values: np.ndarray) -> tuple[np.ndarray, ...]:
    """Run-length encode cell rows: ``(lo, hi, *run_values)``, each run the half-open id range
    ``[lo, hi)`` of consecutive rows whose ids step by one and whose ``values`` agree.

    Rows are taken in the order given (canonical change rows and sorted cell ids make the
    fewest runs); :func:`expand_runs` inverts it exactly."""
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size == 0:
        return (np.zeros(0, np.int64), np.zeros(0, np.int64), *(np.asarray(v)[:0] for v in values))
    brk = ids[1:] != ids[:-1] + 1
    for v in values:
        v = np.asarray(v)
        if v.dtype.kind == "f":
            brk |= ~nan_equal(v[1:], v[:-1])
        else:
            brk |= v[1:] != v[:-1]
    heads = np.concatenate([[0], np.flatnonzero(brk) + 1])
    ends = np.concatenate([heads[1:], [ids.size]])
    return (ids[heads], ids[ends - 1] + 1, *(np.asarray(v)[heads] for v in values))


def expand_runs(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(cell ids, run index of each)`` for half-open runs ``[lo, hi)``, in run order."""
    lo = np.asarray(lo, dtype=np.int64)
    n = np.asarray(hi, dtype=np.int64) - lo
    if n.size and n.min() < 1:
        raise InputError("cell runs must be non-empty (hi > lo)")
    return ranges(lo, lo + n), np.repeat(np.arange(n.size), n)
