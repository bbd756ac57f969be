"""Compiled hot loops (numba, ``cache=True``): typed flat arrays in, typed arrays out.

- ``search``: exact directed 8-connected A* / Dijkstra on per-direction cost arrays
- ``corridor``: raster corridor masks around a route
- ``cost``: the traversal-cost MLP evaluated over windows or cell sets

No module here imports duckdb, zenoh or torch.
"""
