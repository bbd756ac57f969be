"""HOPHY terrain store: ingest, hierarchy build, the DuckDB store, update operators, the bus.

The two entry points::

    import hophy_store
    report = hophy_store.build("g.duckdb", map_name="gardiner")  # with the shipped agents
    with hophy_store.open("g.duckdb") as store:
        print(store.info())
"""

from .agentspec import AgentSpec, shipped_agents
from .errors import (HophyError, InputError, NotFoundError, RasterError, ReadOnlyError,
                     SchemaVersionError, StoreError)
from .pipeline import BuildReport, build
from .store import Store, open_store

open = open_store  # noqa: A001  (hophy_store.open(path) mirrors the design's API)

__all__ = ["AgentSpec", "BuildReport", "HophyError", "InputError", "NotFoundError",
           "RasterError", "ReadOnlyError", "SchemaVersionError", "Store", "StoreError", "build",
           "open", "open_store", "shipped_agents"]
