"""What an operator sees while it plans an update: :class:`UpdateContext`.

An operator's :meth:`~hophy_store.updates.Operator.plan` gets one context per update, inside
the store's write transaction.  The context selects the operator's support — GSNodes in the
intersection of hyperedges and indexed columns, by SQL (or by a scan of every GSNode under
``Updater(dispatch="scan")``, with the same result) — turns areas into cells and area
hyperedges, and gives the updater's in-memory :class:`~hophy_store.updates.mirror.Mirror`
of the store for everything else (cells of a node, edges, blocked cells, agents).
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import duckdb
import numpy as np

from ..agentspec import AgentSpec
from ..changes import AGENT_PREFIX, ChangeTable, edge_changes
from ..errors import InputError, NotFoundError
from ..grid import Grid
from ..terrain import CLASS_CODE
from .areas import Area, cells_digest, full_mask
from .mirror import Mirror
from .writer import Transaction, insert_hyperedge

__all__ = ["FILTER_KINDS", "STATE_COLUMNS", "UpdateContext"]

#: The GSNode columns :meth:`UpdateContext.support` reads.
STATE_COLUMNS: tuple[str, ...] = ("landcover", "grade_bin", "agent_mask", "weather", "feasible",
                                  "blocked_cells", "area_cells", "friction_factor", "label")
#: The kinds of filter :meth:`UpdateContext.support` intersects.
FILTER_KINDS: tuple[str, ...] = ("hyperedge", "landcover", "grade_bin", "agent", "nodes", "wet",
                                 "dirty")

#: An area whose window holds at least 1 / WHOLE_GRID_SCAN of the grid's cells has its cells
#: read off a grid-sized mask (:meth:`UpdateContext.area_cells`).
WHOLE_GRID_SCAN = 16


class UpdateContext:
    """Reads and bookkeeping for one update, handed to :meth:`Operator.plan`.

    ``seq`` is the changelog seq the update commits as; ``mirror`` the updater's
    :class:`~hophy_store.updates.mirror.Mirror` (read-only); ``grid`` the store's grid;
    ``con`` the DuckDB connection inside the update's transaction, for reads of your own
    (the updater writes the rows the plan returns; write nothing else).  Hyperedges the
    context creates (:meth:`area_hyperedge`) are part of the update's transaction.
    """

    def __init__(self, tx: Transaction, dispatch: str = "indexed") -> None:
        self._tx = tx
        self.con: duckdb.DuckDBPyConnection = tx.con
        self.mirror: Mirror = tx.mirror
        self.seq: int = tx.seq
        self.dispatch = dispatch
        self._masks: dict[int, np.ndarray] = {}
        self._windows: dict[int, tuple[tuple[int, int, int, int], np.ndarray]] = {}

    @property
    def grid(self) -> Grid:
        return self.mirror.grid

    # -- agents --------------------------------------------------------------------------
    def agent_bit(self, name: str) -> int:
        """The ``agent_mask`` bit of agent ``name`` (``NotFoundError`` names the known ones)."""
        return self.mirror.agent_bit(name)

    def agent_spec(self, name: str) -> AgentSpec:
        """The stored spec of agent ``name``."""
        return self.mirror.agent_spec(name)

    # -- areas ---------------------------------------------------------------------------
    def area_mask(self, area: Area) -> np.ndarray:
        """Bool (H, W): the cells of ``area`` (see :meth:`Area.cell_mask`), computed once per
        area and update."""
        key = id(area)
        if key not in self._masks:
            self._masks[key] = full_mask(self.mirror.grid.shape, *self._area_window(area))
        return self._masks[key]

    def _area_window(self, area: Area) -> tuple[tuple[int, int, int, int], np.ndarray]:
        key = id(area)
        if key not in self._windows:
            self._windows[key] = area.cell_window(self.mirror.grid)
        return self._windows[key]

    def area_cells(self, area: Area | None) -> np.ndarray:
        """Valid cell ids (int64, ascending) in the area, or every valid cell."""
        valid = self.mirror.cell_valid
        if area is None:
            return np.flatnonzero(valid)
        (r0, c0, r1, c1), inside = self._area_window(area)
        w = self.mirror.grid.width
        if inside.size * WHOLE_GRID_SCAN >= valid.size:
            # a large window: marked on a grid-sized mask and read off in one scan (half of
            # zion-fine: 8-17 ms against 29-56 ms by rows below)
            mask = np.zeros(valid.size, dtype=np.bool_).reshape(-1, w)
            np.logical_and(inside, valid.reshape(-1, w)[r0:r1, c0:c1], out=mask[r0:r1, c0:c1])
            cells = np.flatnonzero(mask)
        else:
            inside = inside & valid.reshape(-1, w)[r0:r1, c0:c1]
            # flat window index + each window row's offset onto the grid (no 2-D index arrays)
            ww = c1 - c0
            rows = np.arange(r1 - r0, dtype=np.int64)
            offset = (r0 + rows) * w + c0 - rows * ww
            cells = (np.flatnonzero(inside)
                     + np.repeat(offset, np.count_nonzero(inside, axis=1)))
        if cells.size == 0:
            raise InputError("area covers only invalid (nodata) cells of the map; move it onto "
                             "the terrain")
        return cells

    def area_hyperedge(self, type_: str, cells: np.ndarray) -> int:
        """Id of the ``type_`` hyperedge of the nodes touching ``cells``; created if new."""
        key = f"{type_}:area={cells_digest(cells, self.mirror.node_of_cell.size)[:16]}"
        he = self.mirror.hyperedge_ids.get(key)
        if he is not None:
            return he
        nodes = self.mirror.touched_nodes(cells)
        he = insert_hyperedge(self.con, self._tx, type_, key, nodes,
                              {"cells": int(cells.size), "nodes": int(nodes.size)}, self.seq)
        self._tx.new_hyperedges = True
        self.mirror.hyperedge_ids[key] = he
        return he

    def whole_map_hyperedge(self, type_: str) -> int:
        """Id of the ``type_`` hyperedge holding every GSNode; created if new."""
        key = f"{type_}:area=all"
        he = self.mirror.hyperedge_ids.get(key)
        if he is None:
            he = insert_hyperedge(self.con, self._tx, type_, key,
                                  np.arange(self.mirror.n_nodes, dtype=np.int32),
                                  {"nodes": int(self.mirror.n_nodes)}, self.seq)
            self._tx.new_hyperedges = True
            self.mirror.hyperedge_ids[key] = he
        return he

    # -- the support -----------------------------------------------------------------------
    def within_filters(self, within: tuple[str, ...]) -> list[tuple]:
        """Filters for hyperedge keys (``"landcover=forest"``, ``"grade_bin=1"``,
        ``"agent=jackal"`` or any ``hyperedges.key``); ``NotFoundError`` for an unknown key."""
        out: list[tuple] = []
        for key in within:
            name, _, value = key.partition("=")
            if name == "landcover" and value in CLASS_CODE:
                out.append(("landcover", CLASS_CODE[value]))
            elif name == "grade_bin" and value in ("0", "1", "2", "3"):
                out.append(("grade_bin", int(value)))
            elif name == "agent":
                out.append(("agent", self.mirror.agent_bit(value)))
            elif key in self.mirror.hyperedge_ids:
                out.append(("hyperedge", self.mirror.hyperedge_ids[key]))
            else:
                raise NotFoundError(f"no hyperedge with key {key!r}; see SELECT key FROM "
                                    "hyperedges (e.g. 'landcover=forest', 'grade_bin=1', "
                                    "'agent=jackal')")
        return out

    def selection_filters(self, op: Any) -> list[tuple]:
        """Filters for ``op.within``, ``op.nodes`` (GSNode ids or None) and ``op.area`` (an
        :class:`Area` or None: the GSNodes touching it), as the built-in operators select."""
        out = self.within_filters(op.within)
        if op.nodes is not None:
            nodes = np.asarray(op.nodes, dtype=np.int32)
            if nodes.size and nodes.max() >= self.mirror.n_nodes:
                raise InputError(f"GSNode id {int(nodes.max())} is out of range; this store has "
                                 f"nodes 0..{self.mirror.n_nodes - 1}")
            out.append(("nodes", nodes))
        if op.area is not None:
            out.append(("nodes", self.mirror.touched_nodes(self.area_cells(op.area))))
        return out

    def support(self, columns: Sequence[str], filters: list[tuple]) -> dict[str, np.ndarray]:
        """The support ∩ ``filters``: ``{"node_id": int32, column: values}`` of the GSNodes in
        every filter, ``node_id`` ascending, for ``columns`` of :data:`STATE_COLUMNS`.

        A filter is ``(kind, value)``: ``("hyperedge", id)`` (its members),
        ``("landcover", code)``, ``("grade_bin", 0..3)``, ``("agent", bit)`` (the bit is set),
        ``("nodes", ids)``, ``("wet", None)`` (not dry), ``("dirty", None)`` (blocked cells or
        infeasible).  No filter: every GSNode.  Values: ``weather`` as its code (0 dry,
        1 light, 2 medium), ``feasible`` bool, ``agent_mask`` uint64, ``friction_factor``
        float64, the others int64.
        """
        for c in columns:
            if c not in STATE_COLUMNS:
                raise InputError(f"support column {c!r} is not one of {list(STATE_COLUMNS)}")
        if self.dispatch == "scan":
            return self._support_scan(columns, filters)
        where, params = [], []
        for kind, value in filters:
            if kind == "hyperedge":
                where.append("node_id IN (SELECT node_id FROM memberships WHERE hyperedge_id = ?)")
                params.append(int(value))
            elif kind == "landcover":
                where.append("landcover = ?")
                params.append(int(value))
            elif kind == "grade_bin":
                where.append("grade_bin = ?")
                params.append(int(value))
            elif kind == "agent":
                where.append("(agent_mask >> ?) & 1 = 1")
                params.append(int(value))
            elif kind == "nodes":
                name = self.register({"node_id": np.asarray(value, dtype=np.int32)})
                where.append(f"node_id IN (SELECT node_id FROM {name})")
            elif kind == "wet":
                where.append("weather <> 'dry'")
            elif kind == "dirty":
                where.append("(blocked_cells > 0 OR NOT feasible)")
            else:
                raise InputError(f"support filter kind {kind!r} is not one of {list(FILTER_KINDS)}")
        cols = ", ".join(("node_id", *(_SELECT_AS.get(c, c) for c in columns)))
        sql = f"SELECT {cols} FROM gsnodes"
        if where:
            sql += " WHERE " + " AND ".join(where)
        # rows come back in storage order, node order unless a relabel moved some: sorting
        # here when needed is cheaper than an ORDER BY on every update
        rows = _rows_to_arrays(self.con.execute(sql, params).fetchnumpy(), columns)
        ids = rows["node_id"]
        if ids.size > 1 and not (ids[1:] > ids[:-1]).all():
            order = np.argsort(ids, kind="stable")
            rows = {k: v[order] for k, v in rows.items()}
        return rows

    def _support_scan(self, columns: Sequence[str], filters: list[tuple]) -> dict[str, np.ndarray]:
        """Ablation: read every GSNode and test each against every filter."""
        res = self.con.execute(f"SELECT node_id, {', '.join(STATE_COLUMNS)} FROM gsnodes "
                               "ORDER BY node_id").fetchnumpy()
        rows = _rows_to_arrays(res, STATE_COLUMNS)
        keep = np.ones(rows["node_id"].shape, dtype=bool)
        members = None
        for kind, value in filters:
            if kind == "hyperedge":
                if members is None:
                    members = self.con.execute(
                        "SELECT hyperedge_id, node_id FROM memberships").fetchnumpy()
                sel = members["node_id"][members["hyperedge_id"] == value]
                keep &= np.isin(rows["node_id"], sel)
            elif kind in ("landcover", "grade_bin"):
                keep &= rows[kind] == value
            elif kind == "agent":
                keep &= ((rows["agent_mask"] >> np.uint64(value)) & np.uint64(1)) == 1
            elif kind == "nodes":
                keep &= np.isin(rows["node_id"], value)
            elif kind == "wet":
                keep &= rows["weather"] != 0
            elif kind == "dirty":
                keep &= (rows["blocked_cells"] > 0) | ~rows["feasible"]
            else:
                raise InputError(f"support filter kind {kind!r} is not one of {list(FILTER_KINDS)}")
        return {k: rows[k][keep] for k in ("node_id", *columns)}

    def current_node_values(self, t: ChangeTable, bits: dict[str, int]) -> np.ndarray:
        """The store's current values of the nodes and attributes of node change rows ``t``
        (``bits``: the agent bits of its ``agent:<name>`` rows)."""
        ids = np.unique(t.ids["node_id"])
        out = np.empty(len(t), dtype=np.float64)
        if ids.size == 0:
            return out
        if ids.max() >= self.mirror.n_nodes:
            raise InputError("change set names GSNodes that are not in this store")
        rows = self.support(STATE_COLUMNS, [("nodes", ids)])
        pos = np.searchsorted(rows["node_id"], t.ids["node_id"])
        for a, sel in t.groups():
            if a.startswith(AGENT_PREFIX):
                mask = rows["agent_mask"][pos[sel]]
                out[sel] = (mask >> np.uint64(bits[a[len(AGENT_PREFIX):]])) & np.uint64(1)
            else:
                out[sel] = rows[a][pos[sel]]
        return out

    def edge_rows(self, ids: np.ndarray, feas: np.ndarray, *, everywhere: bool = False
                  ) -> ChangeTable:
        """Edge feasibility rows after nodes ``ids`` take feasibility ``feas``."""
        m = self.mirror
        node_feas = m.node_feasible.copy()
        node_feas[ids] = feas
        changed = ids[feas != m.node_feasible[ids]]
        e = np.arange(m.edge_src.size) if everywhere else m.incident_edges(changed)
        new = node_feas[m.edge_src[e]] & node_feas[m.edge_dst[e]]
        old = m.edge_feasible[e]
        sel = new != old
        e = e[sel]
        return edge_changes(m.edge_src[e], m.edge_dst[e], "feasible", old[sel], new[sel])

    # -- registration --------------------------------------------------------------------
    def register(self, columns: dict[str, Any]) -> str:
        """Register ``columns`` (name → array) as an Arrow table on :attr:`con` for the rest
        of the update (e.g. ids to join in SQL of your own); returns its name."""
        return self._tx.register(columns)


#: Columns selected as an expression: the weather name as its code (no string arrays).
_SELECT_AS = {"weather": "CASE weather WHEN 'light' THEN 1 WHEN 'medium' THEN 2 ELSE 0 END "
                         "AS weather"}


def _rows_to_arrays(res: dict[str, Any], columns: Iterable[str]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {"node_id": np.asarray(res["node_id"]).astype(np.int32)}
    for c in columns:
        v = np.asarray(res[c])
        if c == "weather" and v.dtype.kind in "OUS":  # names (the scan reads the column)
            v = np.select([v == "light", v == "medium"], [1, 2], 0).astype(np.int64)
        elif c == "feasible":
            v = v.astype(bool)
        elif c == "agent_mask":
            v = v.astype(np.uint64)
        elif c == "friction_factor":
            v = v.astype(np.float64)
        else:
            v = v.astype(np.int64)
        out[c] = v
    return out
