"""Prepare a store for fast exact queries: the per-agent cost bank and landmark tables beside
it (``<store>.alt/``)."""

from __future__ import annotations

import os
import time
from typing import Sequence

from hophy_store.errors import InputError
from hophy_store.store import open_store

from .costs import CostModel
from .planner import Planner, PlannerConfig
from .search import DEFAULT_LANDMARKS

__all__ = ["prepare_cost_bank", "prepare_landmarks", "prepare_store"]


def prepare_store(store: str | os.PathLike, cost_model: CostModel,
                  agents: Sequence[str] | None = None, *, landmarks: int = DEFAULT_LANDMARKS,
                  cost_bank: bool = True, progress: bool = False) -> dict[str, dict[str, float]]:
    """What ``hophy build`` does after the store: each agent's cost bank (unless
    ``cost_bank=False``), then its ``landmarks`` landmark tables (computed on the bank's dry
    costs).  Returns ``{"cost_bank": seconds per agent, "landmarks": seconds per agent}``."""
    bank = prepare_cost_bank(store, cost_model, agents, progress=progress) if cost_bank else {}
    return {"cost_bank": bank,
            "landmarks": prepare_landmarks(store, cost_model, agents, landmarks,
                                           progress=progress)}


def prepare_cost_bank(store: str | os.PathLike, cost_model: CostModel,
                      agents: Sequence[str] | None = None, *,
                      progress: bool = False) -> dict[str, float]:
    """Write the cost bank (the whole grid's directed costs dry, in light and in medium rain;
    :mod:`planner.costbank`) of each of ``agents`` (default: every agent in the store);
    returns the seconds each agent took."""
    out: dict[str, float] = {}
    with open_store(store) as s:
        names = list(agents) if agents else [a.name for a in s.agents()]
        for name in names:
            planner = Planner(s, cost_model, name, landmarks=None,
                              config=PlannerConfig(cost_bank=False))
            out[name] = round(planner.build_cost_bank(progress=progress), 2)
    return out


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
