"""The cost interface every planner calls: ``w(u, v | agent, context)`` on directed moves.

The planner defines the protocol; ``agents.costmodel`` implements it.  Costs are arrays of
shape ``(8, h, w)`` float32: entry ``[k, r, c]`` is the cost of moving from cell ``(r, c)`` to its
neighbour in direction ``k`` (N, NE, E, SE, S, SW, W, NW; see ``hophy_store.grid.DIRS``), and
``+inf`` where that move is infeasible or leaves the map.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from hophy_store.agentspec import AgentSpec
from hophy_store.grid import Grid

#: (r0, c0, r1, c1): rows r0..r1-1, cols c0..c1-1.
Window = tuple[int, int, int, int]


@dataclass(frozen=True, eq=False)
class CellInputs:
    """Per-cell inputs to the cost model, all on ``grid``.

    ``friction`` is the context multiplier on the surface's base friction (1.0 dry; rain
    lowers it per the node's ``friction_factor``); ``blocked`` cells cannot be entered.
    """

    grid: Grid
    elevation_m: np.ndarray  # float32 (H, W), NaN invalid
    landcover: np.ndarray  # uint8 (H, W) 1..8, 0 invalid
    roughness: np.ndarray  # float32 (H, W)
    valid: np.ndarray  # bool (H, W)
    friction: np.ndarray  # float32 (H, W) context multiplier, 1.0 dry
    blocked: np.ndarray  # bool (H, W)


@dataclass(frozen=True, eq=False)
class MoveTerms:
    """Per-move physical terms for reporting a path (float64 arrays, one entry per move)."""

    cost: np.ndarray  # the objective w, the same number the planner minimises
    energy: np.ndarray  # J (teacher units, via the MLP's energy head)
    time_s: np.ndarray
    risk: np.ndarray
    length_m: np.ndarray


@runtime_checkable
class CostModel(Protocol):
    """What a planner needs from a traversal-cost model."""

    def directed_costs(
        self, inputs: CellInputs, agent: AgentSpec, window: Window | None = None
    ) -> np.ndarray:
        """Costs ``(8, h, w)`` float32 of leaving each cell of ``window`` (whole grid if None).

        Moves onto cells outside the window but inside the map are scored normally.
        """
        ...

    def cell_costs(self, inputs: CellInputs, agent: AgentSpec, cells: np.ndarray) -> np.ndarray:
        """Costs ``(8, n)`` float32 of leaving each cell ``cells[i]`` (flat index r*W + c)."""
        ...

    def move_costs(self, inputs: CellInputs, agent: AgentSpec, cells: np.ndarray,
                   dirs: np.ndarray) -> np.ndarray:
        """Costs ``(n,)`` float32 of the move from ``cells[i]`` in direction ``dirs[i]``, the
        numbers :meth:`cell_costs` gives them."""
        ...

    def move_terms(
        self,
        inputs: CellInputs,
        agent: AgentSpec,
        rows: np.ndarray,
        cols: np.ndarray,
        dirs: np.ndarray,
    ) -> MoveTerms:
        """Terms of the moves from ``(rows[i], cols[i])`` in direction ``dirs[i]``."""
        ...

    def fingerprint(self, agent: AgentSpec) -> str:
        """A short string that changes whenever this agent's costs could change (weights,
        spec); tables derived from the costs are keyed by it."""
        ...

    def lower_bound(self, agent: AgentSpec) -> tuple[float, float]:
        """``(per_move, per_m)``, both >= 0 and not both 0, such that every feasible move in
        every context costs at least ``per_move + per_m * length_m``.  The admissible,
        consistent heuristic is then ``per_move * chebyshev_cells + per_m * octile_m``."""
        ...
