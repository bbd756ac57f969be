"""HOPHY: hierarchical off-road path and mission planning over real terrain."""
