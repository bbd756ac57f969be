"""A binary min-heap of (float key, int value) pairs in two preallocated arrays."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def heap_push(keys: np.ndarray, vals: np.ndarray, size: int, key: float, val: int) -> int:
    """Insert ``(key, val)`` into a heap of ``size`` entries; returns the new size."""
    i = size
    keys[i] = key
    vals[i] = val
    while i > 0:
        p = (i - 1) >> 1
        if keys[p] <= keys[i]:
            break
        keys[p], keys[i] = keys[i], keys[p]
        vals[p], vals[i] = vals[i], vals[p]
        i = p
    return size + 1


@nb.njit(cache=True)
def heap_pop(keys: np.ndarray, vals: np.ndarray, size: int) -> int:
    """Remove the smallest entry (read ``keys[0]`` / ``vals[0]`` first); returns the new size."""
    size -= 1
    keys[0] = keys[size]
    vals[0] = vals[size]
    i = 0
    while True:
        a = 2 * i + 1
        if a >= size:
            break
        c = a
        if a + 1 < size and keys[a + 1] < keys[a]:
            c = a + 1
        if keys[i] <= keys[c]:
            break
        keys[c], keys[i] = keys[i], keys[c]
        vals[c], vals[i] = vals[i], vals[c]
        i = c
    return size
