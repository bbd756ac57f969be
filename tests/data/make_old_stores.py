"""Make the small stores of old schema versions that the migration tests upgrade.

Writes, into ``tests/data/stores/`` (or ``--out DIR``):

- ``schema1.duckdb``, ``schema2.duckdb``, ``schema3.duckdb``: one small store with a short
  update history, laid out the way store schemas 1, 2 and 3 laid it out;
- ``expected.json``: what each of them must hold once ``hophy migrate`` has upgraded it.

How the files are made
----------------------
1. The shipped ``gardiner`` map, cut to the lon/lat box ``BBOX`` with the map's own ingest
   settings: 80 x 80 cells of 10 m (rows 160..239, columns 280..359 of the full map: steep
   slopes, water and six land-cover classes).  Built with ``hophy_store.pipeline.build``, the
   build preset for its size and the shipped agents (``jackal``, ``warthog``); no landmark
   tables.
2. A short history through ``Updater``: a blockage, a relabel to barren, a clear of part of
   the blockage, a light rain over the map, and closing the largest steep GSNode (grade bin 3)
   for ``jackal``.
3. The content an upgraded store must show, read from the store as the current library left
   it: the changelog (``changes_since``), the blocked cells, the rows of the views
   ``blocked_cells``, ``change_nodes``, ``change_edges`` and ``change_cells``, every GSNode's
   agent mask and context state, the members of each ``agent=<name>`` hyperedge and the row
   count of every table and view but ``schema_version``.  That goes into ``expected.json``.
4. Copies rewritten into the old layouts, each a step further back:

   - schema 3: an agent's bit in ``gsnodes.agent_mask`` and its ``agent=<name>`` hyperedge
     left out the GSNodes whose grade bin starts at or above the agent's grade limit (bin 3,
     over 35 %, for ``jackal`` at 35 %; none for ``warthog`` at 50 %);
   - schema 2: as schema 3, and ``change_nodes`` / ``change_edges`` are tables with one row
     per node / directed edge (no ``change_node_groups`` / ``change_edge_groups``);
   - schema 1: as schema 2, and ``blocked_cells`` / ``change_cells`` are tables with one row
     per cell (no ``blocked_runs`` / ``change_cell_runs``).

   The per-row tables are created with the DDL those schemas had (``schema/001_core.sql``
   before commits 7c42d0e and 2689b68) and ``schema_version`` holds the one row an older
   hophy wrote at build time.
5. Each file is copied into a fresh DuckDB file with 16 kB blocks (about 0.6 MB instead of
   about 6 MB with the default 256 kB blocks) and checkpointed.  Then every file is upgraded
   in a temporary folder and checked against ``expected.json``; the script fails if any
   differs.

When to regenerate
------------------
Rarely.  The files stand for stores an older hophy wrote, so a new schema version does not
call for new files: the tests must keep upgrading these.  Regenerate (run this script and
commit the four files together) only when

- the expectations must change because an upgrade rightly changes what the tables and views
  above show, or the files turn out to be wrong for their schema;
- the DuckDB release in use can no longer read them.

The script builds with the library it runs with.  When a schema 5 exists, first add a step
here that turns a schema-4 store back into schema 4 (and keep writing a ``schema4.duckdb``),
or the older layouts will carry schema-5 objects.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import duckdb

#: (west, south, east, north) in degrees: 80 x 80 cells of gardiner (see the docstring).
BBOX = (-110.69524, 45.02745, -110.68525, 45.03453)
MAP_NAME = "gardiner-crop"
VERSIONS = (1, 2, 3)
EXPECTED = "expected.json"

#: Lower edge (%) of each grade bin; until schema 4 an agent's feasible set left out the
#: nodes whose bin starts at or above its grade limit.
OLD_GRADE_BIN_LOWER_PCT = (0.0, 10.0, 20.0, 35.0)

# The per-row tables as schema 1 (all four) and schema 2 (the node and edge ones) made them.
_OLD_DDL = {
    "blocked_cells": """CREATE TABLE blocked_cells (
        cell_id     BIGINT NOT NULL,
        node_id     INTEGER NOT NULL,
        seq         BIGINT NOT NULL)""",
    "change_cells": """CREATE TABLE change_cells (
        seq         BIGINT NOT NULL,
        cell_id     BIGINT NOT NULL,
        attribute   VARCHAR NOT NULL,
        old_value   DOUBLE,
        new_value   DOUBLE)""",
    "change_nodes": """CREATE TABLE change_nodes (
        seq         BIGINT NOT NULL,
        node_id     INTEGER NOT NULL,
        attribute   VARCHAR NOT NULL,
        old_value   DOUBLE,
        new_value   DOUBLE)""",
    "change_edges": """CREATE TABLE change_edges (
        seq         BIGINT NOT NULL,
        src         INTEGER NOT NULL,
        dst         INTEGER NOT NULL,
        attribute   VARCHAR NOT NULL,
        old_value   DOUBLE,
        new_value   DOUBLE)""",
}

#: The rows of each view (one query per view; ORDER BY ALL: the order is the content).
VIEW_QUERIES = {
    "blocked_cells": "SELECT cell_id, node_id, seq FROM blocked_cells ORDER BY ALL",
    "change_nodes": "SELECT seq, node_id, attribute, old_value, new_value FROM change_nodes "
                    "ORDER BY ALL",
    "change_edges": "SELECT seq, src, dst, attribute, old_value, new_value FROM change_edges "
                    "ORDER BY ALL",
    "change_cells": "SELECT seq, cell_id, attribute, old_value, new_value FROM change_cells "
                    "ORDER BY ALL",
}
GSNODE_COLUMNS = ("node_id", "agent_mask", "landcover", "label", "friction_factor", "weather",
                  "feasible", "blocked_cells")


def _rows(store: Any, query: str) -> list[list[Any]]:
    return [list(r.values()) for r in store.sql(query).to_pylist()]


def build_with_history(path: Path) -> dict[str, Any]:
    """Build the cropped store at ``path`` and apply the history; returns what was done."""
    from shapely.geometry import box

    from agents.vehicles import load_catalog
    from hophy_store.ingest import load_terrain
    from hophy_store.maps import map_spec
    from hophy_store.pipeline import build
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Rain, Relabel, SetAgentFeasibility, Updater

    spec = map_spec("gardiner")
    terrain = load_terrain(spec.dem_path, spec.landcover_path, legend=spec.legend,
                           default_class=spec.default_class,
                           crs=None if spec.crs == "auto" else spec.crs,
                           cell_size_m=spec.cell_size_m, grid_from=spec.grid_from,
                           bbox_lonlat=BBOX)
    agents = list(load_catalog().values())
    build(path, map_name=MAP_NAME, terrain=terrain, agents=agents)

    with open_store(path, write=True) as s:
        g = s.grid
        a, _, c, _, e, f = g.transform[:6]

        def cells(r0: int, c0: int, r1: int, c1: int):
            """The map-CRS box over rows r0..r1-1 and columns c0..c1-1."""
            return box(c + a * c0, f + e * r1, c + a * c1, f + e * r0)

        up = Updater(s)
        done = []
        for op in (Block(cells(20, 10, 40, 35)),
                   Relabel("barren", area=cells(60, 8, 64, 12)),
                   Clear("block", area=cells(30, 20, 50, 50)),
                   Rain("light")):
            done.append(up.apply(op).summary())
        bit = s.agent_bit("jackal")
        steep = s.sql(f"SELECT node_id FROM gsnodes WHERE grade_bin = 3 "
                      f"AND (agent_mask >> {bit}) & 1 = 1 "
                      "ORDER BY area_cells DESC, node_id LIMIT 1").to_pylist()
        if not steep:
            raise SystemExit("no steep GSNode open for jackal in BBOX; pick another box")
        node = int(steep[0]["node_id"])
        done.append(up.apply(SetAgentFeasibility("jackal", False, nodes=[node])).summary())
    return {"history": [{k: v for k, v in d.items() if k != "elapsed_ms"} for d in done],
            "closed_steep_node": {"agent": "jackal", "node_id": node},
            "grid": [g.height, g.width], "agents": [x.name for x in agents]}


def _changelog(store: Any) -> list[dict[str, Any]]:
    from hophy_store.updates import changes_since

    out = []
    for cs in changes_since(store, 0):
        out.append({"seq": cs.seq, "operator": cs.operator, "kind": cs.kind,
                    "params": cs.params, "applied_at": cs.applied_at,
                    "elapsed_ms": cs.elapsed_ms,
                    "nodes": cs.nodes.to_groups().to_pylist(),
                    "edges": cs.edges.to_groups().to_pylist(),
                    "cells": cs.cells.to_runs().to_pylist()})
    return out


def content(path: Path) -> dict[str, Any]:
    """What the tests compare after an upgrade, read from the store at ``path``."""
    from hophy_store.store import open_store

    with open_store(path) as s:
        names = [r["name"] for r in s.sql("SELECT name FROM agents ORDER BY bit").to_pylist()]
        members = {n: [r[0] for r in _rows(s, (
            "SELECT m.node_id FROM memberships m JOIN hyperedges e USING (hyperedge_id) "
            f"WHERE e.type = 'agent' AND e.key = 'agent={n}' ORDER BY m.node_id"))]
            for n in names}
        tables = [r[0] for r in _rows(s, "SELECT table_name FROM duckdb_tables() UNION ALL "
                                         "SELECT view_name FROM duckdb_views() WHERE NOT internal "
                                         "ORDER BY 1")]
        return {
            "changelog": _changelog(s),
            "blocked_cell_ids": [int(v) for v in s.blocked_cell_ids()],
            "views": {v: _rows(s, q) for v, q in VIEW_QUERIES.items()},
            "gsnodes": {"columns": list(GSNODE_COLUMNS),
                        "rows": _rows(s, f"SELECT {', '.join(GSNODE_COLUMNS)} FROM gsnodes "
                                         "ORDER BY node_id")},
            "agent_members": members,
            # schema_version gains a row per upgrade step: the tests check it on its own
            "table_rows": {t: _rows(s, f"SELECT count(*) FROM {t}")[0][0] for t in tables
                           if t != "schema_version"},
        }


# -- the old layouts ----------------------------------------------------------------------------

def _old_agent_sets(con: duckdb.DuckDBPyConnection) -> None:
    """Schema <= 3: each agent's bit and hyperedge leave out the nodes whose grade bin starts
    at or above its grade limit."""
    lower = ", ".join(repr(v) for v in OLD_GRADE_BIN_LOWER_PCT)
    for name, bit, limit in con.execute(
            "SELECT name, bit, max_grade_pct FROM agents ORDER BY bit").fetchall():
        steep = f"SELECT node_id FROM gsnodes WHERE [{lower}][grade_bin + 1] >= {float(limit)!r}"
        con.execute(f"UPDATE gsnodes SET agent_mask = agent_mask & ~(1::UBIGINT << {int(bit)}) "
                    f"WHERE node_id IN ({steep})")
        con.execute("DELETE FROM memberships WHERE hyperedge_id IN (SELECT hyperedge_id FROM "
                    "hyperedges WHERE type = 'agent' AND key = ?) "
                    f"AND node_id IN ({steep})", [f"agent={name}"])


def _per_row_node_edge_changes(con: duckdb.DuckDBPyConnection) -> None:
    """Schema <= 2: node and edge change rows one per node / edge, in plain tables."""
    con.execute("DROP VIEW change_nodes")
    con.execute("DROP VIEW change_edges")
    con.execute(_OLD_DDL["change_nodes"])
    con.execute(_OLD_DDL["change_edges"])
    con.execute("INSERT INTO change_nodes SELECT seq, unnest(node_ids), attribute, old_value, "
                "new_value FROM change_node_groups")
    con.execute("INSERT INTO change_edges SELECT seq, unnest(src_ids), unnest(dst_ids), "
                "attribute, old_value, new_value FROM change_edge_groups")
    con.execute("DROP TABLE change_node_groups")
    con.execute("DROP TABLE change_edge_groups")


def _per_row_cells(con: duckdb.DuckDBPyConnection) -> None:
    """Schema 1: blocked cells and cell change rows one per cell, in plain tables."""
    con.execute("CREATE TEMP TABLE b AS SELECT cell_id, node_id, seq FROM blocked_cells")
    con.execute("CREATE TEMP TABLE c AS SELECT seq, cell_id, attribute, old_value, new_value "
                "FROM change_cells")
    con.execute("DROP VIEW blocked_cells")
    con.execute("DROP VIEW change_cells")
    con.execute(_OLD_DDL["blocked_cells"])
    con.execute(_OLD_DDL["change_cells"])
    con.execute("INSERT INTO blocked_cells SELECT * FROM b ORDER BY seq, cell_id")
    con.execute("INSERT INTO change_cells SELECT * FROM c ORDER BY seq, attribute, cell_id")
    con.execute("DROP TABLE b")
    con.execute("DROP TABLE c")
    con.execute("DROP TABLE blocked_runs")
    con.execute("DROP TABLE change_cell_runs")


def as_schema(path: Path, version: int) -> None:
    """Rewrite the (current-schema) store at ``path`` into schema ``version``'s layout."""
    con = duckdb.connect(str(path))
    try:
        con.execute("BEGIN TRANSACTION")
        _old_agent_sets(con)
        if version <= 2:
            _per_row_node_edge_changes(con)
        if version <= 1:
            _per_row_cells(con)
        built_at = con.execute("SELECT built_at FROM maps").fetchall()[0][0]
        con.execute("DELETE FROM schema_version")
        con.execute("INSERT INTO schema_version VALUES (?, 'hophy 0.1.0', ?)",
                    [version, built_at])
        con.execute("COMMIT")
        con.execute("CHECKPOINT")
    finally:
        con.close()


def compact(src: Path, dst: Path) -> None:
    """Copy the database at ``src`` into a new file ``dst`` with 16 kB blocks."""
    dst.unlink(missing_ok=True)
    con = duckdb.connect()
    try:
        con.execute(f"ATTACH '{src}' AS src (READ_ONLY)")
        con.execute(f"ATTACH '{dst}' AS dst (BLOCK_SIZE 16384)")
        con.execute("COPY FROM DATABASE src TO dst")
        con.execute("CHECKPOINT dst")
    finally:
        con.close()


def check(path: Path, version: int, want: dict[str, Any], work: Path) -> None:
    """Upgrade a copy of ``path`` (schema ``version``) and compare it with ``want``."""
    from hophy_store.errors import SchemaVersionError
    from hophy_store.store import SCHEMA_VERSION, open_store, stored_schema_version

    copy = work / f"check{version}.duckdb"
    shutil.copy(path, copy)
    if stored_schema_version(copy) != version:
        raise SystemExit(f"{path} records schema {stored_schema_version(copy)}, not {version}")
    try:
        open_store(copy).close()
    except SchemaVersionError:
        pass
    else:
        raise SystemExit(f"{path} opened read-only without an upgrade")
    open_store(copy, write=True).close()
    if stored_schema_version(copy) != SCHEMA_VERSION:
        raise SystemExit(f"{path} was not upgraded to schema {SCHEMA_VERSION}")
    got = json.loads(json.dumps(content(copy)))
    bad = [k for k in want if got[k] != want[k]]
    if bad:
        raise SystemExit(f"{path}: after the upgrade {bad} differ from {EXPECTED}")


def _dump(obj: Any, indent: str = "") -> str:
    """JSON with one line per row: objects and lists of lists are spread over lines, lists of
    plain values stay on one."""
    inner = indent + " "
    if isinstance(obj, dict) and obj:
        items = [f"{inner}{json.dumps(k)}: {_dump(v, inner)}" for k, v in sorted(obj.items())]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(obj, list) and any(isinstance(v, (dict, list)) for v in obj):
        return "[\n" + ",\n".join(inner + _dump(v, inner) for v in obj) + "\n" + indent + "]"
    return json.dumps(obj, allow_nan=False, sort_keys=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Write schema1/2/3.duckdb and expected.json, the old-schema stores the "
                    "migration tests upgrade (see the module docstring for how and when).")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "stores",
                        help="output folder (default: %(default)s)")
    args = parser.parse_args(argv)

    from hophy_store.store import LIBRARY_VERSION, SCHEMA_VERSION

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        current = work / "current.duckdb"
        about = build_with_history(current)
        want = content(current)
        expected = {
            "about": {"made_by": "tests/data/make_old_stores.py", "map": "gardiner",
                      "bbox_lonlat": list(BBOX), **about,
                      "recorded_with": {"hophy": LIBRARY_VERSION, "schema": SCHEMA_VERSION,
                                        "duckdb": duckdb.__version__}},
            **want}
        text = _dump(expected)
        for v in VERSIONS:
            old = work / f"schema{v}.full.duckdb"
            shutil.copy(current, old)
            as_schema(old, v)
            compact(old, out / f"schema{v}.duckdb")
        (out / EXPECTED).write_text(text + "\n")
        want = json.loads(text)
        for v in VERSIONS:
            check(out / f"schema{v}.duckdb", v, {k: want[k] for k in want if k != "about"},
                  work)
    for name in [f"schema{v}.duckdb" for v in VERSIONS] + [EXPECTED]:
        print(f"{out / name}  {(out / name).stat().st_size:,} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
