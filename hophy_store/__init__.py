"""HOPHY terrain store: ingest, hierarchy build, the DuckDB store, update operators, the bus.

The two entry points::

    import hophy_store
    report = hophy_store.build("g.duckdb", map_name="gardiner")  # with the shipped agents
    with hophy_store.open("g.duckdb") as store:
        print(store.info())
"""

from __future__ import annotations

import importlib
from typing import Any

from .errors import (HophyError, InputError, NotFoundError, RasterError, ReadOnlyError,
                     SchemaVersionError, StoreError)

#: Public name -> submodule, imported on first use: ``import hophy_store`` (and so every
#: subpackage import and the command line) does not pay for ingest and the hierarchy build
#: (rasterio, scipy.sparse.csgraph) when it only opens a store.
_LAZY = {"AgentSpec": "agentspec", "shipped_agents": "agentspec", "BuildReport": "pipeline",
         "build": "pipeline", "Store": "store", "open_store": "store"}


def __getattr__(name: str) -> Any:
    if name == "open":
        name_in_module, module = "open_store", "store"
    elif name in _LAZY:
        name_in_module, module = name, _LAZY[name]
    else:
        raise AttributeError(f"module 'hophy_store' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name_in_module)
    globals()[name] = value
    return value


__all__ = ["AgentSpec", "BuildReport", "HophyError", "InputError", "NotFoundError",
           "RasterError", "ReadOnlyError", "SchemaVersionError", "Store", "StoreError", "build",
           "open", "open_store", "shipped_agents"]
