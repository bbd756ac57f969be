"""Per-cell directed costs for one agent and context, computed lazily by tiles.

The planner asks for the cells a search may touch; only the tiles covering them are scored by
the cost model.  A change set invalidates exactly the tiles whose cells (or whose neighbours'
cells, since a move's cost depends on both ends) changed: by GSNode through a node -> tiles
index for node-wide changes (rain), by cell for cell changes (blockage), never through a
whole-grid mask.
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
        self._node_tiles: tuple[np.ndarray, np.ndarray] | None = None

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
        return self._drop(np.flatnonzero(self.tiles_of(mask)))

    def invalidate_nodes(self, node_of_cell: np.ndarray, nodes: np.ndarray) -> int:
        """Drop the tiles whose costs read a cell of ``nodes`` (a cell of the node in the tile
        or in its one-cell halo); returns how many ready tiles were dropped.  The node ->
        tiles index is built on first use (one pass over the grid)."""
        nodes = np.asarray(nodes, dtype=np.int64)
        if nodes.size == 0:
            return 0
        if self._node_tiles is None:
            self._node_tiles = node_tile_index(node_of_cell, self.tile)
        ptr, tiles = self._node_tiles
        starts, ends = ptr[nodes], ptr[nodes + 1]
        lens = ends - starts
        total = int(lens.sum())
        if total == 0:
            return 0
        offs = np.repeat(starts - np.cumsum(lens) + lens, lens) + np.arange(total)
        return self._drop(tiles[offs])

    def invalidate_cells(self, cells: np.ndarray) -> int:
        """Drop the tiles within one cell of ``cells`` (flat ids); returns how many ready
        tiles were dropped."""
        cells = np.asarray(cells, dtype=np.int64)
        if cells.size == 0:
            return 0
        h, w = self.shape
        t = self.tile
        r, c = np.divmod(cells, w)
        ty = np.stack([np.maximum(r - 1, 0), r, np.minimum(r + 1, h - 1)]) // t
        tx = np.stack([np.maximum(c - 1, 0), c, np.minimum(c + 1, w - 1)]) // t
        return self._drop((ty[:, None, :] * self.ntx + tx[None, :, :]).ravel())

    def _drop(self, flat_tiles: np.ndarray) -> int:
        """Mark the tiles (flat ids, repeats allowed) not ready; how many were ready."""
        hit = np.zeros(self.ready.size, dtype=bool)
        hit[flat_tiles] = True
        ready = self.ready.reshape(-1)
        was = int((ready & hit).sum())
        ready &= ~hit
        return was

    def invalidate_all(self) -> None:
        self.ready[:] = False


def node_tile_index(node_of_cell: np.ndarray, tile: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR (ptr, flat tile ids) per node: the tiles whose cells or one-cell halo hold a cell
    of the node, i.e. the tiles whose directed costs read that node's cells."""
    h, w = node_of_cell.shape
    ntx = (w + tile - 1) // tile
    owners, tiles = [], []
    for r0 in range(0, h, tile):
        for c0 in range(0, w, tile):
            sub = node_of_cell[max(r0 - 1, 0):min(r0 + tile + 1, h),
                               max(c0 - 1, 0):min(c0 + tile + 1, w)]
            # runs along rows first: the node raster is piecewise constant
            heads = np.ones(sub.shape, dtype=bool)
            heads[:, 1:] = sub[:, 1:] != sub[:, :-1]
            u = np.unique(sub[heads])
            u = u[u >= 0]
            owners.append(u.astype(np.int64))
            tiles.append(np.full(u.size, (r0 // tile) * ntx + c0 // tile, dtype=np.int64))
    owner = np.concatenate(owners)
    tile_ids = np.concatenate(tiles)
    n = int(node_of_cell.max()) + 1 if node_of_cell.size else 0
    order = np.argsort(owner, kind="stable")
    ptr = np.searchsorted(owner[order], np.arange(n + 1)).astype(np.int64)
    return ptr, tile_ids[order]
