"""Compiled hot loops (numba, ``cache=True``): typed flat arrays in, typed arrays out.

- ``search``: exact directed 8-connected A* / Dijkstra on per-direction cost arrays
- ``corridor``: raster corridor masks around a route
- ``cost``: the traversal-cost MLP evaluated over windows or cell sets

No module here imports duckdb, zenoh or torch.
"""

import threading

from numba import njit


@njit(cache=True, nogil=True)
def _first_dispatch(x):
    return x + 1


def warm_in_background() -> threading.Thread:
    """Start numba's one-time set-up (its typing registries, loaded on the first call of any
    compiled function: about 0.4 s) on a daemon thread, so it overlaps work that releases the
    GIL, such as reading a store; returns the thread."""
    t = threading.Thread(target=_first_dispatch, args=(1,), name="hophy-numba-warm", daemon=True)
    t.start()
    return t
