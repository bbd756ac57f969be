"""Per-cell directed costs for one agent and context, computed lazily by tiles.

The planner asks for the cells a search may touch; only the tiles covering them are scored by
the cost model.  A change set invalidates exactly the tiles whose cells (or whose neighbours'
cells, since a move's cost depends on both ends) changed.
"""

from __future__ import annotations

import numpy as np

from hophy_store.agentspec import AgentSpec

from .costs import CellInputs, CostModel

TILE = 128


class TiledCosts:
    """A full ``(8, H*W)`` float32 cost array whose tiles are filled on demand."""

    def __init__(self, inputs: CellInputs, model: CostModel, agent: AgentSpec,
                 tile: int = TILE) -> None:
        self.model = model
        self.agent = agent
        self.tile = tile
        self.inputs = inputs
        h, w = inputs.grid.shape
        self.shape = (h, w)
        self.costs = np.full((8, h * w), np.inf, dtype=np.float32)
        self._view = self.costs.reshape(8, h, w)
        self.nty = (h + tile - 1) // tile
        self.ntx = (w + tile - 1) // tile
        self.ready = np.zeros((self.nty, self.ntx), dtype=bool)
        self.tiles_computed = 0

    def _compute(self, ty: int, tx: int) -> None:
        t = self.tile
        r0, c0 = ty * t, tx * t
        r1, c1 = min(r0 + t, self.shape[0]), min(c0 + t, self.shape[1])
        self._view[:, r0:r1, c0:c1] = self.model.directed_costs(
            self.inputs, self.agent, (r0, c0, r1, c1))
        self.ready[ty, tx] = True
        self.tiles_computed += 1

    def ensure_tiles(self, need: np.ndarray) -> int:
        """Compute the tiles flagged in ``need`` (bool (nty, ntx)) that are not ready."""
        todo = np.argwhere(need & ~self.ready)
        if len(todo) > 16:
            # many tiles: score their bounding rows in strips (fewer calls, parallel kernel)
            for ty in np.unique(todo[:, 0]):
                txs = todo[todo[:, 0] == ty, 1]
                self._compute_strip(int(ty), int(txs.min()), int(txs.max()) + 1)
        else:
            for ty, tx in todo:
                self._compute(int(ty), int(tx))
        return len(todo)

    def _compute_strip(self, ty: int, tx0: int, tx1: int) -> None:
        t = self.tile
        r0, c0 = ty * t, tx0 * t
        r1, c1 = min(r0 + t, self.shape[0]), min(tx1 * t, self.shape[1])
        self._view[:, r0:r1, c0:c1] = self.model.directed_costs(
            self.inputs, self.agent, (r0, c0, r1, c1))
        self.tiles_computed += int((~self.ready[ty, tx0:tx1]).sum())
        self.ready[ty, tx0:tx1] = True

    def ensure_box(self, bbox: tuple[int, int, int, int]) -> int:
        """Make costs ready for every cell of ``bbox`` = (r0, c0, r1, c1)."""
        r0, c0, r1, c1 = bbox
        t = self.tile
        need = np.zeros_like(self.ready)
        need[r0 // t:(r1 - 1) // t + 1, c0 // t:(c1 - 1) // t + 1] = True
        return self.ensure_tiles(need)

    def ensure_all(self) -> int:
        """Make every cell's costs ready (one whole-grid evaluation when none are)."""
        if not self.ready.any():
            self._view[:] = self.model.directed_costs(self.inputs, self.agent, None)
            self.ready[:] = True
            self.tiles_computed += self.ready.size
            return int(self.ready.size)
        return self.ensure_tiles(np.ones_like(self.ready))

    def tiles_of(self, mask: np.ndarray) -> np.ndarray:
        h, w = self.shape
        t = self.tile
        pad = np.zeros((self.nty * t, self.ntx * t), dtype=bool)
        pad[:h, :w] = mask
        return pad.reshape(self.nty, t, self.ntx, t).any(axis=(1, 3))

    def invalidate_mask(self, mask: np.ndarray) -> int:
        """Drop the tiles holding any cell of ``mask`` (bool (H, W)); returns how many ready
        tiles were dropped.  The caller includes neighbours of changed cells in the mask."""
        tiles = self.tiles_of(mask)
        was = int((self.ready & tiles).sum())
        self.ready &= ~tiles
        return was

    def invalidate_all(self) -> None:
        self.ready[:] = False
