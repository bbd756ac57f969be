"""Per-cell layer writes driven by per-node values (context changes applied to a planner)."""

from __future__ import annotations

import numba as nb
import numpy as np


#: Below this many cells one thread is faster than waking the pool (and a busy machine's
#: other processes).
PARALLEL_MIN_CELLS = 1 << 20


def fill_from_nodes(values: np.ndarray, node_of_cell: np.ndarray, out: np.ndarray,
                    lo: int, hi: int, missing: float) -> None:
    """``out[i] = values[node_of_cell[i]]`` for flat cells ``lo <= i < hi``; ``missing`` where
    the cell has no node (-1)."""
    if hi - lo >= PARALLEL_MIN_CELLS:
        _fill_parallel(values, node_of_cell, out, lo, hi, missing)
    else:
        _fill_serial(values, node_of_cell, out, lo, hi, missing)


@nb.njit(cache=True, parallel=True)
def _fill_parallel(values, node_of_cell, out, lo, hi, missing):
    for i in nb.prange(lo, hi):
        k = node_of_cell[i]
        out[i] = values[k] if k >= 0 else missing


@nb.njit(cache=True)
def _fill_serial(values, node_of_cell, out, lo, hi, missing):
    for i in range(lo, hi):
        k = node_of_cell[i]
        out[i] = values[k] if k >= 0 else missing
