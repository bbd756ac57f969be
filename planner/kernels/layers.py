"""Per-cell layer writes driven by per-node values (context changes applied to a planner)."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, parallel=True)
def fill_from_nodes(values: np.ndarray, node_of_cell: np.ndarray, out: np.ndarray,
                    lo: int, hi: int, missing: float) -> None:
    """``out[i] = values[node_of_cell[i]]`` for flat cells ``lo <= i < hi``; ``missing`` where
    the cell has no node (-1)."""
    for i in nb.prange(lo, hi):
        k = node_of_cell[i]
        out[i] = values[k] if k >= 0 else missing
