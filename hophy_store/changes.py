"""Change sets: what one committed update operator changed, with old and new values.

A ``ChangeSet`` has three typed change tables (GSNodes, directed GSNode edges, cells), each
``(id…, attribute, old, new)``; values are float64 (booleans 0/1, weather codes 0 dry / 1 light /
2 medium, class codes).  Node attributes: ``friction_factor``, ``weather``, ``feasible``,
``blocked_cells``, ``agent:<name>`` (one bit of ``agent_mask``), ``landcover``, ``label``,
``grade_bin``.  Edge attribute: ``feasible``.  Cell attributes: ``blocked`` (0/1),
``landcover``, ``label``.

Rows are in canonical order: feasibility attributes first, then cost, then relabel, each by
id; every (id, attribute) appears at most once, so applying the rows in any order gives the
same state.  ``apply_to_state`` is the pure function a planner uses to mirror the store.
"""

from __future__ import annotations

from operator import itemgetter
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import pyarrow as pa

from .arrays import distinct_count, drop_repeats
from .container import ContainerFormat, decode_container, encode_container
from .errors import InputError
from .runs import cell_runs, expand_runs, nan_equal
from .snapshot import NodeState
from .weather import WEATHER_CODE, WEATHER_LEVELS

KINDS: tuple[str, ...] = ("feasibility", "cost", "relabel")
NODE_ATTRIBUTES: tuple[str, ...] = ("blocked_cells", "feasible", "agent:", "friction_factor",
                                    "weather", "landcover", "label", "grade_bin")
EDGE_ATTRIBUTES: tuple[str, ...] = ("feasible",)
CELL_ATTRIBUTES: tuple[str, ...] = ("blocked", "landcover", "label")
AGENT_PREFIX = "agent:"

#: The change-set payload: node rows, edge rows, cell rows as runs (version 2: cell runs).
CHANGE_SET_FORMAT = ContainerFormat(magic=b"HOPHYCHG", version=2, what="change set", named=False,
                                    version_words="change set encoding version",
                                    upgrade="upgrade hophy on both ends",
                                    magic_words="bad magic bytes", tables_words="change rows",
                                    sort_keys=True)


def _sorted(a: np.ndarray) -> bool:
    return bool(a.size < 2 or (a[1:] >= a[:-1]).all())


def strictly_increasing(a: np.ndarray) -> bool:
    """True when the ids ascend with no repeats (sorted and distinct)."""
    return bool(a.size < 2 or (a[1:] > a[:-1]).all())


def _attr_rank(attribute: str, order: tuple[str, ...]) -> int:
    if attribute.startswith(AGENT_PREFIX) and AGENT_PREFIX in order:
        return order.index(AGENT_PREFIX)
    try:
        return order.index(attribute)
    except ValueError:
        raise InputError(f"unknown change attribute {attribute!r}; known: {list(order)}") from None


@dataclass(frozen=True, eq=False)
class ChangeTable:
    """Change rows for one entity type: ``ids`` int columns, ``attribute``, ``old``, ``new``."""

    ids: dict[str, np.ndarray]
    attribute: np.ndarray  # str (M,)
    old: np.ndarray  # float64 (M,)
    new: np.ndarray  # float64 (M,)
    #: (attribute, row indices) per attribute, computed once (tables are immutable)
    _groups: list[tuple[str, np.ndarray]] | None = field(default=None, repr=False, compare=False)
    _runs: pa.Table | None = field(default=None, repr=False, compare=False)

    @classmethod
    def empty(cls, id_cols: dict[str, type]) -> "ChangeTable":
        return cls({k: np.zeros(0, dtype=t) for k, t in id_cols.items()},
                   np.zeros(0, dtype=str), np.zeros(0), np.zeros(0))

    def __len__(self) -> int:
        return int(self.attribute.shape[0])

    def groups(self) -> list[tuple[str, np.ndarray]]:
        """(attribute, row indices) per distinct attribute, in first-seen order.

        Rows usually come in runs of one attribute, so this compares neighbours instead of
        sorting strings; the result is kept (a blockage has hundreds of thousands of rows)."""
        if self._groups is None:
            object.__setattr__(self, "_groups", self._find_groups())
        return self._groups  # type: ignore[return-value]

    def _find_groups(self) -> list[tuple[str, np.ndarray]]:
        n = len(self)
        if n == 0:
            return []
        a = self.attribute
        if a.strides == (0,):  # one attribute broadcast over every row (see _table)
            return [(str(a[0]), np.arange(n))]
        heads = np.concatenate([[0], np.flatnonzero(a[1:] != a[:-1]) + 1, [n]])
        runs: dict[str, list[np.ndarray]] = {}
        for lo, hi in zip(heads[:-1], heads[1:]):
            runs.setdefault(str(a[lo]), []).append(np.arange(lo, hi))
        return [(k, v[0] if len(v) == 1 else np.concatenate(v)) for k, v in runs.items()]

    def canonical(self, order: tuple[str, ...]) -> "ChangeTable":
        """Rows sorted by (attribute rank, attribute, ids…)."""
        if len(self) == 0:
            return self
        parts = []
        for attr, idx in sorted(self.groups(), key=lambda g: (_attr_rank(g[0], order), g[0])):
            keys = [self.ids[k][idx] for k in reversed(list(self.ids))]
            parts.append(idx[np.lexsort(keys)] if len(keys) > 1 or not _sorted(keys[0])
                         else idx)
        idx = np.concatenate(parts)
        if np.array_equal(idx, np.arange(len(self))):
            return self
        out = self.take(idx)
        heads = np.cumsum([0] + [p.size for p in parts])
        names = [a for a, _ in sorted(self.groups(), key=lambda g: (_attr_rank(g[0], order), g[0]))]
        object.__setattr__(out, "_groups", [(a, np.arange(lo, hi)) for a, lo, hi in
                                            zip(names, heads[:-1], heads[1:])])
        return out

    def attribute_arrow(self) -> pa.Array:
        """The attribute column as a dictionary-encoded Arrow array (cheap to build)."""
        names: list[str] = []
        codes = np.empty(len(self), dtype=np.int32)
        for i, (attr, idx) in enumerate(self.groups()):
            names.append(attr)
            codes[idx] = i
        return pa.DictionaryArray.from_arrays(pa.array(codes), pa.array(names, type=pa.string()))

    def take(self, idx: np.ndarray) -> "ChangeTable":
        return ChangeTable({k: v[idx] for k, v in self.ids.items()}, self.attribute[idx],
                           self.old[idx], self.new[idx])

    def inverse(self) -> "ChangeTable":
        rev = np.arange(len(self))[::-1]
        t = self.take(rev)
        return ChangeTable(t.ids, t.attribute, t.new, t.old)

    def equals(self, other: "ChangeTable") -> bool:
        return (list(self.ids) == list(other.ids)
                and all(np.array_equal(self.ids[k], other.ids[k]) for k in self.ids)
                and np.array_equal(self.attribute.astype(str), other.attribute.astype(str))
                and np.array_equal(self.old, other.old, equal_nan=True)
                and np.array_equal(self.new, other.new, equal_nan=True))

    def where(self, attribute: str) -> np.ndarray:
        """Bool mask of the rows for ``attribute``."""
        mask = np.zeros(len(self), dtype=bool)
        for attr, idx in self.groups():
            if attr == attribute:
                mask[idx] = True
        return mask

    def part(self, attribute: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(first id column, old, new)`` of ``attribute``'s rows: views when the rows are
        contiguous (always in canonical order), copies otherwise."""
        for attr, idx in self.groups():
            if attr == attribute:
                ids = next(iter(self.ids.values()))
                if idx.size and idx[-1] - idx[0] + 1 == idx.size:
                    sl = slice(int(idx[0]), int(idx[-1]) + 1)
                    return ids[sl], self.old[sl], self.new[sl]
                return ids[idx], self.old[idx], self.new[idx]
        first = next(iter(self.ids.values()))
        return first[:0], self.old[:0], self.new[:0]

    def where_any(self, attributes: tuple[str, ...] | list[str]) -> np.ndarray:
        """Bool mask of the rows for any of ``attributes``."""
        mask = np.zeros(len(self), dtype=bool)
        for attr, idx in self.groups():
            if attr in attributes:
                mask[idx] = True
        return mask

    def to_runs(self) -> pa.Table:
        """A cell change table as runs: ``cell_lo``, ``cell_hi`` (exclusive), ``attribute``,
        ``old``, ``new`` (a blockage of a polygon is a few runs per raster row)."""
        if list(self.ids) != ["cell_id"]:
            raise InputError(f"only cell change tables encode as runs, not {list(self.ids)}")
        if self._runs is None:
            object.__setattr__(self, "_runs", self._encode_runs())
        return self._runs  # type: ignore[return-value]

    def _encode_runs(self) -> pa.Table:
        codes = self.attribute_arrow()
        lo, hi, code, old, new = cell_runs(self.ids["cell_id"],
                                           codes.indices.to_numpy(zero_copy_only=False),
                                           self.old, self.new)
        attr = pa.DictionaryArray.from_arrays(pa.array(code.astype(np.int32)), codes.dictionary)
        return pa.table({"cell_lo": lo, "cell_hi": hi, "attribute": attr, "old": old,
                         "new": new})

    @classmethod
    def from_runs(cls, tab: pa.Table) -> "ChangeTable":
        """Inverse of :meth:`to_runs`."""
        missing = [c for c in ("cell_lo", "cell_hi", "attribute", "old", "new")
                   if c not in tab.column_names]
        if missing:
            raise InputError(f"cell run table lacks columns {missing}")
        runs = cls.from_arrow(tab.rename_columns(
            ["cell_id" if c == "cell_lo" else c for c in tab.column_names]), CELL_IDS)
        ids, run = expand_runs(runs.ids["cell_id"], tab["cell_hi"].to_numpy())
        one = len(runs) > 0 and (runs.attribute == runs.attribute[0]).all()
        attr = np.broadcast_to(runs.attribute[:1], (ids.size,)) if one else runs.attribute[run]
        return cls({"cell_id": ids}, attr, runs.old[run], runs.new[run])

    def assign_cells(self, attribute: str, layer: np.ndarray) -> None:
        """Write the new values of ``attribute``'s cell rows into the flat ``layer`` in place,
        run by run when the rows form long runs (a blockage), cell by cell otherwise."""
        sel = self.where(attribute)
        if not sel.any():
            return
        lo, hi, new = self.runs_of(attribute)
        if 16 * lo.size <= int(sel.sum()):
            for a, b, v in zip(lo.tolist(), hi.tolist(), new.astype(layer.dtype)):
                layer[a:b] = v
        else:
            layer[self.ids["cell_id"][sel]] = self.new[sel].astype(layer.dtype)

    def runs_of(self, attribute: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(cell_lo, cell_hi, new)`` of ``attribute``'s runs (see :meth:`to_runs`); in
        canonical order they ascend and are disjoint."""
        runs = self.to_runs()
        attr = runs["attribute"].combine_chunks()
        names = attr.dictionary.to_pylist()
        if attribute not in names:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty, np.zeros(0)
        mine = attr.indices.to_numpy(zero_copy_only=False) == names.index(attribute)
        return (runs["cell_lo"].to_numpy()[mine], runs["cell_hi"].to_numpy()[mine],
                runs["new"].to_numpy()[mine])

    def to_groups(self) -> pa.Table:
        """The rows grouped by (attribute, old, new): ``attribute``, ``old``, ``new`` and one
        list column per id column (``node_id`` → ``node_ids``, ``src`` → ``src_ids``), ids
        ascending within a group.  The store keeps node and edge changes this way: a rain
        over a map is a group per land-cover class plus one for the weather, not a row per
        node."""
        n = len(self)
        codes = self.attribute_arrow()
        code = codes.indices.to_numpy(zero_copy_only=False)
        keys = [self.ids[k] for k in reversed(list(self.ids))]
        order = np.lexsort((*keys, self.new, self.old, code)) if n else np.zeros(0, np.int64)
        c, o, w = code[order], self.old[order], self.new[order]
        cut = (c[1:] != c[:-1]) | ~nan_equal(o[1:], o[:-1]) | ~nan_equal(w[1:], w[:-1])
        heads = np.concatenate([[0], np.flatnonzero(cut) + 1, [n]]) if n else np.zeros(1, int)
        first = heads[:-1]
        offsets = pa.array(heads.astype(np.int32))
        cols: dict[str, Any] = {
            "attribute": pa.DictionaryArray.from_arrays(pa.array(c[first].astype(np.int32)),
                                                        codes.dictionary),
            "old": o[first], "new": w[first]}
        for k, v in self.ids.items():
            cols[_list_name(k)] = pa.ListArray.from_arrays(offsets, pa.array(v[order]))
        return pa.table(cols)

    @classmethod
    def from_groups(cls, tab: pa.Table, id_cols: dict[str, type]) -> "ChangeTable":
        """Inverse of :meth:`to_groups` (rows in group order)."""
        lists = [_list_name(k) for k in id_cols]
        missing = [c for c in ("attribute", "old", "new", *lists) if c not in tab.column_names]
        if missing:
            raise InputError(f"change group table lacks columns {missing}")
        if tab.num_rows == 0:
            return cls.empty(id_cols)
        sizes = np.diff(tab[lists[0]].combine_chunks().offsets.to_numpy())
        g = np.repeat(np.arange(tab.num_rows), sizes)
        ids = {k: tab[name].combine_chunks().flatten().to_numpy(zero_copy_only=False).astype(t)
               for (k, t), name in zip(id_cols.items(), lists)}
        return cls(ids, _attribute_column(tab)[g], _float_column(tab, "old")[g],
                   _float_column(tab, "new")[g])

    def to_arrow(self) -> pa.Table:
        cols: dict[str, Any] = dict(self.ids)
        cols["attribute"] = self.attribute_arrow()
        cols["old"] = self.old
        cols["new"] = self.new
        return pa.table(cols)

    @classmethod
    def from_arrow(cls, tab: pa.Table, id_cols: dict[str, type]) -> "ChangeTable":
        missing = [c for c in (*id_cols, "attribute", "old", "new") if c not in tab.column_names]
        if missing:
            raise InputError(f"change table lacks columns {missing}")
        return cls({k: tab[k].to_numpy().astype(t) for k, t in id_cols.items()},
                   _attribute_column(tab), _float_column(tab, "old"), _float_column(tab, "new"))


def _attribute_column(tab: pa.Table) -> np.ndarray:
    """The ``attribute`` column as a str array (decoded through its dictionary)."""
    if tab.num_rows == 0:  # no dictionary to decode (and no pyarrow.compute import)
        return np.zeros(0, dtype=str)
    col = tab["attribute"].combine_chunks()
    if not pa.types.is_dictionary(col.type):
        col = col.dictionary_encode()
    names = np.array(col.dictionary.to_pylist() or [""], dtype=str)
    return names[col.indices.to_numpy(zero_copy_only=False).astype(np.int64)].reshape(-1)


def _float_column(tab: pa.Table, name: str) -> np.ndarray:
    return tab[name].to_numpy(zero_copy_only=False).astype(np.float64)


def _list_name(id_column: str) -> str:
    """The list column of an id column in a group table: ``node_id`` → ``node_ids``."""
    return id_column + "s" if id_column.endswith("_id") else id_column + "_ids"


NODE_IDS: dict[str, type] = {"node_id": np.int32}
EDGE_IDS: dict[str, type] = {"src": np.int32, "dst": np.int32}
CELL_IDS: dict[str, type] = {"cell_id": np.int64}


def node_changes(node_id: np.ndarray, attribute: np.ndarray | str, old: np.ndarray,
                 new: np.ndarray) -> ChangeTable:
    """A node change table (``attribute`` may be one string for all rows)."""
    return _table(NODE_IDS, (node_id,), attribute, old, new)


def edge_changes(src: np.ndarray, dst: np.ndarray, attribute: np.ndarray | str, old: np.ndarray,
                 new: np.ndarray) -> ChangeTable:
    return _table(EDGE_IDS, (src, dst), attribute, old, new)


def cell_changes(cell_id: np.ndarray, attribute: np.ndarray | str, old: np.ndarray,
                 new: np.ndarray) -> ChangeTable:
    return _table(CELL_IDS, (cell_id,), attribute, old, new)


def _table(id_cols: dict[str, type], ids: tuple[np.ndarray, ...], attribute: np.ndarray | str,
           old: np.ndarray, new: np.ndarray) -> ChangeTable:
    n = int(np.asarray(ids[0]).shape[0])
    attr = (np.broadcast_to(np.array(attribute), (n,)) if isinstance(attribute, str)
            else np.asarray(attribute, dtype=str))
    return ChangeTable({k: np.asarray(v).astype(t) for (k, t), v in zip(id_cols.items(), ids)},
                       attr.reshape(n), np.asarray(old, np.float64).reshape(n),
                       np.asarray(new, np.float64).reshape(n))


def concat(tables: list[ChangeTable], id_cols: dict[str, type]) -> ChangeTable:
    """Stack change tables with the same id columns."""
    tables = [t for t in tables if len(t)]
    if not tables:
        return ChangeTable.empty(id_cols)
    if (len(tables) == 1 and list(tables[0].ids) == list(id_cols)
            and all(tables[0].ids[k].dtype == dt for k, dt in id_cols.items())
            and tables[0].attribute.dtype.kind == "U"):
        return tables[0]  # immutable: nothing to copy
    return ChangeTable({k: np.concatenate([t.ids[k] for t in tables]).astype(dt)
                        for k, dt in id_cols.items()},
                       np.concatenate([t.attribute if t.attribute.dtype.kind == "U"
                                       else t.attribute.astype(str) for t in tables]),
                       np.concatenate([t.old for t in tables]),
                       np.concatenate([t.new for t in tables]))


@dataclass(frozen=True, eq=False)
class ChangeSet:
    """One committed update: changelog fields plus node, edge and cell change rows.

    ``seq`` is the changelog sequence number, ``kind`` one of ``KINDS``, ``params`` the
    operator's parameters (JSON-able), ``applied_at`` an ISO-8601 UTC time and
    ``elapsed_ms`` the store-side time up to the changelog row (the commit follows it).
    """

    seq: int
    operator: str
    kind: str
    params: dict[str, Any]
    applied_at: str
    nodes: ChangeTable = field(default_factory=lambda: ChangeTable.empty(NODE_IDS))
    edges: ChangeTable = field(default_factory=lambda: ChangeTable.empty(EDGE_IDS))
    cells: ChangeTable = field(default_factory=lambda: ChangeTable.empty(CELL_IDS))
    elapsed_ms: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"change set kind {self.kind!r} is not one of {list(KINDS)}")
        if self.seq < 0:
            raise InputError(f"change set seq must be >= 0, got {self.seq}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ChangeSet):
            return NotImplemented
        return (self.seq == other.seq and self.operator == other.operator
                and self.kind == other.kind and self.params == other.params
                and self.applied_at == other.applied_at and self.elapsed_ms == other.elapsed_ms
                and self.nodes.equals(other.nodes) and self.edges.equals(other.edges)
                and self.cells.equals(other.cells))

    __hash__ = None  # type: ignore[assignment]

    def is_empty(self) -> bool:
        return len(self.nodes) == 0 and len(self.edges) == 0 and len(self.cells) == 0

    def canonical(self) -> "ChangeSet":
        """The same change set with rows in canonical order."""
        return ChangeSet(self.seq, self.operator, self.kind, self.params, self.applied_at,
                         self.nodes.canonical(NODE_ATTRIBUTES),
                         self.edges.canonical(EDGE_ATTRIBUTES),
                         self.cells.canonical(CELL_ATTRIBUTES), self.elapsed_ms)

    def affected_nodes(self) -> np.ndarray:
        """Sorted int32 ids of GSNodes with a node row or an incident edge row.

        Every operator that changes cells also writes a row for their nodes (blocked-cell
        counts, land cover), so cell changes are covered too.
        """
        parts = [self.nodes.ids["node_id"], self.edges.ids["src"], self.edges.ids["dst"]]
        return np.unique(np.concatenate(parts).astype(np.int32))

    def inverse(self) -> "ChangeSet":
        """Old and new swapped, rows in reverse order (not yet committed: seq stays)."""
        params: dict[str, Any] = {"inverse_of": self.seq, "operator": self.operator}
        if "agent_bits" in self.params:
            params["agent_bits"] = dict(self.params["agent_bits"])
        return ChangeSet(self.seq, "inverse", self.kind, params, self.applied_at,
                         self.nodes.inverse(), self.edges.inverse(), self.cells.inverse(),
                         self.elapsed_ms)

    def counts(self) -> tuple[int, int, int]:
        """Distinct GSNodes, directed edges and cells with at least one change row."""
        n = distinct_count(self.nodes.ids["node_id"])
        e = distinct_count(self.edges.ids["src"].astype(np.int64) * (1 << 32)
                           + self.edges.ids["dst"].astype(np.int64))
        cells = self.cells.ids["cell_id"]
        if len(self.cells.groups()) == 1 and strictly_increasing(cells):
            c = int(cells.size)  # one attribute, ids increasing: all distinct
        else:
            c = distinct_count(cells)
        return n, e, c

    def summary(self) -> dict[str, Any]:
        """seq, operator, kind, distinct nodes / edges / cells changed and change rows; for a
        change of agent feasibility also ``agent_cells``: per agent, how many cells became
        ``impassable`` and ``passable`` for it."""
        n, e, c = self.counts()
        out = {"seq": self.seq, "operator": self.operator, "kind": self.kind,
               "nodes": n, "edges": e, "cells": c,
               "rows": len(self.nodes) + len(self.edges) + len(self.cells),
               "elapsed_ms": self.elapsed_ms}
        if "agent_cells" in self.params:
            out["agent_cells"] = self.params["agent_cells"]
        return out

    # -- encoding ------------------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        """Compact encoding: a header, JSON metadata and three Arrow IPC streams (node rows, edge
        rows, cell rows as runs)."""
        meta = {"seq": self.seq, "operator": self.operator, "kind": self.kind,
                "params": self.params, "applied_at": self.applied_at,
                "elapsed_ms": self.elapsed_ms}
        tables = (self.nodes.to_arrow(), self.edges.to_arrow(), self.cells.to_runs())
        return encode_container(CHANGE_SET_FORMAT, meta, tables)

    @classmethod
    def from_bytes(cls, data: bytes) -> "ChangeSet":
        """Decode :meth:`to_bytes` output; raises ``InputError`` when the bytes are malformed."""
        meta, tabs = decode_container(CHANGE_SET_FORMAT, data, count=3)
        try:
            tables = [ChangeTable.from_arrow(tabs[0], NODE_IDS),
                      ChangeTable.from_arrow(tabs[1], EDGE_IDS), ChangeTable.from_runs(tabs[2])]
            return cls(int(meta["seq"]), str(meta["operator"]), str(meta["kind"]),
                       dict(meta["params"]), str(meta["applied_at"]), *tables,
                       elapsed_ms=float(meta["elapsed_ms"]))
        except InputError:
            raise
        except (ValueError, KeyError, TypeError, pa.ArrowException) as exc:
            raise InputError(f"malformed change set: {exc}") from None

    # -- mirroring -------------------------------------------------------------------------------
    def apply_to_state(self, state: NodeState, blocked_cell_ids: np.ndarray, *,
                       agent_bits: Mapping[str, int] | None = None, check: bool = True,
                       ) -> tuple[NodeState, np.ndarray]:
        """New (state, sorted blocked cell ids) after this change set; inputs are not modified.

        ``agent_bits`` maps agent names to their ``agent_mask`` bit (default: the change set's
        ``params['agent_bits']``).  With ``check`` the current values must equal the rows'
        old values, else ``InputError`` (the mirror is out of step: resync from a snapshot).
        Relabel attributes (landcover, label, grade_bin) are not part of ``NodeState``; see
        :func:`apply_to_labels`.
        """
        st = state.copy()
        bits = dict(self.params.get("agent_bits", {}))
        bits.update(agent_bits or {})
        n = self.nodes
        for attr, sel in n.groups():
            ids = n.ids["node_id"][sel].astype(np.int64)
            old, new = n.old[sel], n.new[sel]
            cur = _current(st, str(attr), ids, bits)
            if cur is None:
                continue
            if check and not np.array_equal(cur, old):
                bad = int(ids[np.flatnonzero(cur != old)[0]])
                raise InputError(f"change set {self.seq}: node {bad} {attr} differs from the "
                                 "change's old value; the state is out of step, resync from a "
                                 "snapshot")
            _assign(st, str(attr), ids, new, bits)
        blocked = _apply_blocked(self, np.asarray(blocked_cell_ids, dtype=np.int64), check)
        return st, blocked


def _current(st: NodeState, attr: str, ids: np.ndarray, bits: Mapping[str, int]) -> np.ndarray | None:
    if attr == "friction_factor":
        return st.friction_factor[ids]
    if attr == "feasible":
        return st.feasible[ids].astype(np.float64)
    if attr == "blocked_cells":
        return st.blocked_cells[ids].astype(np.float64)
    if attr == "weather":
        if ids.size == 0:
            return np.zeros(0)
        names = itemgetter(*ids.tolist())(st.weather) if ids.size > 1 else (st.weather[ids[0]],)
        return np.fromiter(map(WEATHER_CODE.__getitem__, names), np.float64, ids.size)
    if attr.startswith(AGENT_PREFIX):
        bit = _agent_bit(attr, bits)
        return ((st.agent_mask[ids] >> np.uint64(bit)) & np.uint64(1)).astype(np.float64)
    return None


def _assign(st: NodeState, attr: str, ids: np.ndarray, new: np.ndarray,
            bits: Mapping[str, int]) -> None:
    if attr == "friction_factor":
        st.friction_factor[ids] = new
    elif attr == "feasible":
        st.feasible[ids] = new != 0
    elif attr == "blocked_cells":
        st.blocked_cells[ids] = new.astype(np.int32)
    elif attr == "weather":
        # one vectorised pass over an object array beats a Python loop over thousands of ids
        names = np.array(st.weather, dtype=object)
        names[ids] = np.asarray(WEATHER_LEVELS, dtype=object)[new.astype(np.int64)]
        st.weather[:] = names.tolist()
    elif attr.startswith(AGENT_PREFIX):
        b = np.uint64(1) << np.uint64(_agent_bit(attr, bits))
        on = new != 0
        st.agent_mask[ids[on]] |= b
        st.agent_mask[ids[~on]] &= ~b


def _agent_bit(attr: str, bits: Mapping[str, int]) -> int:
    name = attr[len(AGENT_PREFIX):]
    if name not in bits:
        raise InputError(f"change attribute {attr!r}: agent bit unknown; pass "
                         f"agent_bits={{'{name}': bit}} (the store's agents.bit)")
    return int(bits[name])


def _apply_blocked(cs: ChangeSet, blocked: np.ndarray, check: bool) -> np.ndarray:
    """The sorted blocked cell ids after the change set's ``blocked`` rows (merges of sorted
    arrays: blockages can hold hundreds of thousands of cells)."""
    ids, old, new_v = cs.cells.part("blocked")
    blocked = blocked if _sorted(blocked) else np.sort(blocked)
    if ids.size == 0:
        return blocked
    ids = ids.astype(np.int64, copy=False)
    new = new_v != 0
    if check:
        was = _members(ids, blocked)
        if not np.array_equal(was, old != 0):
            raise InputError(f"change set {cs.seq}: blocked cells differ from the change's old "
                             "values; resync from a snapshot")
    if blocked.size == 0 and new.all() and strictly_increasing(ids):
        return ids.copy()  # a first blockage: its sorted cells are the blocked set
    off = ids[~new]
    if not _sorted(off):
        off = np.sort(off)
    on = ids[new]
    if not _sorted(on):
        on = np.sort(on)
    out = np.concatenate([blocked[~_members(blocked, off)] if off.size else blocked, on])
    out.sort(kind="stable")  # two sorted runs: a linear merge
    return drop_repeats(out)


def _members(values: np.ndarray, sorted_set: np.ndarray) -> np.ndarray:
    """Bool per value: is it in ``sorted_set`` (binary search, no hashing)."""
    if sorted_set.size == 0:
        return np.zeros(values.shape, dtype=bool)
    pos = np.minimum(np.searchsorted(sorted_set, values), sorted_set.size - 1)
    return sorted_set[pos] == values


def apply_to_labels(cs: ChangeSet, node_landcover: np.ndarray, node_label: np.ndarray,
                    node_grade_bin: np.ndarray, cell_landcover: np.ndarray,
                    cell_label: np.ndarray) -> None:
    """Apply relabel rows in place to a planner's label arrays (cells flat, row-major)."""
    targets = {"landcover": node_landcover, "label": node_label, "grade_bin": node_grade_bin}
    for attr, arr in targets.items():
        sel = cs.nodes.where(attr)
        arr[cs.nodes.ids["node_id"][sel]] = cs.nodes.new[sel].astype(arr.dtype)
    for attr, arr in (("landcover", cell_landcover), ("label", cell_label)):
        sel = cs.cells.where(attr)
        arr.reshape(-1)[cs.cells.ids["cell_id"][sel]] = cs.cells.new[sel].astype(arr.dtype)
