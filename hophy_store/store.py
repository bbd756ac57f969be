"""The DuckDB store: one file per map holding layers, hierarchy, hyperedges, agents, changelog.

The file is the source of truth and plain SQL reads it.  ``create_store`` writes a new file
atomically (a temporary file renamed into place, so a failed build leaves nothing behind);
``open_store`` opens read-only unless asked to write and checks the schema version.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Sequence

import duckdb
import numpy as np
import pyarrow as pa

from .agentspec import AgentSpec
from .derived import (LAYER_COLUMNS, cache_stamp, layer_cache_stamp, layers_seq, load_layer_cache,
                      save_layer_cache)
from .errors import InputError, NotFoundError, ReadOnlyError, SchemaVersionError, StoreError
from .grid import Grid
from .hierarchy import BuildParams, Hierarchy
from .hyperedges import agent_mask, build_hyperedges
from .runs import cell_runs, expand_runs
from .terrain import HOPHY_CLASSES, Terrain

#: Schema version this library reads and writes (2: cell state and cell change rows as runs;
#: a version-1 store is upgraded in place when opened for writing).
SCHEMA_VERSION = 4
LIBRARY_VERSION = "0.1.0"

#: Statement types the read-only SQL interface runs.
_READ_ONLY_TYPES = {duckdb.StatementType.SELECT}

logger = logging.getLogger(__name__)


def schema_sql() -> list[tuple[str, str]]:
    """The DDL files shipped with the package, as (name, text), in apply order."""
    root = resources.files("hophy_store.schema")
    files = sorted(p for p in root.iterdir() if p.name.endswith(".sql"))
    return [(p.name, p.read_text(encoding="utf-8")) for p in files]


@dataclass(frozen=True)
class MapInfo:
    """The ``maps`` row: georeference, build parameters and provenance."""

    name: str
    grid: Grid
    params: BuildParams
    valid_cells: int
    build_seconds: float
    built_at: str
    source: dict[str, Any]


class Store:
    """An open HOPHY store.  Use as a context manager; one writer process at a time.

    Reads: the read methods (:meth:`seq`, :meth:`load_terrain`, :meth:`node_state`, …),
    :meth:`sql` (one read-only SELECT) and :meth:`read` (the connection, with the store lock
    held, for reads of your own).  Writes (``write=True``): :meth:`write`, the transaction
    update operators write in (one DuckDB thread, commit or roll back), and
    :meth:`transaction` (commit or roll back, threads as they are).  One lock per store
    serialises the threads sharing it.
    """

    def __init__(self, path: Path, con: duckdb.DuckDBPyConnection, *, writable: bool) -> None:
        self.path = path
        self.con = con
        self.writable = writable
        self._lock = threading.RLock()
        self._map_info: MapInfo | None = None
        self._threads: int | None = None  # DuckDB's thread setting while on one thread
        self._threads_default: int | None = None  # read on the first update

    # -- lifecycle -----------------------------------------------------------------------
    def close(self) -> None:
        with self._lock:
            if self.con is not None:
                self.con.close()
                self.con = None  # type: ignore[assignment]

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _require_open(self) -> duckdb.DuckDBPyConnection:
        con = self._raw_con()
        if self._threads is not None:  # back to all threads for anything but updates
            with self._lock:
                if self._threads is not None:
                    con.execute(f"SET threads = {int(self._threads)}")
                    self._threads = None
        return con

    def _raw_con(self) -> duckdb.DuckDBPyConnection:
        if self.con is None:
            raise StoreError(f"store {self.path} is closed")
        return self.con

    def _single_threaded(self) -> duckdb.DuckDBPyConnection:
        """The connection with DuckDB on one thread, kept so until the store is next used for
        anything else (reads, SQL, snapshots restore the setting).  An update's statements
        touch thousands of rows, where waking a thread pool costs more than it saves, and
        switching the setting costs about 0.6 ms each way: back-to-back updates switch once.
        Call with ``_lock`` held."""
        con = self._raw_con()
        if self._threads is None:
            if self._threads_default is None:
                self._threads_default = int(
                    con.execute("SELECT current_setting('threads')").fetchall()[0][0])
            if self._threads_default > 1:
                con.execute("SET threads = 1")
                self._threads = self._threads_default
        return con

    # -- metadata -------------------------------------------------------------------------
    @property
    def map_info(self) -> MapInfo:
        if self._map_info is None:
            self._map_info = _read_map_info(self._require_open())
        return self._map_info

    @property
    def grid(self) -> Grid:
        return self.map_info.grid

    @property
    def map_name(self) -> str:
        return self.map_info.name

    def seq(self) -> int:
        """Sequence number of the last committed change (0 = as built)."""
        v = _scalar(self._require_open(), "SELECT max(seq) FROM changelog")
        return int(v) if v is not None else 0

    def counts(self) -> dict[str, int]:
        con = self._require_open()
        out = {}
        for table in ("gsnodes", "coarse_regions", "gsnode_edges", "coarse_edges",
                      "hyperedges", "memberships", "agents", "changelog"):
            out[table] = int(_scalar(con, f"SELECT count(*) FROM {table}"))
        return out

    def info(self) -> dict[str, Any]:
        """A summary for ``hophy info``: grid, CRS, counts, parameters, seq."""
        mi = self.map_info
        return {
            "store": str(self.path),
            "map": mi.name,
            "schema_version": SCHEMA_VERSION,
            "height": mi.grid.height,
            "width": mi.grid.width,
            "cells": mi.grid.n_cells,
            "valid_cells": mi.valid_cells,
            "cell_size_m": mi.grid.cell_size_m,
            "crs": mi.grid.crs,
            "bounds": list(mi.grid.bounds()),
            "params": {"a_fine": mi.params.a_fine, "alpha_f": mi.params.alpha_f,
                       "alpha_c": mi.params.alpha_c, "a_min": mi.params.a_min,
                       "preset": mi.params.preset},
            "build_seconds": mi.build_seconds,
            "built_at": mi.built_at,
            "seq": self.seq(),
            "counts": self.counts(),
            "agents": [a.name for a in self.agents()],
        }

    def agents(self) -> list[AgentSpec]:
        """Agent specs stored with the map, in bit order."""
        rel = self._require_open().sql(
            "SELECT name, vehicle_class, max_grade_pct, target_speed_mps, mass_kg, allowed_classes,"
            " rolling_factor, traction_factor, clearance_m, power_w, description"
            " FROM agents ORDER BY bit")
        cols = rel.columns
        return [AgentSpec.from_row(dict(zip(cols, r))) for r in rel.fetchall()]

    def agent(self, name: str) -> AgentSpec:
        for a in self.agents():
            if a.name == name:
                return a
        known = [a.name for a in self.agents()]
        raise NotFoundError(f"agent {name!r} is not in store {self.path}; known agents: {known}")

    def agent_bit(self, name: str) -> int:
        rows = self._require_open().execute("SELECT bit FROM agents WHERE name = ?", [name]).fetchall()
        if not rows:
            self.agent(name)  # raises with the list of names
        return int(rows[0][0])

    # -- bulk reads ------------------------------------------------------------------------
    def load_terrain(self) -> Terrain:
        """The cell layers as a ``Terrain`` (bit-identical to what was stored), from the layer
        cache beside the store when it matches (:mod:`hophy_store.derived`)."""
        mi = self.map_info
        shape = mi.grid.shape
        cached = self._cached_layers()
        if cached is not None:
            return Terrain(grid=mi.grid, source=mi.source.get("terrain", {}),
                           **{k: np.asarray(cached[k]).reshape(shape) for k in
                              ("valid", "elevation_m", "landcover", "grade_pct", "roughness")})
        tab = self._require_open().sql(
            "SELECT valid, elevation_m, landcover, grade_pct, roughness FROM layers").to_arrow_table()
        return Terrain(
            grid=mi.grid,
            elevation_m=_f32(tab["elevation_m"], shape),
            landcover=tab["landcover"].to_numpy().astype(np.uint8, copy=False).reshape(shape),
            grade_pct=_f32(tab["grade_pct"], shape),
            roughness=_f32(tab["roughness"], shape),
            valid=tab["valid"].to_numpy(zero_copy_only=False).astype(bool).reshape(shape),
            source=mi.source.get("terrain", {}),
        )

    def _cached_layers(self) -> dict[str, np.ndarray] | None:
        mi = self.map_info
        return load_layer_cache(self.path, mi.built_at, mi.grid, layers_seq(self._require_open()))

    def current_layer_cache(self) -> dict[str, object] | None:
        """The stamp of the layer cache beside the store when it holds the store's cell layers
        as they are now (same build, grid and last relabel), else None."""
        mi = self.map_info
        want = cache_stamp(mi.built_at, mi.grid, layers_seq(self._require_open()))
        return want if layer_cache_stamp(self.path) == want else None

    def ensure_layer_cache(self) -> bool:
        """Write the layer cache unless a current one is beside the store; True if written."""
        if self._cached_layers() is not None:
            return False
        self.write_layer_cache()
        return True

    def write_layer_cache(self) -> Path:
        """Write the layer cache beside the store from the ``layers`` table as it is now (what
        ``hophy prepare`` does when the cache is missing or stale).  Returns its metadata
        path."""
        con = self._require_open()
        mi = self.map_info
        with self.read():
            seq = layers_seq(con)
            tab = con.sql("SELECT valid, elevation_m, landcover, grade_pct, roughness, label, "
                          "gsnode_id FROM layers ORDER BY cell_id").to_arrow_table()
        cols = {c: tab[c].to_numpy(zero_copy_only=False) for c in LAYER_COLUMNS}
        return save_layer_cache(self.path, cols, mi.built_at, mi.grid, seq)

    def load_hierarchy(self, *, geometry: bool = False) -> Hierarchy:
        """The hierarchy arrays (as built; context state is in :meth:`node_state`)."""
        con = self._require_open()
        mi = self.map_info
        shape = mi.grid.shape
        cached = self._cached_layers()
        if cached is not None:
            label, node_of_cell = np.asarray(cached["label"]), np.asarray(cached["gsnode_id"])
        else:
            cells = con.sql("SELECT cell_id, label, gsnode_id FROM layers").to_arrow_table()
            cell_id = cells["cell_id"].to_numpy()
            if cell_id.shape[0] != mi.grid.n_cells or (
                cell_id.shape[0] and (cell_id[0] != 0 or cell_id[-1] != cell_id.shape[0] - 1)
            ):
                raise StoreError(f"layers table of {self.path} is not a full row-major raster")
            label = cells["label"].to_numpy().astype(np.uint8)
            node_of_cell = cells["gsnode_id"].to_numpy().astype(np.int32)
        geom_col = ", geometry" if geometry else ""
        n = con.sql(
            "SELECT coarse_id, label, landcover, grade_bin, area_cells, mean_elev_m, centroid_x,"
            " centroid_y, bbox_row0, bbox_col0, bbox_row1, bbox_col1" + geom_col +
            " FROM gsnodes ORDER BY node_id").to_arrow_table()
        e = con.sql("SELECT src, dst, boundary_cells FROM gsnode_edges ORDER BY src, dst"
                    ).to_arrow_table()
        c = con.sql("SELECT label, area_cells, n_gsnodes, centroid_x, centroid_y"
                    " FROM coarse_regions ORDER BY coarse_id").to_arrow_table()
        ce = con.sql("SELECT src, dst, boundary_cells FROM coarse_edges ORDER BY src, dst"
                     ).to_arrow_table()
        grid = mi.grid
        return Hierarchy(
            params=mi.params,
            label=label.reshape(shape),
            node_of_cell=node_of_cell.reshape(shape),
            node_coarse=n["coarse_id"].to_numpy().astype(np.int32),
            node_label=n["label"].to_numpy().astype(np.uint8),
            node_landcover=n["landcover"].to_numpy().astype(np.uint8),
            node_grade_bin=n["grade_bin"].to_numpy().astype(np.uint8),
            node_area=n["area_cells"].to_numpy().astype(np.int32),
            node_mean_elev=n["mean_elev_m"].to_numpy().astype(np.float32),
            node_centroid_rc=_map_to_rc(grid, n["centroid_x"].to_numpy(), n["centroid_y"].to_numpy()),
            node_bbox=np.stack([n[k].to_numpy() for k in
                                ("bbox_row0", "bbox_col0", "bbox_row1", "bbox_col1")],
                               axis=1).astype(np.int32).reshape(-1, 4),
            node_geometry=n["geometry"].to_pylist() if geometry else [],
            edge_src=e["src"].to_numpy().astype(np.int32),
            edge_dst=e["dst"].to_numpy().astype(np.int32),
            edge_boundary=e["boundary_cells"].to_numpy().astype(np.int32),
            coarse_label=c["label"].to_numpy().astype(np.uint8),
            coarse_area=c["area_cells"].to_numpy().astype(np.int32),
            coarse_n_nodes=c["n_gsnodes"].to_numpy().astype(np.int32),
            coarse_centroid_rc=_map_to_rc(grid, c["centroid_x"].to_numpy(), c["centroid_y"].to_numpy()),
            coarse_edge_src=ce["src"].to_numpy().astype(np.int32),
            coarse_edge_dst=ce["dst"].to_numpy().astype(np.int32),
            coarse_edge_boundary=ce["boundary_cells"].to_numpy().astype(np.int32),
            build_seconds=mi.build_seconds,
        )

    def node_state(self) -> pa.Table:
        """Current context state per GSNode (ordered by node_id)."""
        return self._require_open().sql(
            "SELECT node_id, friction_factor, weather, feasible, blocked_cells, agent_mask"
            " FROM gsnodes ORDER BY node_id").to_arrow_table()

    def blocked_cell_ids(self) -> np.ndarray:
        """Sorted int64 ids of the blocked cells."""
        tab = self._require_open().sql("SELECT cell_lo, cell_hi FROM blocked_runs"
                                       ).to_arrow_table()
        ids, _ = expand_runs(tab["cell_lo"].to_numpy(), tab["cell_hi"].to_numpy())
        return np.sort(ids)

    # -- SQL ---------------------------------------------------------------------------------
    def sql(self, query: str, params: Sequence[Any] | None = None, *, max_rows: int = 100_000,
            timeout_s: float = 30.0, max_bytes: int | None = None) -> pa.Table:
        """Run one read-only SELECT and return its rows as an Arrow table.

        Anything but a single SELECT (writes, DDL, PRAGMA, several statements) raises
        ``ReadOnlyError``; more than ``max_rows`` rows, more than ``max_bytes`` bytes of
        results (None: no byte limit) or ``timeout_s`` raise ``InputError``.
        """
        with self._lock:
            return run_read_only(self._require_open(), query, params, max_rows=max_rows,
                                 timeout_s=timeout_s, max_bytes=max_bytes)

    def transaction(self) -> "_Transaction":
        """``with store.transaction() as con:`` — commit on success, roll back on error."""
        if not self.writable:
            raise ReadOnlyError(f"store {self.path} is open read-only; open it with write=True")
        return _Transaction(self)

    # -- the write and read contract ---------------------------------------------------------
    def write(self) -> "_Transaction":
        """``with store.write() as con:`` — the transaction an update writes in.

        On entry: takes the store lock (held until the block ends, so no other thread uses
        the connection meanwhile), begins a transaction and runs DuckDB on one thread (an
        update's statements touch thousands of rows, where a thread pool costs more than it
        saves; the setting stays for back-to-back updates and the store's next other use —
        :meth:`read`, :meth:`sql`, any read method — restores it).  Yields the connection.
        On exit: commits when the block ends normally, rolls back on any exception (which
        propagates), then releases the lock.

        Raises ``ReadOnlyError`` on a store opened read-only and ``StoreError`` on a closed
        one.  The store file has one writer of its context state, the
        :class:`~hophy_store.updates.Updater`.
        """
        if not self.writable:
            raise ReadOnlyError(f"store {self.path} is open read-only; open it with write=True")
        return _Transaction(self, single_threaded=True)

    def read(self) -> "_Reading":
        """``with store.read() as con:`` — the open connection for reads, with the store lock
        held for the block (several reads no other thread's write interleaves with) and
        DuckDB back on all its threads.  Raises ``StoreError`` on a closed store."""
        return _Reading(self)


class _Transaction:
    def __init__(self, store: Store, *, single_threaded: bool = False) -> None:
        self.store = store
        self.single_threaded = single_threaded

    def __enter__(self) -> duckdb.DuckDBPyConnection:
        self.store._lock.acquire()
        try:
            con = self.store._raw_con()
            con.execute("BEGIN TRANSACTION")
        except BaseException:
            self.store._lock.release()
            raise
        if self.single_threaded:
            try:
                self.store._single_threaded()
            except BaseException:
                self.__exit__(*sys.exc_info())
                raise
        return con

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        con = self.store._raw_con()
        try:
            if exc_type is None:
                con.execute("COMMIT")
            else:
                con.execute("ROLLBACK")
        finally:
            self.store._lock.release()


class _Reading:
    def __init__(self, store: Store) -> None:
        self.store = store

    def __enter__(self) -> duckdb.DuckDBPyConnection:
        self.store._lock.acquire()
        try:
            return self.store._require_open()
        except BaseException:
            self.store._lock.release()
            raise

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        self.store._lock.release()


def run_read_only(con: duckdb.DuckDBPyConnection, query: str, params: Sequence[Any] | None = None,
                  *, max_rows: int = 100_000, timeout_s: float = 30.0,
                  max_bytes: int | None = None) -> pa.Table:
    """Run a single SELECT statement with a row and time limit (see :meth:`Store.sql`)."""
    if not isinstance(query, str) or not query.strip():
        raise InputError("empty SQL: pass one SELECT statement, e.g. \"SELECT count(*) FROM gsnodes\"")
    try:
        statements = con.extract_statements(query)
    except duckdb.Error as exc:
        raise InputError(f"SQL does not parse: {exc}") from None
    if len(statements) != 1:
        raise ReadOnlyError(f"one statement at a time, got {len(statements)}; "
                            "split them into separate calls")
    if statements[0].type not in _READ_ONLY_TYPES:
        kind = statements[0].type.name
        raise ReadOnlyError(f"only SELECT statements are allowed here, got {kind}; "
                            "change state through update operators (hophy update …)")
    timer = threading.Timer(timeout_s, con.interrupt)
    timer.start()
    try:
        rel = con.sql(query, params=list(params) if params else None)
        if rel is None:
            raise ReadOnlyError("statement returned no rows; only SELECT is allowed")
        tab = rel.limit(max_rows + 1).to_arrow_table()
    except duckdb.InterruptException:
        raise InputError(f"query exceeded the time limit of {timeout_s:g} s") from None
    except duckdb.PermissionException as exc:
        raise ReadOnlyError(f"refused: {exc}") from None
    except duckdb.Error as exc:
        raise InputError(f"SQL error: {exc}") from None
    finally:
        timer.cancel()
    if tab.num_rows > max_rows:
        raise InputError(f"query returned more than {max_rows} rows; add a LIMIT or aggregate")
    if max_bytes is not None and tab.nbytes > max_bytes:
        raise InputError(f"query returned {tab.nbytes} bytes, over the limit of {max_bytes}; "
                         "select fewer or smaller columns")
    return tab


# -- create -------------------------------------------------------------------------------------

def create_store(path: str | os.PathLike, terrain: Terrain, hierarchy: Hierarchy,
                 agents: Sequence[AgentSpec], *, map_name: str, overwrite: bool = False,
                 source: dict[str, Any] | None = None) -> Path:
    """Write a new store file atomically and return its path.

    Raises ``StoreError`` when the path exists (unless ``overwrite``) or the folder is not
    writable; on any error nothing is left at ``path``.
    """
    path = Path(path)
    _check_target(path, overwrite)
    names = [a.name for a in agents]
    if len(set(names)) != len(names):
        raise InputError(f"agent names must be unique, got {names}")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    _remove_db(tmp)
    try:
        con = duckdb.connect(str(tmp))
        try:
            _write_all(con, terrain, hierarchy, agents, map_name, source or {})
            con.execute("CHECKPOINT")
        finally:
            con.close()
        os.replace(tmp, path)
        _write_layer_cache(path, terrain, hierarchy)
    except duckdb.Error as exc:
        _remove_db(tmp)
        raise StoreError(f"could not write store {path}: {exc}; check free disk space and "
                         "folder permissions") from exc
    except OSError as exc:
        _remove_db(tmp)
        raise StoreError(f"could not write store {path}: {exc.strerror or exc}; "
                         "check free disk space and folder permissions") from exc
    except BaseException:
        _remove_db(tmp)
        raise
    return path


def _write_layer_cache(path: Path, terrain: Terrain, h: Hierarchy) -> None:
    """The layer cache of a new store, from the arrays just written (invalid cells' floats
    are NULL in the table, so NaN here, as a read of the table gives them)."""
    valid = terrain.valid.ravel()
    cols = {"valid": valid, "landcover": terrain.landcover, "label": h.label,
            "gsnode_id": h.node_of_cell}
    for name in ("elevation_m", "grade_pct", "roughness"):
        cols[name] = np.where(valid, getattr(terrain, name).ravel(), np.float32(np.nan))
    con = duckdb.connect(str(path), read_only=True)
    try:
        mi = _read_map_info(con)
        seq = layers_seq(con)
    finally:
        con.close()
    try:
        save_layer_cache(path, cols, mi.built_at, mi.grid, seq)
    except OSError as exc:  # the store is complete without it: its planners read the table
        logger.warning("could not write the layer cache beside %s (%s); planners will read "
                       "the cell layers from the store (slower start); `hophy prepare` "
                       "retries", path, exc)


def _check_target(path: Path, overwrite: bool) -> None:
    if path.exists():
        if not overwrite:
            raise StoreError(f"store {path} already exists; pass overwrite=True (--overwrite) "
                             "to replace it or choose another path")
        if path.is_dir():
            raise StoreError(f"store path {path} is a directory; give a file name like map.duckdb")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise StoreError(f"folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK):
        raise StoreError(f"folder {parent} is not writable; choose a store path in a writable folder")


def _remove_db(p: Path) -> None:
    for q in (p, p.with_name(p.name + ".wal")):
        try:
            q.unlink()
        except FileNotFoundError:
            pass


def _write_all(con: duckdb.DuckDBPyConnection, terrain: Terrain, h: Hierarchy,
               agents: Sequence[AgentSpec], map_name: str, source: dict[str, Any]) -> None:
    grid = terrain.grid
    now = datetime.now(timezone.utc).replace(tzinfo=None)
    ddl = schema_sql()
    con.execute("BEGIN TRANSACTION")
    con.execute(ddl[0][1])
    con.execute("INSERT INTO schema_version VALUES (?, ?, ?)",
                [SCHEMA_VERSION, f"hophy {LIBRARY_VERSION}", now])
    a, b, c, d, e, f = grid.transform
    xmin, ymin, xmax, ymax = grid.bounds()
    p = h.params
    src = {"terrain": terrain.source, **source}
    con.execute(
        "INSERT INTO maps VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?,"
        " ?, ?, ?)",
        [map_name, grid.crs, grid.height, grid.width, grid.cell_size_m, a, b, c, d, e, f,
         xmin, ymin, xmax, ymax, int(terrain.valid.sum()), p.a_fine, p.alpha_f, p.alpha_c,
         p.a_min, p.preset, float(h.build_seconds), now, json.dumps(src, sort_keys=True)])
    _insert_arrow(con, "landcover_classes", pa.table({
        "landcover": pa.array(np.arange(len(HOPHY_CLASSES) + 1, dtype=np.uint8)),
        "name": ["invalid", *HOPHY_CLASSES]}))
    _insert_arrow(con, "layers", _layers_table(terrain, h))
    _insert_arrow(con, "coarse_regions", _coarse_table(grid, h))
    _insert_arrow(con, "gsnodes", _nodes_table(grid, h, agents))
    _insert_arrow(con, "gsnode_edges", pa.table({
        "src": h.edge_src, "dst": h.edge_dst, "boundary_cells": h.edge_boundary,
        "feasible": np.ones(h.n_edges, dtype=bool)}))
    _insert_arrow(con, "coarse_edges", pa.table({
        "src": h.coarse_edge_src, "dst": h.coarse_edge_dst,
        "boundary_cells": h.coarse_edge_boundary}))
    hs = build_hyperedges(h, agents)
    _insert_arrow(con, "hyperedges", pa.table({
        "hyperedge_id": hs.ids, "type": hs.types, "key": hs.keys, "params": hs.params,
        "created_seq": np.zeros(len(hs.ids), dtype=np.int64)}))
    _insert_arrow(con, "memberships", pa.table({
        "hyperedge_id": hs.member_hyperedge, "node_id": hs.member_node}))
    _insert_arrow(con, "agents", _agents_table(agents))
    con.execute(
        "INSERT INTO changelog VALUES (0, ?, 'build', 'build', ?, ?, ?, ?, ?)",
        [now, json.dumps({"map": map_name}), h.n_nodes, h.n_edges, int(terrain.valid.sum()),
         1000.0 * float(h.build_seconds)])
    for _, text in ddl[1:]:
        con.execute(text)
    con.execute("COMMIT")


def _insert_arrow(con: duckdb.DuckDBPyConnection, table: str, data: pa.Table) -> None:
    con.register("_hophy_in", data)
    try:
        cols = ", ".join(f'"{c}"' for c in data.column_names)
        con.execute(f"INSERT INTO {table} ({cols}) SELECT {cols} FROM _hophy_in")
    finally:
        con.unregister("_hophy_in")


def _nullable_f32(arr: np.ndarray, valid: np.ndarray) -> pa.Array:
    return pa.array(np.ascontiguousarray(arr, dtype=np.float32).ravel(), mask=~valid.ravel())


def _layers_table(t: Terrain, h: Hierarchy) -> pa.Table:
    H, W = t.grid.shape
    n = H * W
    valid = t.valid.ravel()
    return pa.table({
        "cell_id": np.arange(n, dtype=np.int64),
        "cell_row": np.repeat(np.arange(H, dtype=np.int32), W),
        "cell_col": np.tile(np.arange(W, dtype=np.int32), H),
        "valid": valid,
        "elevation_m": _nullable_f32(t.elevation_m, valid),
        "landcover": t.landcover.ravel(),
        "grade_pct": _nullable_f32(t.grade_pct, valid),
        "roughness": _nullable_f32(t.roughness, valid),
        "label": h.label.ravel(),
        "gsnode_id": h.node_of_cell.ravel().astype(np.int32),
    })


def _rc_to_map(grid: Grid, rc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # centroids are in cell units with cell centres at +0.5; the grid helper adds 0.5 itself
    return grid.cell_to_map(rc[:, 0] - 0.5, rc[:, 1] - 0.5)


def _map_to_rc(grid: Grid, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    row, col = grid.map_to_rc(x, y)
    return np.stack([row, col], axis=1).reshape(-1, 2)


def _nodes_table(grid: Grid, h: Hierarchy, agents: Sequence[AgentSpec]) -> pa.Table:
    cx, cy = _rc_to_map(grid, h.node_centroid_rc)
    geom = h.node_geometry if len(h.node_geometry) == h.n_nodes else [None] * h.n_nodes
    return pa.table({
        "node_id": np.arange(h.n_nodes, dtype=np.int32),
        "coarse_id": h.node_coarse,
        "label": h.node_label,
        "landcover": h.node_landcover,
        "grade_bin": h.node_grade_bin,
        "area_cells": h.node_area,
        "mean_elev_m": h.node_mean_elev.astype(np.float32),
        "centroid_x": cx,
        "centroid_y": cy,
        "bbox_row0": h.node_bbox[:, 0],
        "bbox_col0": h.node_bbox[:, 1],
        "bbox_row1": h.node_bbox[:, 2],
        "bbox_col1": h.node_bbox[:, 3],
        "geometry": pa.array(geom, type=pa.binary()),
        "agent_mask": agent_mask(h, agents),
    })


def _coarse_table(grid: Grid, h: Hierarchy) -> pa.Table:
    cx, cy = _rc_to_map(grid, h.coarse_centroid_rc)
    return pa.table({
        "coarse_id": np.arange(h.n_coarse, dtype=np.int32),
        "label": h.coarse_label,
        "area_cells": h.coarse_area,
        "n_gsnodes": h.coarse_n_nodes,
        "centroid_x": cx,
        "centroid_y": cy,
    })


def _agents_table(agents: Sequence[AgentSpec]) -> pa.Table:
    rows = [a.to_row() for a in agents]
    cols: dict[str, Any] = {k: [r[k] for r in rows] for k in rows[0]} if rows else {
        k: [] for k in ("name", "vehicle_class", "max_grade_pct", "target_speed_mps", "mass_kg",
                        "allowed_classes", "rolling_factor", "traction_factor", "clearance_m",
                        "power_w", "description")}
    cols["bit"] = list(range(len(rows)))
    cols["allowed_classes"] = pa.array(cols["allowed_classes"], type=pa.list_(pa.string()))
    return pa.table(cols)


# -- open ---------------------------------------------------------------------------------------

def open_store(path: str | os.PathLike, *, write: bool = False) -> Store:
    """Open an existing store (read-only unless ``write``), checking that it is a HOPHY store
    of this schema version."""
    path = Path(path)
    if not path.exists():
        raise StoreError(f"store {path} does not exist; build one with `hophy build --map gardiner "
                         f"--store {path}`")
    if path.is_dir():
        raise StoreError(f"store path {path} is a directory, not a DuckDB file")
    config = {} if write else {"enable_external_access": False}
    try:
        con = duckdb.connect(str(path), read_only=not write, config=config)
    except duckdb.IOException as exc:
        msg = str(exc)
        if "lock" in msg.lower():
            raise StoreError(
                f"store {path} is open for writing in another process (a running `hophy serve`?): "
                "use `--connect ENDPOINT` to work through that service, or stop it first") from None
        raise StoreError(f"{path} is not a readable DuckDB store: {msg}") from None
    except duckdb.Error as exc:
        raise StoreError(f"{path} is not a readable DuckDB store: {exc}") from None
    try:
        _check_schema(con, path, upgrade=write)
        _check_complete(con, path)
        store = Store(path, con, writable=write)
        store.map_info  # read now: a damaged file fails here, not in the middle of a command
    except duckdb.Error as exc:
        con.close()
        raise StoreError(f"{path} is not a readable DuckDB store (damaged or truncated?): "
                         f"{exc}; rebuild it or restore a copy") from None
    except BaseException:
        con.close()
        raise
    return store


_DB_HEADER_BYTES = 3 * 4096  # DuckDB's main header and its two database headers


def _check_complete(con: duckdb.DuckDBPyConnection, path: Path) -> None:
    """Refuse a file shorter than the blocks it uses (a truncated copy or download), which
    DuckDB itself opens and only fails on when a missing block is read.  Only used blocks
    count: a checkpoint trims free blocks off the end of the file while the header still
    counts them.  Skipped while a WAL is pending: replaying it may allocate blocks not yet on
    disk."""
    if path.with_name(path.name + ".wal").exists():
        return
    rows = con.execute("SELECT block_size, used_blocks FROM pragma_database_size()").fetchall()
    if not rows:
        return
    block_size, used_blocks = (int(v) for v in rows[0])
    need = _DB_HEADER_BYTES + block_size * used_blocks
    have = path.stat().st_size
    if have < need:
        raise StoreError(f"{path} is truncated: {have} bytes where it uses {used_blocks} "
                         f"blocks of {block_size} bytes ({need} bytes); "
                         "rebuild it or restore a complete copy")


def stored_schema_version(path: str | os.PathLike) -> int:
    """The schema version a store file records (read-only; no other check)."""
    path = Path(path)
    if not path.is_file():
        raise StoreError(f"store {path} does not exist; build one with `hophy build`")
    try:
        con = duckdb.connect(str(path), read_only=True)
    except duckdb.Error as exc:
        raise StoreError(f"{path} is not a readable DuckDB store: {exc}") from None
    try:
        v = _scalar(con, "SELECT max(version) FROM schema_version")
    except duckdb.CatalogException:
        raise StoreError(f"{path} is a DuckDB file but not a HOPHY store") from None
    finally:
        con.close()
    if v is None:
        raise StoreError(f"{path} has an empty schema_version table; rebuild the store")
    return int(v)


def _check_schema(con: duckdb.DuckDBPyConnection, path: Path, *, upgrade: bool) -> None:
    try:
        version = _scalar(con, "SELECT max(version) FROM schema_version")
    except duckdb.CatalogException:
        raise StoreError(f"{path} is a DuckDB file but not a HOPHY store (no schema_version "
                         "table); build one with `hophy build`") from None
    if version is None:
        raise StoreError(f"{path} has an empty schema_version table; rebuild the store")
    if int(version) > SCHEMA_VERSION:
        raise SchemaVersionError(
            f"{path} uses store schema version {version}, newer than this library's "
            f"{SCHEMA_VERSION}; upgrade hophy to read it")
    version = int(version)
    if version < SCHEMA_VERSION and not upgrade:
        raise SchemaVersionError(
            f"{path} uses store schema version {version}; open it for writing once to upgrade "
            f"it in place to version {SCHEMA_VERSION} (`hophy migrate {path}`)")
    if version == 1:
        _upgrade_v1(con)
        version = 2
    if version == 2:
        _upgrade_v2(con)
        version = 3
    if version == 3:
        _upgrade_v3(con)


def _statements(text: str) -> list[str]:
    """The statements of a DDL file, comments removed, each stripped."""
    lines = [ln.split("--", 1)[0] for ln in text.splitlines()]
    return [st.strip() for st in "\n".join(lines).split(";") if st.strip()]


def _upgrade_v1(con: duckdb.DuckDBPyConnection) -> None:
    """Schema 1 → 2: per-cell ``blocked_cells`` and ``change_cells`` tables become run tables
    with views of the same names and columns; nothing is lost."""
    _upgrade(con, 2, ("blocked_runs", "change_cell_runs"), ("blocked_cells", "change_cells"),
             _cells_to_runs)


def _cells_to_runs(con: duckdb.DuckDBPyConnection) -> None:
    b = con.sql("SELECT cell_id, seq FROM blocked_cells ORDER BY seq, cell_id").to_arrow_table()
    lo, hi, seq = cell_runs(b["cell_id"].to_numpy(), b["seq"].to_numpy())
    _insert_arrow(con, "blocked_runs", pa.table({"cell_lo": lo, "cell_hi": hi, "seq": seq}))
    c = con.sql("SELECT seq, cell_id, attribute, old_value, new_value FROM change_cells "
                "ORDER BY seq, attribute, cell_id").to_arrow_table()
    attr = c["attribute"].combine_chunks().dictionary_encode()
    lo, hi, seq, code, old, new = cell_runs(
        c["cell_id"].to_numpy(), c["seq"].to_numpy(),
        attr.indices.to_numpy(zero_copy_only=False),
        c["old_value"].to_numpy(zero_copy_only=False).astype(np.float64),
        c["new_value"].to_numpy(zero_copy_only=False).astype(np.float64))
    names = np.array(attr.dictionary.to_pylist() or [""], dtype=object)
    _insert_arrow(con, "change_cell_runs", pa.table({
        "seq": seq, "cell_lo": lo, "cell_hi": hi,
        "attribute": pa.array(names[code], type=pa.string()),
        "old_value": old, "new_value": new}))


def _upgrade_v2(con: duckdb.DuckDBPyConnection) -> None:
    """Schema 2 → 3: the per-row ``change_nodes`` and ``change_edges`` tables become group
    tables (one row per seq, attribute, old and new value, the ids as lists) with views of the
    same names and columns; nothing is lost."""
    _upgrade(con, 3, ("change_node_groups", "change_edge_groups"),
             ("change_nodes", "change_edges"), _group_changes)


def _group_changes(con: duckdb.DuckDBPyConnection) -> None:
    con.execute("INSERT INTO change_node_groups SELECT seq, attribute, old_value, new_value, "
                "list(node_id ORDER BY node_id) FROM change_nodes GROUP BY ALL")
    con.execute("INSERT INTO change_edge_groups SELECT seq, attribute, old_value, new_value, "
                "list(src ORDER BY src, dst), list(dst ORDER BY src, dst) FROM change_edges "
                "GROUP BY ALL")


def _upgrade_v3(con: duckdb.DuckDBPyConnection) -> None:
    """Schema 3 → 4: an agent's hyperedge is the nodes of the classes it may enter, grade
    aside (the grade limit applies per move, in the cost model), because its bit now decides
    which cells the agent may enter.  Nodes schema 3 left out for their grade bin join their
    agents' bits and hyperedges, except where a committed update changed that agent's
    feasibility on the node (the user's choice stands)."""
    from .terrain import CLASS_CODE

    con.execute("BEGIN TRANSACTION")
    try:
        for name, bit, classes in con.execute(
                "SELECT name, bit, allowed_classes FROM agents ORDER BY bit").fetchall():
            codes = [CLASS_CODE[c] for c in classes if c in CLASS_CODE]
            if not codes:
                continue
            flag = 1 << int(bit)
            joins = ("SELECT node_id FROM gsnodes WHERE (agent_mask & ?::UBIGINT) = 0 "
                     f"AND landcover IN ({', '.join(str(int(c)) for c in codes)}) "
                     "AND node_id NOT IN (SELECT unnest(node_ids) FROM change_node_groups "
                     "WHERE attribute = ?)")
            params = [flag, "agent:" + name]
            he = con.execute("SELECT hyperedge_id FROM hyperedges WHERE type = 'agent' AND key = ?",
                             ["agent=" + name]).fetchall()
            if he:
                con.execute(f"INSERT INTO memberships SELECT ?, node_id FROM ({joins})",
                            [int(he[0][0]), *params])
            con.execute(f"UPDATE gsnodes SET agent_mask = agent_mask | ?::UBIGINT "
                        f"WHERE node_id IN ({joins})", [flag, *params])
        _record_upgrade(con, 4)
        con.execute("COMMIT")
    except BaseException:
        con.execute("ROLLBACK")
        raise


def _upgrade(con: duckdb.DuckDBPyConnection, version: int, new_tables: tuple[str, ...],
             replaced: tuple[str, ...], move: Callable[[duckdb.DuckDBPyConnection], None]) -> None:
    """One schema step in one transaction: create ``new_tables`` (from the schema files),
    ``move`` the rows over, drop the ``replaced`` tables and create the views of the same
    names, record ``version``."""
    ddl = {name: _statements(text) for name, text in schema_sql()}
    creates = [st for st in ddl["001_core.sql"]
               if st.startswith(tuple(f"CREATE TABLE {t} " for t in new_tables))]
    views = [st for st in ddl["002_indexes.sql"]
             if st.startswith(tuple(f"CREATE VIEW {v} " for v in replaced))]
    assert len(creates) == len(new_tables) and len(views) == len(replaced), \
        f"schema files lack the schema-{version} objects"
    con.execute("BEGIN TRANSACTION")
    try:
        for st in creates:
            con.execute(st)
        move(con)
        for t in replaced:
            con.execute(f"DROP TABLE {t}")
        for st in views:
            con.execute(st)
        _record_upgrade(con, version)
        con.execute("COMMIT")
    except BaseException:
        con.execute("ROLLBACK")
        raise


def _record_upgrade(con: duckdb.DuckDBPyConnection, version: int) -> None:
    con.execute("INSERT INTO schema_version VALUES (?, ?, ?)",
                [version, f"hophy {LIBRARY_VERSION} (upgraded from {version - 1})",
                 datetime.now(timezone.utc).replace(tzinfo=None)])


def _read_map_info(con: duckdb.DuckDBPyConnection) -> MapInfo:
    rel = con.sql("SELECT * FROM maps")
    cols = rel.columns
    rows = rel.fetchall()
    if len(rows) != 1:
        raise StoreError(f"a store holds exactly one map; found {len(rows)} rows in maps")
    r = dict(zip(cols, rows[0]))
    grid = Grid(height=int(r["height"]), width=int(r["width"]),
                transform=(r["t_a"], r["t_b"], r["t_c"], r["t_d"], r["t_e"], r["t_f"]),
                crs=r["crs"], cell_size_m=float(r["cell_size_m"]))
    params = BuildParams(int(r["a_fine"]), int(r["alpha_f"]), int(r["alpha_c"]), int(r["a_min"]),
                         preset=r["preset"])
    return MapInfo(name=r["map_name"], grid=grid, params=params, valid_cells=int(r["valid_cells"]),
                   build_seconds=float(r["build_seconds"]), built_at=str(r["built_at"]),
                   source=json.loads(r["source"]))


def _scalar(con: duckdb.DuckDBPyConnection, query: str, params: Sequence[Any] | None = None) -> Any:
    """First column of the first row (fetching the whole result, which DuckDB 2 requires
    before the connection is used again)."""
    rows = con.execute(query, list(params) if params else []).fetchall()
    return rows[0][0] if rows else None


def _f32(col: pa.ChunkedArray, shape: tuple[int, int]) -> np.ndarray:
    return col.to_numpy().astype(np.float32, copy=False).reshape(shape)
