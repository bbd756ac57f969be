"""The updater: applies operators to a store as change sets, and reads them back.

``Updater.apply`` runs, in one ``store.write()`` transaction, the operator's plan, then writes
the state (``UPDATE … FROM`` registered Arrow tables), the change rows and the ``changelog``
row: an outbox, all or nothing.  A no-op update still takes a seq (an empty change set), so
the changelog records every accepted operator and subscribers see contiguous numbers.  One
``Updater`` per store file is the only writer of context state (its mirror assumes so).
:func:`changes_since` reads committed change sets back; :func:`define_hyperedge` adds a
hyperedge usable in ``within``.
"""

from __future__ import annotations

import json
import time
from datetime import datetime, timezone
from typing import Any, Callable, Sequence

import duckdb
import numpy as np
import pyarrow as pa

from ..changes import (AGENT_PREFIX, CELL_IDS, EDGE_IDS, KINDS, NODE_IDS, ChangeSet, ChangeTable,
                       concat)
from ..errors import InputError, StoreError
from ..store import Store
from .context import UpdateContext
from .mirror import Mirror
from .operators import Inverse, Operator
from .rows import ChangeRows
from .writer import Transaction, insert_hyperedge, write_log, write_state

__all__ = ["Updater", "changes_since", "define_hyperedge"]


def _iso(ts: datetime) -> str:
    return ts.replace(tzinfo=timezone.utc).isoformat(timespec="microseconds")


_DISPATCH = ("indexed", "scan")


class Updater:
    """Applies operators to a store opened with ``write=True``; the only writer of its state.

    ``dispatch="scan"`` selects supports by reading every GSNode instead of the indexed SQL
    intersection (the ablation baseline; same change sets).  ``before_commit(con, change_set)``
    runs inside the transaction after every row is written; an exception there rolls the whole
    update back.
    """

    def __init__(self, store: Store, *, dispatch: str = "indexed",
                 before_commit: Callable[[duckdb.DuckDBPyConnection, ChangeSet], None] | None = None,
                 ) -> None:
        if not store.writable:
            raise InputError(f"store {store.path} is open read-only; open it with "
                             "open_store(path, write=True) to apply updates")
        if dispatch not in _DISPATCH:
            raise InputError(f"dispatch must be one of {list(_DISPATCH)}, got {dispatch!r}")
        self.store = store
        self.dispatch = dispatch
        self.before_commit = before_commit
        with store.read() as con:
            self._mirror = Mirror(store, con)
            self._seq = store.seq()

    @property
    def mirror(self) -> Mirror:
        """The in-memory mirror of the store this updater keeps (read-only)."""
        return self._mirror

    def apply(self, op: Operator) -> ChangeSet:
        """Apply ``op`` in one transaction and return its committed change set.

        Within ``store.write()``: ``op.plan(ctx)`` with an :class:`UpdateContext`, the rows in
        canonical order, the state, the change rows and the changelog row, ``before_commit``;
        then the commit, and the mirror follows.  Any exception rolls everything back."""
        if not isinstance(op, Operator):
            raise InputError(f"apply needs an update operator (Rain, Block, Clear, …), got "
                             f"{type(op).__name__}")
        t0 = time.perf_counter()
        applied = datetime.now(timezone.utc).replace(tzinfo=None)
        params = json.loads(json.dumps(op.params(), sort_keys=True))
        tx = None
        try:
            with self.store.write() as con:
                seq = self._seq + 1  # the only writer: no SELECT max(seq) per update
                tx = Transaction(con, self._mirror, seq)
                rows = op.plan(UpdateContext(tx, self.dispatch))
                if not isinstance(rows, ChangeRows):
                    raise InputError(f"{type(op).__name__}.plan must return ChangeRows, got "
                                     f"{type(rows).__name__}")
                if rows.agent_bits:
                    params["agent_bits"] = dict(sorted(rows.agent_bits.items()))
                agent_cells = _agent_cell_counts(self._mirror, rows.nodes)
                if agent_cells:
                    params["agent_cells"] = agent_cells
                cs = ChangeSet(seq, op.operator, op.kind, params, _iso(applied),
                               concat(rows.nodes, NODE_IDS), concat(rows.edges, EDGE_IDS),
                               concat(rows.cells, CELL_IDS)).canonical()
                write_state(tx, cs, rows.agent_bits)
                cs = _with_elapsed(cs, 1000.0 * (time.perf_counter() - t0))
                write_log(tx, cs, applied)
                if self.before_commit is not None:
                    self.before_commit(con, cs)
                tx.unregister_all()
        except BaseException as exc:
            if tx is not None and tx.new_hyperedges:
                with self.store.read() as con:
                    self._mirror.reload_hyperedges(con)
            if isinstance(exc, duckdb.ConstraintException):
                self._check_seq()
            raise
        finally:
            if tx is not None:
                tx.unregister_all()
        self._seq = cs.seq
        self._mirror.commit(cs)
        return cs

    def _check_seq(self) -> None:
        """Raise ``StoreError`` when the changelog moved on without this updater."""
        head = self.store.seq()
        if head != self._seq:
            raise StoreError(f"store {self.store.path} has changelog seq {head}, but this "
                             f"updater last wrote {self._seq}: another updater wrote to it. "
                             "Keep one Updater per store (create a new one to continue)")

    def apply_many(self, ops: Sequence[Operator]) -> list[ChangeSet]:
        """Apply several operators, feasibility before cost before relabel (stable order)."""
        order = sorted(range(len(ops)), key=lambda i: KINDS.index(ops[i].kind))
        return [self.apply(ops[i]) for i in order]

    def apply_inverse(self, change_set: ChangeSet) -> ChangeSet:
        """Undo ``change_set`` (see :class:`Inverse`)."""
        return self.apply(Inverse(change_set))

    def changes_since(self, seq: int) -> list[ChangeSet]:
        """Committed change sets with sequence number > ``seq`` (the build, seq 0, excluded)."""
        return changes_since(self.store, seq)

    def define_hyperedge(self, type_: str, key: str, node_ids: Sequence[int],
                         params: dict[str, Any] | None = None) -> int:
        """Add a hyperedge (e.g. a region) usable in ``within``; returns its id."""
        hid = define_hyperedge(self.store, type_, key, node_ids, params)
        with self.store.read() as con:
            self._mirror.reload_hyperedges(con)
        return hid


def _agent_cell_counts(mirror: Mirror, tables: Sequence[ChangeTable]
                       ) -> dict[str, dict[str, int]]:
    """Per agent whose feasibility rows change: the unblocked cells of the nodes it loses
    (``impassable``) and of those it regains (``passable``)."""
    out: dict[str, dict[str, int]] = {}
    for t in tables:
        for a, sel in t.groups():
            if not a.startswith(AGENT_PREFIX):
                continue
            ids = t.ids["node_id"][sel].astype(np.int64)
            closing = t.new[sel] == 0
            d = out.setdefault(a[len(AGENT_PREFIX):], {"impassable": 0, "passable": 0})
            d["impassable"] += mirror.passable_cells(ids[closing])
            d["passable"] += mirror.passable_cells(ids[~closing])
    return dict(sorted(out.items()))


def _with_elapsed(cs: ChangeSet, ms: float) -> ChangeSet:
    return ChangeSet(cs.seq, cs.operator, cs.kind, cs.params, cs.applied_at, cs.nodes, cs.edges,
                     cs.cells, elapsed_ms=float(ms))


def define_hyperedge(store: Store, type_: str, key: str, node_ids: Sequence[int],
                     params: dict[str, Any] | None = None) -> int:
    """Insert a hyperedge and its memberships in one transaction; returns its id.

    Raises ``InputError`` when the key exists or a node id is out of range.
    """
    if not isinstance(type_, str) or not type_ or not isinstance(key, str) or "=" not in key:
        raise InputError(f"hyperedge type must be a name and key look like 'name=value', got "
                         f"{type_!r}, {key!r}")
    nodes = np.unique(np.asarray(node_ids, dtype=np.int64))
    with store.transaction() as con:
        n = int(con.execute("SELECT count(*) FROM gsnodes").fetchall()[0][0])
        if nodes.size and (nodes.min() < 0 or nodes.max() >= n):
            raise InputError(f"hyperedge nodes must be GSNode ids 0..{n - 1}")
        if con.execute("SELECT count(*) FROM hyperedges WHERE key = ?", [key]).fetchall()[0][0]:
            raise InputError(f"a hyperedge with key {key!r} exists; choose another key")
        seq = int(con.execute("SELECT coalesce(max(seq), 0) FROM changelog").fetchall()[0][0])
        return insert_hyperedge(con, None, type_, key, nodes.astype(np.int32), params or {}, seq)


def changes_since(store: Store, seq: int) -> list[ChangeSet]:
    """Change sets with sequence number > ``seq`` read back from the store, oldest first."""
    if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or seq < 0:
        raise InputError(f"seq must be an integer >= 0, got {seq!r}")
    with store.read() as con:
        log = con.execute("SELECT seq, applied_at, operator, kind, params, elapsed_ms FROM changelog"
                          " WHERE seq > ? AND seq > 0 ORDER BY seq", [int(seq)]).fetchall()
        tabs = {}
        for table, lists in (("change_node_groups", "node_ids"),
                             ("change_edge_groups", "src_ids, dst_ids"),
                             ("change_cell_runs", "cell_lo, cell_hi")):
            tabs[table] = con.sql(
                f"SELECT seq, {lists}, attribute, old_value AS old, new_value AS new FROM {table}"
                f" WHERE seq > {int(seq)}").to_arrow_table()
    split = {"change_nodes": _split_by_seq(tabs["change_node_groups"],
                                           lambda t: ChangeTable.from_groups(t, NODE_IDS)),
             "change_edges": _split_by_seq(tabs["change_edge_groups"],
                                           lambda t: ChangeTable.from_groups(t, EDGE_IDS)),
             "change_cells": _split_by_seq(tabs["change_cell_runs"], ChangeTable.from_runs)}
    out = []
    for s, applied, operator, kind, params, elapsed in log:
        parts = [split[t].get(int(s), ChangeTable.empty(ids)) for t, ids in
                 (("change_nodes", NODE_IDS), ("change_edges", EDGE_IDS),
                  ("change_cells", CELL_IDS))]
        out.append(ChangeSet(int(s), operator, kind, json.loads(params), _iso(applied), *parts,
                             elapsed_ms=float(elapsed)).canonical())
    return out


def _split_by_seq(tab: pa.Table, decode: Callable[[pa.Table], ChangeTable]
                  ) -> dict[int, ChangeTable]:
    """The rows of a change table read back from the store, decoded per seq."""
    if tab.num_rows == 0:
        return {}
    order = np.argsort(tab["seq"].to_numpy(), kind="stable")
    tab = tab.take(pa.array(order))
    seqs = tab["seq"].to_numpy()
    heads = np.concatenate([[0], np.flatnonzero(np.diff(seqs)) + 1, [seqs.size]])
    return {int(seqs[a]): decode(tab.slice(a, b - a)) for a, b in zip(heads[:-1], heads[1:])}
