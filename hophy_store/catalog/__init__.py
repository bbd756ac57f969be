"""The shipped agent catalog (``agents.toml``), package data read by
:func:`hophy_store.agentspec.shipped_agents`."""
