"""HOPHY agents: vehicle models, the learned traversal cost, mission planning, agent processes."""
