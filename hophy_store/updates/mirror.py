"""The updater's in-memory mirror of its store: the cell → GSNode map and its inverse, the
directed GSNode edge graph (CSR, out and in) and the cell and node state an update needs
without a scan of the store.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import duckdb
import numpy as np

from ..agentspec import AgentSpec
from ..arrays import csr, csr_gather, csr_ptr
from ..changes import ChangeSet, ChangeTable
from ..errors import InputError, NotFoundError, StoreError
from ..terrain import grade_bin

if TYPE_CHECKING:
    from ..store import Store

__all__ = ["Mirror"]


class Mirror:
    """What the updater keeps in memory of its store, so an update reads no more than its
    support from SQL.  Kept in step by :meth:`commit` after every committed change set (the
    updater is the only writer of the state it mirrors).  Operators read it through
    ``ctx.mirror``; treat every array as read-only.

    Cells (flat row-major ids, arrays of ``grid.n_cells``): ``node_of_cell`` (GSNode id, -1
    none), ``cell_valid``, ``cell_landcover`` and ``cell_label`` (current), ``cell_grade_bin``,
    ``cell_blocked``.  GSNodes (ids ``0 .. n_nodes-1``): ``node_feasible``; :meth:`cells_of`
    (node → cells CSR), :meth:`touched_nodes`, :meth:`passable_cells`.  Directed edges
    (sorted by ``(src, dst)``): ``edge_src``, ``edge_dst``, ``edge_feasible``;
    :meth:`incident_edges`, :meth:`edge_index`.  ``agents``: ``(name, bit, AgentSpec)`` in bit
    order (:meth:`agent_bit`, :meth:`agent_spec`); ``hyperedge_ids``: key → id.  ``grid``:
    the store's :class:`~hophy_store.grid.Grid`.
    """

    def __init__(self, store: "Store", con: duckdb.DuckDBPyConnection) -> None:
        """Read the mirror from ``store`` through ``con`` (from ``store.read()``)."""
        self.grid = store.grid
        cells = con.sql("SELECT gsnode_id, valid, landcover, label, grade_pct FROM layers "
                        "ORDER BY cell_id").to_arrow_table()
        self.node_of_cell = cells["gsnode_id"].to_numpy().astype(np.int32)
        self.cell_valid = cells["valid"].to_numpy(zero_copy_only=False).astype(bool)
        self.cell_landcover = cells["landcover"].to_numpy().astype(np.uint8)
        self.cell_label = cells["label"].to_numpy().astype(np.uint8)
        gp = cells["grade_pct"].to_numpy(zero_copy_only=False).astype(np.float32)
        self.cell_grade_bin = grade_bin(np.nan_to_num(gp, nan=0.0))
        nodes = con.sql("SELECT node_id, feasible FROM gsnodes ORDER BY node_id").to_arrow_table()
        self.n_nodes = nodes.num_rows
        if self.n_nodes and nodes["node_id"][self.n_nodes - 1].as_py() != self.n_nodes - 1:
            raise StoreError(f"gsnodes of {store.path} are not numbered 0..N-1")
        self.node_feasible = nodes["feasible"].to_numpy(zero_copy_only=False).astype(bool)
        self._node_cells(self.node_of_cell)
        edges = con.sql("SELECT src, dst, feasible FROM gsnode_edges ORDER BY src, dst"
                        ).to_arrow_table()
        self.edge_src = edges["src"].to_numpy().astype(np.int32)
        self.edge_dst = edges["dst"].to_numpy().astype(np.int32)
        self.edge_feasible = edges["feasible"].to_numpy(zero_copy_only=False).astype(bool)
        self.edge_key = self.edge_src.astype(np.int64) * self.n_nodes + self.edge_dst
        self.out_ptr = csr_ptr(self.edge_src, self.n_nodes)
        self.in_ptr, self.in_order = csr(self.edge_dst, self.n_nodes)
        self.cell_blocked = np.zeros(self.node_of_cell.size, dtype=bool)
        self.cell_blocked[store.blocked_cell_ids()] = True
        self.agents = [(a.name, store.agent_bit(a.name), a) for a in store.agents()]
        self.reload_hyperedges(con)

    def _node_cells(self, node_of_cell: np.ndarray) -> None:
        valid = np.flatnonzero(node_of_cell >= 0)
        self.cell_ptr, order = csr(node_of_cell[valid], self.n_nodes)
        self.cell_order = valid[order].astype(np.int64)

    def reload_hyperedges(self, con: duckdb.DuckDBPyConnection) -> None:
        """Read ``hyperedge_ids`` again (after hyperedges were added or rolled back)."""
        rows = con.execute("SELECT hyperedge_id, type, key FROM hyperedges").fetchall()
        self.hyperedge_ids = {str(k): int(i) for i, _, k in rows}

    def agent_bit(self, name: str) -> int:
        """The ``agent_mask`` bit of agent ``name`` (``NotFoundError`` names the known ones)."""
        return self._agent(name)[1]

    def agent_spec(self, name: str) -> AgentSpec:
        """The stored :class:`~hophy_store.agentspec.AgentSpec` of agent ``name``."""
        return self._agent(name)[2]

    def _agent(self, name: str) -> tuple[str, int, AgentSpec]:
        for entry in self.agents:
            if entry[0] == name:
                return entry
        raise NotFoundError(f"agent {name!r} is not in this store; known agents: "
                            f"{[a[0] for a in self.agents]}")

    def passable_cells(self, nodes: np.ndarray) -> int:
        """Cells of ``nodes`` that are not blocked (what opening or closing them changes)."""
        cells = self.cells_of(nodes)
        return int(cells.size - np.count_nonzero(self.cell_blocked[cells]))

    def touched_nodes(self, cells: np.ndarray) -> np.ndarray:
        """Sorted distinct GSNode ids (int32) of ``cells`` (cells of no node left out), marked
        in one array over the nodes: half of zion-fine's cells took 66 ms to ``np.unique``."""
        n = self.node_of_cell[cells]
        seen = np.zeros(self.n_nodes + 1, dtype=np.bool_)
        seen[n] = True  # a cell of no node (-1) marks the last slot, dropped below
        return np.flatnonzero(seen[:-1]).astype(np.int32)

    def cells_of(self, nodes: np.ndarray) -> np.ndarray:
        """The cell ids (int64) of ``nodes``, node by node, ascending within a node."""
        return csr_gather(self.cell_ptr, self.cell_order, nodes)

    def incident_edges(self, nodes: np.ndarray) -> np.ndarray:
        """Sorted unique edge indices with ``src`` or ``dst`` in ``nodes`` (CSR, no scan)."""
        out_e = csr_gather(self.out_ptr, np.arange(self.edge_src.size, dtype=np.int64), nodes)
        in_e = csr_gather(self.in_ptr, self.in_order, nodes)
        return np.unique(np.concatenate([out_e, in_e]))

    def edge_index(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """Positions of the directed edges ``(src, dst)`` in the edge arrays (``InputError``
        when one is not an edge of this store)."""
        key = src.astype(np.int64) * self.n_nodes + dst
        pos = np.searchsorted(self.edge_key, key)
        if pos.size and (pos.max() >= self.edge_key.size or
                         not np.array_equal(self.edge_key[pos], key)):
            raise InputError("change set names GSNode edges that are not in this store; it was "
                             "made for another map")
        return pos

    def edge_values(self, t: ChangeTable) -> np.ndarray:
        """Current feasibility (0/1) of the edges of edge change rows ``t``."""
        idx = self.edge_index(t.ids["src"], t.ids["dst"])
        return self.edge_feasible[idx].astype(np.float64)

    def cell_values(self, t: ChangeTable) -> np.ndarray:
        """Current values of the cells and attributes of cell change rows ``t``."""
        ids = t.ids["cell_id"]
        if ids.size and (ids.min() < 0 or ids.max() >= self.node_of_cell.size):
            raise InputError("change set names cells outside this map; it was made for another map")
        out = np.empty(ids.shape, dtype=np.float64)
        for attr, arr in (("blocked", self.cell_blocked), ("landcover", self.cell_landcover),
                          ("label", self.cell_label)):
            sel = t.where(attr)
            out[sel] = arr[ids[sel]]
        return out

    def commit(self, cs: ChangeSet) -> None:
        """Bring the mirror to the state after ``cs`` (called after its commit)."""
        n = cs.nodes
        sel = n.where("feasible")
        self.node_feasible[n.ids["node_id"][sel]] = n.new[sel] != 0
        e = cs.edges
        if len(e):
            self.edge_feasible[self.edge_index(e.ids["src"], e.ids["dst"])] = e.new != 0
        for attr, arr in (("blocked", self.cell_blocked), ("landcover", self.cell_landcover),
                          ("label", self.cell_label)):
            cs.cells.assign_cells(attr, arr)

