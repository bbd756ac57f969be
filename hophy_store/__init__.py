"""HOPHY terrain store: ingest, hierarchy build, the DuckDB store, update operators, the bus."""
