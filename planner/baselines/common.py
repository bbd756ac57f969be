"""What every baseline shares: the planner's cost array, its free cells, segment scoring, and
turning waypoints into a scored 8-connected cell path (a ``planner.Path``)."""

from __future__ import annotations

import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from hophy_store.arrays import csr as csr_order
from hophy_store.errors import InputError

from ..coords import parse_point
from ..kernels import baselines as K
from ..path import Path, Status
from ..search import valid_cells

if TYPE_CHECKING:
    from ..planner import Planner

#: Segment batches at least this large are scored on all cores.
_PARALLEL_MIN = 4096


def cost_stamp(planner: "Planner") -> tuple[int, int]:
    """Changes whenever the planner's context (and so its costs) may have changed."""
    return (int(planner.seq), int(planner.applied))


def full_costs(planner: "Planner") -> np.ndarray:
    """The planner's whole-grid ``(8, H*W)`` float32 directed costs, computed if needed."""
    planner.costs.ensure_all()
    return planner.costs.costs


class FreeCells:
    """Sorted flat ids of a planner's cells with a feasible move out and one in, on its
    current costs (recomputed when its cost stamp changed).  Baselines of one planner may
    share one (``MethodRunner`` does), so the whole-grid pass runs once per context."""

    def __init__(self, planner: "Planner") -> None:
        self.planner = planner
        self._stamp: tuple[int, int] | None = None
        self._ids: np.ndarray | None = None

    def get(self) -> np.ndarray:
        stamp = cost_stamp(self.planner)
        if self._ids is None or self._stamp != stamp:
            ok = valid_cells(full_costs(self.planner), self.planner.grid.shape)
            self._ids = np.flatnonzero(ok.ravel()).astype(np.int64)
            self._stamp = stamp
        return self._ids

    def clear(self) -> None:
        self._stamp = self._ids = None


def segment_cost(costs: np.ndarray, width: int, a_rc: Any, b_rc: Any) -> float:
    """Directed cost of the straight raster segment from ``a_rc`` to ``b_rc`` (+inf if any
    move on it is infeasible)."""
    return float(K.segment_cost(costs, int(width), int(a_rc[0]), int(a_rc[1]), int(b_rc[0]),
                                int(b_rc[1])))


def segments_cost(costs: np.ndarray, width: int, src_rc: np.ndarray, dst_rc: np.ndarray
                  ) -> np.ndarray:
    """Directed costs (float64) of the segments ``src_rc[i] -> dst_rc[i]`` ((m, 2) each)."""
    src = np.ascontiguousarray(src_rc, dtype=np.int64).reshape(-1, 2)
    dst = np.ascontiguousarray(dst_rc, dtype=np.int64).reshape(-1, 2)
    if src.shape != dst.shape:
        raise InputError(f"segment ends differ in shape: {src.shape} vs {dst.shape}")
    if len(src) == 0:
        return np.zeros(0, dtype=np.float64)
    if len(src) < _PARALLEL_MIN:
        return K.segments_cost_serial(costs, int(width), src, dst)
    return K.segments_cost(costs, int(width), src, dst)


def waypoint_cells(waypoints: np.ndarray) -> np.ndarray:
    """The 8-connected cell path through ``waypoints`` ((m, 2) row, col), legs drawn from
    their first end (the drawing every baseline checked and scored)."""
    wp = np.ascontiguousarray(waypoints, dtype=np.int64).reshape(-1, 2)
    if len(wp) == 0:
        raise InputError("a path needs at least one waypoint")
    return K.chain_cells(wp)


def check_endpoints(planner: "Planner", start: Any, goal: Any, method: str, crs: str = "cell"
                    ) -> tuple[tuple[int, int], tuple[int, int], Path | None]:
    """Parse the endpoints (``(row, col)`` for ``crs="cell"``, as ``Planner.query`` reads
    them otherwise) to cells; a Path with status INVALID_* when one is unusable."""
    s = parse_point(start, crs, planner.grid, what="start")
    g = parse_point(goal, crs, planner.grid, what="goal")
    bad = planner.check_endpoint(s, "start") or planner.check_endpoint(g, "goal")
    if bad is not None:
        bad = replace(bad, method=method, agent=planner.agent.name)
    return s, g, bad


def path_from_cells(planner: "Planner", cells: np.ndarray, method: str, t0: float,
                    stats: dict[str, Any], expansions: int = 0) -> Path:
    """A found path scored on the planner's costs (cost = sum of directed moves along it).

    Status FEASIBLE: the path is valid and its figures exact for these cells; baselines do
    not claim optimality (``stats["optimal"]`` is False).
    """
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    fig = planner.path_figures(cells)
    if not np.isfinite(fig["cost"]):
        raise AssertionError(f"{method}: emitted a path through an infeasible move")  # a bug
    xs, ys = planner.grid.cell_to_map(cells[:, 0], cells[:, 1])
    return Path(status=Status.FEASIBLE, cost=fig["cost"], length_m=fig["length_m"],
                time_s=fig["time_s"], energy=fig["energy"], risk=fig["risk"], cells=cells,
                xy=np.stack([xs, ys], axis=1), crs=planner.grid.crs, query_ms=ms_since(t0),
                expansions=int(expansions), method=method, agent=planner.agent.name,
                stats={"optimal": False, **stats})


def no_path(planner: "Planner", method: str, t0: float, message: str,
            stats: dict[str, Any], expansions: int = 0) -> Path:
    """Status NO_PATH: the baseline found no path (``message`` says whether one may exist)."""
    return Path(status=Status.NO_PATH, query_ms=ms_since(t0), expansions=int(expansions),
                method=method, agent=planner.agent.name, message=message, stats=stats)


def ms_since(t0: float) -> float:
    return 1000.0 * (time.perf_counter() - t0)


def rc_array(flat_ids: np.ndarray, width: int) -> np.ndarray:
    """(n, 2) int64 (row, col) of flat cell ids."""
    r, c = np.divmod(np.asarray(flat_ids, dtype=np.int64), int(width))
    return np.stack([r, c], axis=1)


def csr(n: int, src: np.ndarray, dst: np.ndarray, weight: np.ndarray
        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directed CSR ``(indptr, indices, weights)`` of ``n`` nodes from edge lists."""
    indptr, order = csr_order(src, n)
    return (indptr, np.ascontiguousarray(dst[order], dtype=np.int64),
            np.ascontiguousarray(weight[order], dtype=np.float64))
