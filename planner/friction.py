"""The cost inputs' per-cell friction layer, written from the GSNodes' factors when it is read.

Rain sets a friction factor per GSNode; the cost model reads it per cell.  After a change
the layer is not written at once: :meth:`FrictionLayer.defer` notes the nodes whose factor
changed, and :meth:`FrictionLayer.sync` writes their cells (every cell of the rows their
bounding boxes span gets its node's current factor) before anything reads the layer.

With a cost bank a whole-map rain, or its clearing, needs no cell's friction: the costs
switch to the banked level, decided from the nodes' factors alone.  The layer is then
written only when a tile must be scored or composed (a later local change), or when a
caller reads ``Planner.inputs``; on zion-xl (34 M cells) that spares about 27 ms of memory
traffic per whole-map change, twice as much when two agents apply it on two cores.
"""

from __future__ import annotations

import threading

import numpy as np

from .kernels.layers import fill_from_nodes


# the 3 x 3 neighbourhood's offsets
_NEAR_R = np.repeat(np.arange(-1, 2, dtype=np.int64), 3)
_NEAR_C = np.tile(np.arange(-1, 2, dtype=np.int64), 3)


class FrictionLayer:
    """``layer`` (float32 (H, W), written in place) kept equal to ``factors[node_of_cell]``
    (1.0 outside every GSNode) for every cell that is read after :meth:`sync`."""

    def __init__(self, layer: np.ndarray, node_of_cell: np.ndarray, node_bbox: np.ndarray
                 ) -> None:
        self.layer = layer
        self._node_flat = node_of_cell.reshape(-1)
        self._bbox = node_bbox  # (N, 4) r0, c0, r1, c1 per node
        self._width = int(layer.shape[1])
        self._due = np.zeros(node_bbox.shape[0], dtype=bool)  # nodes not written yet
        self._n_due = 0
        self._factors: np.ndarray | None = None
        self._lock = threading.Lock()
        self.syncs = 0  # how many times cells were written (for tests and benchmarks)

    @property
    def pending(self) -> int:
        """How many GSNodes' cells do not hold their factor yet."""
        return self._n_due

    def defer(self, nodes: np.ndarray, factors: np.ndarray) -> None:
        """Note that ``nodes`` now have the factors ``factors`` (every node's current factor,
        indexed by node id; the array is kept, not copied: the caller does not change it)."""
        nodes = np.asarray(nodes, dtype=np.int64)
        if nodes.size == 0:
            return
        with self._lock:
            self._due[nodes] = True
            self._n_due = int(np.count_nonzero(self._due))
            self._factors = factors

    def sync_near(self, rows: np.ndarray, cols: np.ndarray) -> None:
        """Write the cells within one cell of ``(rows, cols)`` (a path's cells, whose moves
        read their 3 x 3 neighbourhoods), leaving the rest due: each cell written takes its
        node's current factor, which :meth:`sync` would write there too."""
        if self._n_due == 0:
            return
        h, w = self.layer.shape
        rr = (np.asarray(rows, dtype=np.int64)[:, None] + _NEAR_R).reshape(-1)
        cc = (np.asarray(cols, dtype=np.int64)[:, None] + _NEAR_C).reshape(-1)
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        flat = rr[inside] * w + cc[inside]
        with self._lock:
            if self._n_due == 0:
                return
            assert self._factors is not None
            node = self._node_flat[flat]
            values = np.ones(flat.size, dtype=np.float32)
            has = node >= 0
            values[has] = self._factors[node[has]]
            self.layer.reshape(-1)[flat] = values

    def sync(self) -> None:
        """Write the cells of the nodes noted since the last call (nothing when none)."""
        if self._n_due == 0:
            return
        with self._lock:
            if self._n_due == 0:
                return
            boxes = self._bbox[self._due]
            lo = int(boxes[:, 0].min()) * self._width
            hi = int(boxes[:, 2].max()) * self._width
            assert self._factors is not None
            fill_from_nodes(self._factors.astype(np.float32), self._node_flat,
                            self.layer.reshape(-1), lo, hi, 1.0)
            self._due[:] = False
            self._n_due = 0
            self.syncs += 1
