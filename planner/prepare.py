"""Prepare a store for fast exact queries: the per-agent cost bank and landmark tables beside
it (``<store>.alt/``)."""

from __future__ import annotations

import gc
import os
import time
from typing import Callable, Sequence

from hophy_store.errors import InputError
from hophy_store.store import open_store

from .bidirectional import warm_bidirectional
from .costbank import LEVELS
from .costs import CostModel
from .planner import Planner, PlannerConfig
from .landmarks import DEFAULT_RAIN_LANDMARKS, default_rain_landmarks
from .search import DEFAULT_LANDMARKS, incoming_layout

__all__ = ["cost_bank_seconds", "prepare_cost_bank", "prepare_landmarks",
           "prepare_rain_landmarks", "prepare_store", "warm_compose", "warm_kernels"]


def prepare_store(store: str | os.PathLike, cost_model: CostModel,
                  agents: Sequence[str] | None = None, *, landmarks: int = DEFAULT_LANDMARKS,
                  cost_bank: bool = True, rain_tables: int | None = None,
                  progress: bool = False) -> dict[str, dict[str, float]]:
    """What ``hophy build`` does after the store, first the store's layer cache
    (:mod:`hophy_store.derived`) when it is missing or stale: each agent's cost bank's dry
    level (unless ``cost_bank=False``), then its ``landmarks`` landmark tables (on those
    costs), then :func:`warm_kernels`: from here on the store is query-ready.  Then each
    agent's bank's rain levels, which planners already running take at their next change
    (until then a rain scores its tiles), and last each agent's ``rain_tables`` landmarks
    per level on a light and on a medium rain over the whole map
    (:func:`prepare_rain_landmarks`; 0: none; None:
    :func:`planner.landmarks.default_rain_landmarks` of the grid), which planners already
    running pick up at the next whole-map rain.  Returns ``{"cost_bank": seconds per
    agent, "landmarks": seconds per agent, "rain_cost_bank": seconds per agent,
    "rain_landmarks": {"n": per level, "s": seconds per agent}, "warm_kernels": {"s":
    seconds}, "layer_cache": {"s": seconds}, "query_ready": {"s": seconds}}``."""
    t = time.perf_counter()
    with open_store(store) as s:
        s.ensure_layer_cache()
        n_cells = s.grid.n_cells
    if rain_tables is None:
        rain_tables = default_rain_landmarks(n_cells, landmarks)
    _check_count("rain_tables", rain_tables)
    layer_s = round(time.perf_counter() - t, 2)
    bank = prepare_cost_bank(store, cost_model, agents, levels=("dry",),
                             progress=progress) if cost_bank else {}
    out = {"cost_bank": bank,
           "landmarks": prepare_landmarks(store, cost_model, agents, landmarks,
                                          progress=progress)}
    out["warm_kernels"] = {"s": warm_kernels(store, cost_model)}
    out["layer_cache"] = {"s": layer_s}
    out["query_ready"] = {"s": round(time.perf_counter() - t, 2)}
    out["rain_cost_bank"] = {}
    if cost_bank:
        out["rain_cost_bank"] = prepare_cost_bank(store, cost_model, agents,
                                                  levels=LEVELS[1:], progress=progress)
        out["warm_kernels"]["compose_s"] = warm_compose(store, cost_model)
    n_rain = rain_tables if landmarks else 0
    out["rain_landmarks"] = {"n": n_rain, "s": prepare_rain_landmarks(
        store, cost_model, agents, n_rain, progress=progress)}
    return out


def cost_bank_seconds(prep: dict) -> dict[str, float]:
    """Each agent's seconds for its whole cost bank in a :func:`prepare_store` result: the
    dry level before the store was query-ready and the rain levels after."""
    rain = prep.get("rain_cost_bank", {})
    return {a: round(t + rain.get(a, 0.0), 2) for a, t in prep["cost_bank"].items()}


def warm_kernels(store: str | os.PathLike, cost_model: CostModel) -> float:
    """Compile (into numba's on-disk cache) the search and cost kernels a planner on this
    store runs, with the argument types it runs them with, so the first query of the first
    process after an install does not compile them: one whole-grid query, one forward A*,
    the cost model on a few cells.  Returns the seconds spent (mostly compiling, once)."""
    import numpy as np

    from .kernels.layers import mark_tiles_near, warm_fill_from_nodes

    t = time.perf_counter()
    with open_store(store) as s:
        agents = [a.name for a in s.agents()]
    if not agents:
        return 0.0
    planner = Planner(str(store), cost_model, agents[0])
    free = planner.inputs.valid & ~planner.inputs.blocked
    rows = np.flatnonzero(free.any(axis=1))
    if rows.size:
        r = int(rows[rows.size // 2])  # two nearby cells of one row: a short query still
        cols = np.flatnonzero(free[r])  # runs every kernel
        a, b = (r, int(cols[0])), (r, int(cols[min(5, cols.size - 1)]))
        planner.query(a, b)
        planner.query(a, b, method="astar", heuristic="octile")
        warm_bidirectional(plain=False)  # the search with a cut (a blockage's), here and now
        flat = (r * planner.grid.width + cols[:4]).astype(np.int64)
        cost_model.cell_costs(planner.inputs, planner.agent, flat)
        cost_model.move_costs(planner.inputs, planner.agent, flat, np.arange(flat.size) % 8)
        planner.costs.whole_map_level()  # what applying a whole-map rain runs first
        # what context landmarks make first, on their thread
        incoming_layout(np.ones((64, 8), dtype=np.float32), (8, 8), parallel=False)
        # what a change runs first: the tiles near changed cells, the friction layer's write
        costs = planner.costs
        mark_tiles_near(np.zeros(0, dtype=np.int64), *planner.grid.shape, costs.tile,
                        costs.ntx, np.zeros(costs.ready.size, dtype=np.bool_))
        snap = planner.snapshot
        warm_fill_from_nodes(snap.state.friction_factor.astype(np.float32),
                             snap.hierarchy.node_of_cell.reshape(-1),
                             planner.inputs.friction.reshape(-1))
        _warm_compose(planner)
    planner.close()
    return round(time.perf_counter() - t, 2)


def warm_compose(store: str | os.PathLike, cost_model: CostModel) -> float:
    """:func:`warm_kernels`' part for composing tiles at the edge of an area of rain, run
    again once the cost bank holds its rain levels (the kernels are compiled for the number
    of levels they compose from).  Returns the seconds spent."""
    t = time.perf_counter()
    with open_store(store) as s:
        agents = [a.name for a in s.agents()]
    if agents:
        planner = Planner(str(store), cost_model, agents[0])
        _warm_compose(planner)
        planner.close()
    return round(time.perf_counter() - t, 2)


def _warm_compose(planner: Planner) -> None:
    """Compose one tile and one box of tiles from the planner's bank's levels, and find the
    level of a dropped tile: what rain over an area runs first."""
    import numpy as np

    from .costbank import compose_boxes, compose_tile
    from .kernels.layers import unheld_moves

    costs = planner.costs
    bank = costs.bank
    if bank is None:
        return
    side = min(bank.tile, *planner.grid.shape)
    scratch = np.empty((side, side, 8), dtype=np.float32).transpose(2, 0, 1)  # as live
    inp = planner.inputs
    compose_tile(bank, inp.friction, inp.landcover, 0, 0, scratch)
    box = np.array([[0, side, 0, side]], dtype=np.int64)
    unheld = np.zeros((1, side, side), dtype=np.uint8)
    compose_boxes(bank, inp.friction, inp.landcover, box, scratch, unheld, ["dry"])
    unheld_moves(unheld, box, planner.grid.shape[1])
    costs._keys_of(np.zeros((1, 2), dtype=np.int64))  # which level a dropped tile is


def _each_agent(store: str | os.PathLike, cost_model: CostModel,
                agents: Sequence[str] | None, work: Callable[[Planner], object],
                **options: object) -> dict[str, float]:
    """Run ``work`` on a planner (``options`` to :class:`Planner`) for each of ``agents``
    (default: every agent in the store) in turn, each planner closed and freed before the
    next is made, so that one agent's costs and tables at a time are in memory; returns the
    seconds each agent took."""
    out: dict[str, float] = {}
    with open_store(store) as s:
        names = list(agents) if agents else [a.name for a in s.agents()]
        for name in names:
            t = time.perf_counter()
            planner = Planner(s, cost_model, name, **options)
            try:
                work(planner)
            finally:
                planner.close()
                del planner
                gc.collect()  # its worker thread and closures hold it in reference cycles
            out[name] = round(time.perf_counter() - t, 2)
    return out


def prepare_cost_bank(store: str | os.PathLike, cost_model: CostModel,
                      agents: Sequence[str] | None = None, *, levels: Sequence[str] = LEVELS,
                      progress: bool = False) -> dict[str, float]:
    """Write the cost bank (the whole grid's directed costs dry, in light and in medium rain;
    :mod:`planner.costbank`) of each of ``agents`` (default: every agent in the store), or
    its ``levels`` (without the dry one: added to the bank there); returns the seconds each
    agent took."""
    levels = tuple(levels)
    return _each_agent(store, cost_model, agents,
                       lambda p: p.build_cost_bank(progress=progress, levels=levels),
                       landmarks=None, config=PlannerConfig(cost_bank=False))


def _check_count(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise InputError(f"{name} must be an integer >= 0, got {value!r}")


def prepare_landmarks(store: str | os.PathLike, cost_model: CostModel,
                      agents: Sequence[str] | None = None, n: int = DEFAULT_LANDMARKS, *,
                      progress: bool = False) -> dict[str, float]:
    """Compute and save ``n`` landmark tables for each of ``agents`` (default: every agent in
    the store) on its as-built costs; returns the seconds each agent took.  ``n = 0`` does
    nothing (queries then use the octile bound)."""
    _check_count("landmarks", n)
    if n == 0:
        return {}
    return _each_agent(store, cost_model, agents,
                       lambda p: p.build_landmarks(n, progress=progress, save=True),
                       landmarks=None)


def prepare_rain_landmarks(store: str | os.PathLike, cost_model: CostModel,
                           agents: Sequence[str] | None = None,
                           n: int = DEFAULT_RAIN_LANDMARKS, *,
                           progress: bool = False) -> dict[str, float]:
    """Compute and save ``n`` landmark tables per level for each of ``agents`` (default:
    every agent in the store) on its as-built costs under a light and under a medium rain
    over the whole map (:meth:`planner.Planner.build_rain_landmarks`, at the first of its
    dry tables' cells when those are prepared); returns the seconds each agent took.
    ``n = 0`` does nothing."""
    _check_count("rain_tables", n)
    if n == 0:
        return {}
    return _each_agent(store, cost_model, agents,
                       lambda p: p.build_rain_landmarks(n=n, progress=progress, save=True),
                       rain_landmarks=None, config=PlannerConfig(bidirectional=False))
