"""Prepare a store for fast exact queries: the per-agent landmark tables beside it."""

from __future__ import annotations

import os
import time
from typing import Sequence

from hophy_store.errors import InputError
from hophy_store.store import open_store

from .costs import CostModel
from .planner import Planner
from .search import DEFAULT_LANDMARKS

__all__ = ["prepare_landmarks"]


def prepare_landmarks(store: str | os.PathLike, cost_model: CostModel,
                      agents: Sequence[str] | None = None, n: int = DEFAULT_LANDMARKS, *,
                      progress: bool = False) -> dict[str, float]:
    """Compute and save ``n`` landmark tables for each of ``agents`` (default: every agent in
    the store) on its as-built costs; returns the seconds each agent took.  ``n = 0`` does
    nothing (queries then use the octile bound)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise InputError(f"landmarks must be an integer >= 0, got {n!r}")
    if n == 0:
        return {}
    out: dict[str, float] = {}
    with open_store(store) as s:
        names = list(agents) if agents else [a.name for a in s.agents()]
        for name in names:
            t = time.perf_counter()
            planner = Planner(s, cost_model, name, landmarks=None)
            planner.build_landmarks(n, progress=progress, save=True)
            out[name] = round(time.perf_counter() - t, 2)
    return out
