"""SQL DDL of the HOPHY store, shipped as package data (``hophy_store.schema``)."""
