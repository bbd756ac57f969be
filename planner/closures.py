"""Agent closures: the cells an agent may not enter because their GSNode left its feasible set.

One rule serves every search: a cell is passable for an agent when its GSNode is in the
agent's feasible set (its bit in ``agent_mask``, the agent hyperedge), the cell is not
blocked, and the cost model finds the move feasible.  The cost model knows the agent's
classes and grade limit; what it is told here is the cost inputs' ``blocked`` layer, which
holds the blocked cells and every cell of a closed GSNode.

A node is *closed* for an agent when its class is one the agent may enter (it is in the
as-built set) and its bit is clear: an update took it out.  Nodes of a class the agent may
never enter are left to the cost model, which forbids every move into them.
"""

from __future__ import annotations

import numpy as np

from hophy_store.agentspec import AgentSpec
from hophy_store.hyperedges import agent_feasible_nodes
from hophy_store.snapshot import Snapshot

from .kernels.layers import rewrite_closed

__all__ = ["closed_nodes", "impassable_layer", "rewrite_closed_cells"]


def closed_nodes(snap: Snapshot, agent: AgentSpec, agent_bit: int | None) -> np.ndarray:
    """Bool (N,): GSNodes closed for ``agent`` in the snapshot's state (none for an agent
    the store does not know, ``agent_bit`` None)."""
    h = snap.hierarchy
    if agent_bit is None:
        return np.zeros(h.n_nodes, dtype=bool)
    bit = np.uint64(1) << np.uint64(agent_bit)
    return agent_feasible_nodes(h, agent) & ((snap.state.agent_mask & bit) == 0)


def impassable_layer(snap: Snapshot, closed: np.ndarray) -> np.ndarray:
    """Bool (H, W): blocked cells and the cells of ``closed`` nodes."""
    n = snap.grid.n_cells
    out = np.zeros(n, dtype=bool)
    out[snap.blocked_cell_ids] = True
    if closed.any():
        node = snap.hierarchy.node_of_cell.reshape(-1)
        out |= closed[np.maximum(node, 0)] & (node >= 0)
    return out.reshape(snap.grid.shape)


def rewrite_closed_cells(snap: Snapshot, nodes: np.ndarray, closed: np.ndarray,
                         layer: np.ndarray) -> np.ndarray:
    """Bring the flat ``layer`` up to date on the cells of ``nodes`` (whose closed state may
    have changed) and return the cells whose value changed, ascending.  Only the rows the
    nodes' bounding boxes span are read."""
    if nodes.size == 0:
        return np.zeros(0, dtype=np.int64)
    h = snap.hierarchy
    width = snap.grid.width
    boxes = h.node_bbox[nodes]
    lo, hi = int(boxes[:, 0].min()) * width, int(boxes[:, 2].max()) * width
    changed = np.zeros(h.n_nodes, dtype=bool)
    changed[nodes] = True
    blocked = np.ascontiguousarray(snap.blocked_cell_ids, dtype=np.int64)
    return rewrite_closed(changed, closed, h.node_of_cell.reshape(-1), blocked, layer, lo, hi)
