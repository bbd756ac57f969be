"""Writing one update inside the store's write transaction: the Arrow tables an update
registers, the state (``UPDATE … FROM`` the registered tables), hyperedges and memberships,
blocked runs and layer labels, and the change rows with the ``changelog`` row (an outbox:
all or nothing, with the state).
"""

from __future__ import annotations

import json
from datetime import datetime
from typing import TYPE_CHECKING, Any

import duckdb
import numpy as np
import pyarrow as pa

from ..changes import AGENT_PREFIX, ChangeSet, ChangeTable, cell_runs, expand_runs
from ..arrays import sorted_distinct
from ..errors import InputError
from ..terrain import HOPHY_CLASSES

if TYPE_CHECKING:
    from .mirror import Mirror

__all__ = ["Transaction", "insert_hyperedge", "write_log", "write_state"]


class Transaction:
    """The SQL side of one update: the connection inside ``store.write()``, the seq the update
    commits as, the updater's mirror, and the Arrow tables registered on the connection for
    the update's statements (named ``_hophy_u0``, ``_hophy_u1``, …; :meth:`unregister_all`
    drops them).  ``new_hyperedges`` says whether the update inserted hyperedges (the mirror
    reloads them if the transaction rolls back)."""

    def __init__(self, con: duckdb.DuckDBPyConnection, mirror: "Mirror", seq: int) -> None:
        self.con = con
        self.mirror = mirror
        self.seq = seq
        self._registered: list[str] = []
        self.new_hyperedges = False

    def register(self, columns: dict[str, Any]) -> str:
        """Register ``columns`` as an Arrow table on the connection; returns its name."""
        name = f"_hophy_u{len(self._registered)}"
        self.con.register(name, pa.table(columns))
        self._registered.append(name)
        return name

    def unregister_all(self) -> None:
        """Unregister every table :meth:`register` added (errors ignored)."""
        for name in self._registered:
            try:
                self.con.unregister(name)
            except duckdb.Error:
                pass
        self._registered.clear()


def insert_hyperedge(con: duckdb.DuckDBPyConnection, tx: "Transaction | None", type_: str,
                     key: str, nodes: np.ndarray, params: dict[str, Any], seq: int) -> int:
    """Insert hyperedge ``key`` (id: the next free one) created at ``seq`` and its
    memberships ``nodes``; returns its id.  ``tx`` registers the membership table (None: a
    table of its own, outside an update)."""
    he = int(con.execute("SELECT coalesce(max(hyperedge_id), -1) + 1 FROM hyperedges"
                         ).fetchall()[0][0])
    con.execute("INSERT INTO hyperedges VALUES (?, ?, ?, ?, ?)",
                [he, type_, key, json.dumps(params, sort_keys=True), seq])
    if nodes.size == 0:
        return he
    cols = {"hyperedge_id": np.full(nodes.size, he, dtype=np.int32),
            "node_id": np.asarray(nodes, dtype=np.int32)}
    if tx is not None:
        name = tx.register(cols)
        con.execute(f"INSERT INTO memberships SELECT hyperedge_id, node_id FROM {name}")
        return he
    con.register("_hophy_he", pa.table(cols))
    try:
        con.execute("INSERT INTO memberships SELECT hyperedge_id, node_id FROM _hophy_he")
    finally:
        con.unregister("_hophy_he")
    return he


_NODE_COLUMN_SQL = {
    "friction_factor": "friction_factor = c.v",
    "weather": "weather = c.v",
    "feasible": "feasible = c.v",
    "blocked_cells": "blocked_cells = c.v",
    "landcover": "landcover = c.v",
    "label": "label = c.v",
    "grade_bin": "grade_bin = c.v",
}
_WEATHER_NAMES = np.array(["dry", "light", "medium"], dtype=object)


def _node_value_column(attr: str, new: np.ndarray, missing: np.ndarray | None = None) -> Any:
    """The Arrow column holding ``new`` values of ``attr`` (null where ``missing``)."""
    if attr == "weather":
        codes = pa.array(new.astype(np.int32), mask=missing)
        return pa.DictionaryArray.from_arrays(codes, pa.array(list(_WEATHER_NAMES),
                                                              type=pa.string()))
    if attr == "feasible":
        values: np.ndarray = new != 0
    elif attr in ("blocked_cells",):
        values = new.astype(np.int32)
    elif attr in ("landcover", "label", "grade_bin"):
        values = new.astype(np.uint8)
    else:
        values = new
    return values if missing is None else pa.array(values, mask=missing)


#: Node columns no index covers: written together in one wide ``UPDATE``.
_UNINDEXED_NODE_COLUMNS = ("friction_factor", "weather", "feasible", "blocked_cells", "label")


def write_state(tx: Transaction, cs: ChangeSet, bits: dict[str, int]) -> None:
    """Persist the rows' new values: one ``UPDATE … FROM`` for the unindexed node columns
    (nulls keep a column's value), one per indexed column, plus edges, blocked cells, layer
    labels and the land-cover / agent hyperedge memberships."""
    con, n = tx.con, cs.nodes
    groups = n.groups()
    agent_attrs = [a for a, _ in groups if a.startswith(AGENT_PREFIX)]
    plain = [(a, sel) for a, sel in groups if a in _UNINDEXED_NODE_COLUMNS]
    if len(plain) > 1:
        _write_wide(tx, n, plain)
    for a, sel in groups:
        if a.startswith(AGENT_PREFIX) or (len(plain) > 1 and a in _UNINDEXED_NODE_COLUMNS):
            continue
        name = tx.register({"node_id": n.ids["node_id"][sel],
                            "v": _node_value_column(a, n.new[sel])})
        con.execute(f"UPDATE gsnodes SET {_NODE_COLUMN_SQL[a]} FROM {name} c "
                    "WHERE gsnodes.node_id = c.node_id")
    if agent_attrs:
        _write_agent_bits(tx, n, agent_attrs, bits)
    _write_landcover_memberships(tx, n)
    e = cs.edges
    if len(e):
        name = tx.register({"src": e.ids["src"], "dst": e.ids["dst"], "v": e.new != 0})
        con.execute(f"UPDATE gsnode_edges SET feasible = c.v FROM {name} c "
                    "WHERE gsnode_edges.src = c.src AND gsnode_edges.dst = c.dst")
    _write_cells(tx, cs)


def _write_wide(tx: Transaction, n: ChangeTable, plain: list[tuple[str, np.ndarray]]) -> None:
    """One ``UPDATE`` for several attributes: a row per node touched, a nullable column per
    attribute (null: that node's value stays)."""
    ids = sorted_distinct(np.concatenate([n.ids["node_id"][sel] for _, sel in plain]))
    cols: dict[str, Any] = {"node_id": ids}
    sets = []
    for a, sel in plain:
        pos = np.searchsorted(ids, n.ids["node_id"][sel])
        missing = np.ones(ids.size, dtype=bool)
        missing[pos] = False
        full = np.zeros(ids.size, dtype=np.float64)
        full[pos] = n.new[sel]
        cols[a] = _node_value_column(a, full, missing)
        sets.append(f"{a} = coalesce(c.{a}, gsnodes.{a})")
    name = tx.register(cols)
    tx.con.execute(f"UPDATE gsnodes SET {', '.join(sets)} FROM {name} c "
                   "WHERE gsnodes.node_id = c.node_id")


def _write_agent_bits(tx: Transaction, n: ChangeTable, attrs: list[str],
                      bits: dict[str, int]) -> None:
    missing = sorted({a[len(AGENT_PREFIX):] for a in attrs} - set(bits))
    if missing:
        raise InputError(f"change rows for agents {missing} come without their agent_mask bit; "
                         "an operator's plan must give ChangeRows.agent_bits[name] = "
                         "ctx.agent_bit(name) for every agent:<name> row")
    sel = n.where_any(attrs)
    ids = n.ids["node_id"][sel]
    bit = np.array([bits[a[len(AGENT_PREFIX):]] for a in n.attribute[sel]], dtype=np.uint64)
    flag = np.uint64(1) << bit
    on = n.new[sel] != 0
    u, inv = np.unique(ids, return_inverse=True)
    clear = np.zeros(u.size, dtype=np.uint64)
    setb = np.zeros(u.size, dtype=np.uint64)
    np.bitwise_or.at(clear, inv, flag)
    np.bitwise_or.at(setb, inv[on], flag[on])
    name = tx.register({"node_id": u.astype(np.int32), "keep": ~clear, "setb": setb})
    tx.con.execute(f"UPDATE gsnodes SET agent_mask = (agent_mask & c.keep) | c.setb FROM {name} c "
                   "WHERE gsnodes.node_id = c.node_id")
    # agents added after the build may have no hyperedge: their bit is the only record
    he_of = {a: tx.mirror.hyperedge_ids.get("agent=" + a[len(AGENT_PREFIX):], -1) for a in attrs}
    he = np.array([he_of[a] for a in n.attribute[sel]], dtype=np.int32)
    ok = he >= 0
    _move_memberships(tx, ids[ok], he[ok], on[ok], delete_in=None)


def _write_landcover_memberships(tx: Transaction, n: ChangeTable) -> None:
    sel = n.where("landcover")
    if not sel.any():
        return
    ids = n.ids["node_id"][sel]
    codes = n.new[sel].astype(np.int64)
    he = np.empty(ids.size, dtype=np.int32)
    for code in np.unique(codes):
        key = f"landcover={HOPHY_CLASSES[code - 1]}"
        hid = tx.mirror.hyperedge_ids.get(key)
        if hid is None:
            hid = insert_hyperedge(tx.con, tx, "terrain", key, np.zeros(0, np.int32),
                                   {"landcover": int(code), "name": HOPHY_CLASSES[code - 1]},
                                   tx.seq)
            tx.mirror.hyperedge_ids[key] = hid
            tx.new_hyperedges = True
        he[codes == code] = hid
    lc_he = [v for k, v in tx.mirror.hyperedge_ids.items() if k.startswith("landcover=")]
    _move_memberships(tx, ids, he, np.ones(ids.size, dtype=bool), delete_in=lc_he)


def _move_memberships(tx: Transaction, ids: np.ndarray, he: np.ndarray, on: np.ndarray,
                      delete_in: list[int] | None) -> None:
    """Delete (node, hyperedge) rows — or all of a node's rows in ``delete_in`` — then insert
    the rows with ``on``."""
    if ids.size == 0:
        return
    con = tx.con
    if delete_in is None:
        name = tx.register({"hyperedge_id": he, "node_id": ids.astype(np.int32)})
        con.execute(f"DELETE FROM memberships m USING {name} c WHERE m.hyperedge_id = "
                    "c.hyperedge_id AND m.node_id = c.node_id")
    else:
        name = tx.register({"node_id": ids.astype(np.int32)})
        con.execute(f"DELETE FROM memberships WHERE node_id IN (SELECT node_id FROM {name}) AND "
                    f"hyperedge_id IN ({', '.join(str(int(h)) for h in delete_in)})")
    if on.any():
        name = tx.register({"hyperedge_id": he[on], "node_id": ids[on].astype(np.int32)})
        con.execute(f"INSERT INTO memberships SELECT hyperedge_id, node_id FROM {name}")


def _write_cells(tx: Transaction, cs: ChangeSet) -> None:
    con, c = tx.con, cs.cells
    if len(c) and any(a == "blocked" for a, _ in c.groups()):
        lo, hi, new = c.runs_of("blocked")
        on = new != 0
        if (~on).any():
            off, _ = expand_runs(lo[~on], hi[~on])
            _unblock_runs(tx, np.sort(off, kind="stable"))  # linear when already ascending
        if on.any():
            name = tx.register({"cell_lo": lo[on], "cell_hi": hi[on]})
            con.execute(f"INSERT INTO blocked_runs SELECT cell_lo, cell_hi, ? FROM {name}",
                        [cs.seq])
    for attr in ("landcover", "label"):
        sel = c.where(attr)
        if sel.any():
            name = tx.register({"cell_id": c.ids["cell_id"][sel],
                                "v": c.new[sel].astype(np.uint8)})
            con.execute(f"UPDATE layers SET {attr} = c.v FROM {name} c "
                        "WHERE layers.cell_id = c.cell_id")


def _unblock_runs(tx: Transaction, off: np.ndarray) -> None:
    """Remove the sorted cell ids ``off`` from ``blocked_runs``: the runs they cut are
    replaced by what is left of them, each keeping its seq."""
    con = tx.con
    runs = con.sql("SELECT cell_lo, cell_hi, seq FROM blocked_runs ORDER BY cell_lo"
                   ).to_arrow_table()
    lo, hi = runs["cell_lo"].to_numpy(), runs["cell_hi"].to_numpy()
    hit = np.searchsorted(off, hi) > np.searchsorted(off, lo)  # some off cell in [lo, hi)
    if not hit.any():
        return
    cells, run = expand_runs(lo[hit], hi[hit])
    keep = off[np.minimum(np.searchsorted(off, cells), off.size - 1)] != cells
    nlo, nhi, nseq = cell_runs(cells[keep], runs["seq"].to_numpy()[hit][run[keep]])
    name = tx.register({"cell_lo": lo[hit]})
    con.execute(f"DELETE FROM blocked_runs WHERE cell_lo IN (SELECT cell_lo FROM {name})")
    if nlo.size:
        name = tx.register({"cell_lo": nlo, "cell_hi": nhi, "seq": nseq})
        con.execute(f"INSERT INTO blocked_runs SELECT cell_lo, cell_hi, seq FROM {name}")


def write_log(tx: Transaction, cs: ChangeSet, applied: datetime) -> None:
    """Insert the change rows (node and edge rows grouped, cell rows as runs) and the
    ``changelog`` row of ``cs``, applied at ``applied`` (UTC, naive)."""
    con = tx.con
    for table, t in (("change_node_groups", cs.nodes), ("change_edge_groups", cs.edges)):
        if len(t) == 0:
            continue
        groups = t.to_groups()
        name = tx.register(groups)
        con.execute(f"INSERT INTO {table} SELECT ?, attribute, old, new, "
                    f"{', '.join(groups.column_names[3:])} FROM {name}", [cs.seq])
    if len(cs.cells):
        name = tx.register(cs.cells.to_runs())
        con.execute(f"INSERT INTO change_cell_runs SELECT ?, cell_lo, cell_hi, attribute, old, new"
                    f" FROM {name}", [cs.seq])
    con.execute("INSERT INTO changelog VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [cs.seq, applied, cs.operator, cs.kind, json.dumps(cs.params, sort_keys=True),
                 *cs.counts(), cs.elapsed_ms])
