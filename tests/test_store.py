"""The DuckDB store: round trips, hyperedge memberships, schema checks, read-only SQL, atomicity."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import duckdb
import numpy as np
import pytest

from hophy_store.errors import (InputError, ReadOnlyError, SchemaVersionError, StoreError)
from hophy_store.grid import Grid
from hophy_store.snapshot import Snapshot, from_store
from hophy_store.store import SCHEMA_VERSION, create_store, open_store, stored_schema_version
from hophy_store.terrain import HOPHY_CLASSES



def test_layers_round_trip_bit_for_bit(gardiner_store_path, gardiner_terrain, gardiner_hierarchy):
    t, h = gardiner_terrain, gardiner_hierarchy
    with open_store(gardiner_store_path) as s:
        t2 = s.load_terrain()
        h2 = s.load_hierarchy()
    assert t2.grid == t.grid
    for name in ("elevation_m", "grade_pct", "roughness"):
        a, b = getattr(t, name), getattr(t2, name)
        assert a.dtype == b.dtype == np.float32
        ok = t.valid
        assert np.array_equal(a[ok].view(np.uint32), b[ok].view(np.uint32)), name
        assert np.isnan(b[~ok]).all()
    assert np.array_equal(t.landcover, t2.landcover)
    assert np.array_equal(t.valid, t2.valid)
    assert np.array_equal(h.label, h2.label)
    assert np.array_equal(h.node_of_cell, h2.node_of_cell)
    for name in ("node_coarse", "node_label", "node_landcover", "node_grade_bin", "node_area",
                 "node_bbox", "edge_src", "edge_dst", "edge_boundary", "coarse_edge_src",
                 "coarse_edge_dst", "coarse_edge_boundary", "coarse_area", "coarse_n_nodes"):
        assert np.array_equal(getattr(h, name), getattr(h2, name)), name
    np.testing.assert_allclose(h2.node_centroid_rc, h.node_centroid_rc, rtol=0, atol=1e-6)
    assert np.array_equal(h.node_mean_elev, h2.node_mean_elev)


def test_layers_table_is_sql_inspectable(gardiner_store_path, gardiner_terrain):
    t = gardiner_terrain
    with open_store(gardiner_store_path) as s:
        rows = s.sql("SELECT landcover, count(*) AS n FROM layers WHERE valid "
                     "GROUP BY landcover ORDER BY landcover").to_pylist()
        cell = s.sql("SELECT cell_row, cell_col, elevation_m FROM layers WHERE cell_id = ?",
                     [12345]).to_pylist()[0]
    codes, counts = np.unique(t.landcover[t.valid], return_counts=True)
    assert [(r["landcover"], r["n"]) for r in rows] == list(zip(codes.tolist(), counts.tolist()))
    r, c = divmod(12345, t.grid.width)
    assert (cell["cell_row"], cell["cell_col"]) == (r, c)
    assert cell["elevation_m"] == pytest.approx(float(t.elevation_m[r, c]), abs=0)


def test_terrain_hyperedges_equal_node_attributes(gardiner_store_path, gardiner_hierarchy, test_agents):
    """Each terrain / agent hyperedge equals the set recomputed from node attributes."""
    h = gardiner_hierarchy
    with open_store(gardiner_store_path) as s:
        hedges = s.sql("SELECT hyperedge_id, type, key FROM hyperedges").to_pylist()
        mem = s.sql("SELECT hyperedge_id, node_id FROM memberships").to_pydict()
    hid = np.array(mem["hyperedge_id"])
    nid = np.array(mem["node_id"])
    seen = set()
    for e in hedges:
        got = set(nid[hid == e["hyperedge_id"]].tolist())
        kind, value = e["key"].split("=")
        if kind == "landcover":
            want = np.flatnonzero(h.node_landcover == HOPHY_CLASSES.index(value) + 1)
        elif kind == "grade_bin":
            want = np.flatnonzero(h.node_grade_bin == int(value))
        else:
            agent = next(a for a in test_agents if a.name == value)
            # the classes the agent may enter, grade aside (a per-move limit)
            want = np.flatnonzero(np.isin(h.node_landcover, agent.allowed_codes))
        assert got == set(want.tolist()), e["key"]
        seen.add(kind)
    assert seen == {"landcover", "grade_bin", "agent"}
    # every node is in exactly one land-cover and one grade-bin hyperedge
    lc_ids = [e["hyperedge_id"] for e in hedges if e["key"].startswith("landcover=")]
    per_node = np.bincount(nid[np.isin(hid, lc_ids)], minlength=h.n_nodes)
    assert (per_node == 1).all()


def test_agent_mask_matches_agent_hyperedges(gardiner_store_path, test_agents):
    with open_store(gardiner_store_path) as s:
        for a in test_agents:
            bit = s.agent_bit(a.name)
            via_mask = s.sql(f"SELECT count(*) AS n FROM gsnodes WHERE (agent_mask >> {bit}) & 1 = 1"
                             ).to_pylist()[0]["n"]
            via_members = s.sql(
                "SELECT count(*) AS n FROM memberships m JOIN hyperedges e USING (hyperedge_id) "
                "WHERE e.key = ?", [f"agent={a.name}"]).to_pylist()[0]["n"]
            assert via_mask == via_members > 0


def test_snapshot_round_trip(gardiner_store_path, test_agents):
    with open_store(gardiner_store_path) as s:
        snap = from_store(s)
    back = Snapshot.from_bytes(snap.to_bytes())
    assert back.seq == snap.seq == 0
    assert back.map_name == "gardiner"
    assert [a.name for a in back.agents] == [a.name for a in test_agents]
    assert np.array_equal(back.hierarchy.node_of_cell, snap.hierarchy.node_of_cell)
    assert np.array_equal(back.terrain.elevation_m.view(np.uint32),
                          snap.terrain.elevation_m.view(np.uint32))
    assert np.array_equal(back.state.agent_mask, snap.state.agent_mask)
    with pytest.raises(InputError):
        Snapshot.from_bytes(b"HOPHYSNP" + b"\x01\x00\x00\x00\xff\xff\x00\x00garbage")
    with pytest.raises(InputError):
        Snapshot.from_bytes(b"not a snapshot at all")


def test_read_only_sql_refuses_writes(gardiner_store_path):
    with open_store(gardiner_store_path) as s:
        for bad in ("DELETE FROM gsnodes", "UPDATE gsnodes SET feasible = false",
                    "DROP TABLE gsnodes", "CREATE TABLE x (a INT)", "PRAGMA version",
                    "ATTACH '/tmp/x.duckdb' AS x", "COPY gsnodes TO '/tmp/x.csv'",
                    "SELECT 1; SELECT 2"):
            with pytest.raises(ReadOnlyError):
                s.sql(bad)
        with pytest.raises(ReadOnlyError):
            s.sql("SELECT * FROM read_csv('/etc/passwd')")
        with pytest.raises(InputError):
            s.sql("SELEC oops")
        with pytest.raises(InputError, match="more than 10 rows"):
            s.sql("SELECT * FROM gsnodes", max_rows=10)
        assert s.sql("SELECT count(*) AS n FROM gsnodes").to_pylist()[0]["n"] > 0


def test_sql_time_limit(gardiner_store_path):
    with open_store(gardiner_store_path) as s:
        with pytest.raises(InputError, match="time limit"):
            s.sql("SELECT count(*) FROM range(10000000000) a", timeout_s=0.2)


def test_existing_store_is_not_overwritten(tmp_path, gardiner_terrain, gardiner_hierarchy, test_agents):
    path = tmp_path / "s.duckdb"
    path.write_bytes(b"precious")
    with pytest.raises(StoreError, match="already exists"):
        create_store(path, gardiner_terrain, gardiner_hierarchy, test_agents, map_name="g")
    assert path.read_bytes() == b"precious"


def test_failed_write_leaves_nothing(tmp_path, gardiner_terrain, gardiner_hierarchy, test_agents):
    from dataclasses import replace

    broken = replace(gardiner_hierarchy, edge_dst=gardiner_hierarchy.edge_dst[:-1])
    path = tmp_path / "s.duckdb"
    with pytest.raises(Exception):
        create_store(path, gardiner_terrain, broken, test_agents, map_name="g")
    assert list(tmp_path.iterdir()) == []


def test_duplicate_agent_names_refused(tmp_path, gardiner_terrain, gardiner_hierarchy, test_agents):
    with pytest.raises(InputError, match="unique"):
        create_store(tmp_path / "s.duckdb", gardiner_terrain, gardiner_hierarchy,
                     [test_agents[0], test_agents[0]], map_name="g")
    assert not (tmp_path / "s.duckdb").exists()


def test_open_refuses_non_store_files(tmp_path):
    junk = tmp_path / "junk.duckdb"
    junk.write_bytes(b"\x00" * 5000)
    with pytest.raises(StoreError):
        open_store(junk)
    plain = tmp_path / "plain.duckdb"
    con = duckdb.connect(str(plain))
    con.execute("CREATE TABLE t (a INT)")
    con.close()
    with pytest.raises(StoreError, match="not a HOPHY store"):
        open_store(plain)
    with pytest.raises(StoreError, match="does not exist"):
        open_store(tmp_path / "missing.duckdb")


def test_newer_schema_version_refused(tmp_path, gardiner_store_path):
    path = tmp_path / "newer.duckdb"
    shutil.copy(gardiner_store_path, path)
    con = duckdb.connect(str(path))
    con.execute("UPDATE schema_version SET version = ?", [SCHEMA_VERSION + 1])
    con.close()
    with pytest.raises(SchemaVersionError, match="newer"):
        open_store(path)


#: Small stores written in the layouts of schemas 1, 2 and 3, with a short update history, and
#: what they must hold once upgraded (tests/data/make_old_stores.py made them; see there).
OLD_STORES = Path(__file__).parent / "data" / "stores"


@pytest.fixture(scope="module")
def old_store_expected() -> dict:
    return json.loads((OLD_STORES / "expected.json").read_text())


def _expected_changesets(log: list[dict]) -> list:
    """The change sets expected.json records (node and edge rows grouped, cells as runs)."""
    import pyarrow as pa

    from hophy_store.changes import CELL_IDS, EDGE_IDS, NODE_IDS, ChangeSet, ChangeTable

    def groups(rows: list[dict], ids: dict) -> ChangeTable:
        return ChangeTable.from_groups(pa.Table.from_pylist(rows), ids) if rows \
            else ChangeTable.empty(ids)

    return [ChangeSet(c["seq"], c["operator"], c["kind"], c["params"], c["applied_at"],
                      groups(c["nodes"], NODE_IDS), groups(c["edges"], EDGE_IDS),
                      ChangeTable.from_runs(pa.Table.from_pylist(c["cells"])) if c["cells"]
                      else ChangeTable.empty(CELL_IDS),
                      elapsed_ms=c["elapsed_ms"]).canonical() for c in log]


def _rows(store, query: str) -> list[list]:
    return [list(r.values()) for r in store.sql(query).to_pylist()]


#: Tables that schemas 1 and 2 kept one row per cell / node / edge and schema 3 as runs or
#: groups with views of these names.
_PER_ROW = {1: {"blocked_cells", "change_cells", "change_nodes", "change_edges"},
            2: {"change_nodes", "change_edges"}, 3: set()}


@pytest.mark.parametrize("version", [1, 2, 3])
def test_old_store_is_upgraded_in_place_losing_nothing(tmp_path, old_store_expected, version):
    from click.testing import CliRunner

    from hophy.cli import main
    from hophy_store.updates import changes_since

    want = old_store_expected
    path = tmp_path / "old.duckdb"
    shutil.copy(OLD_STORES / f"schema{version}.duckdb", path)
    assert stored_schema_version(path) == version
    with duckdb.connect(str(path), read_only=True) as con:  # the old layout
        tables = {r[0] for r in con.execute("SELECT table_name FROM duckdb_tables()").fetchall()}
    assert tables & _PER_ROW[1] == _PER_ROW[version]
    with pytest.raises(SchemaVersionError, match="hophy migrate"):
        open_store(path)

    res = CliRunner().invoke(main, ["migrate", str(path), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output.strip().splitlines()[-1])
    assert (out["from"], out["to"]) == (version, SCHEMA_VERSION)
    assert stored_schema_version(path) == SCHEMA_VERSION
    with open_store(path) as s:
        # one row per upgrade step after the old store's own
        assert [r[0] for r in _rows(s, "SELECT version FROM schema_version ORDER BY version")] \
            == list(range(version, SCHEMA_VERSION + 1))
        got_log, want_log = changes_since(s, 0), _expected_changesets(want["changelog"])
        assert [c.seq for c in got_log] == [c.seq for c in want_log] == [1, 2, 3, 4, 5]
        for got, exp in zip(got_log, want_log):
            assert got == exp, f"change set {exp.seq} ({exp.operator})"
        assert s.blocked_cell_ids().tolist() == want["blocked_cell_ids"]
        assert _rows(s, "SELECT cell_id, node_id, seq FROM blocked_cells ORDER BY ALL") \
            == want["views"]["blocked_cells"]
        assert _rows(s, "SELECT seq, node_id, attribute, old_value, new_value FROM change_nodes "
                        "ORDER BY ALL") == want["views"]["change_nodes"]
        assert _rows(s, "SELECT seq, src, dst, attribute, old_value, new_value FROM change_edges "
                        "ORDER BY ALL") == want["views"]["change_edges"]
        assert _rows(s, "SELECT seq, cell_id, attribute, old_value, new_value FROM change_cells "
                        "ORDER BY ALL") == want["views"]["change_cells"]
        cols = ", ".join(want["gsnodes"]["columns"])  # agent masks and context state
        assert _rows(s, f"SELECT {cols} FROM gsnodes ORDER BY node_id") == want["gsnodes"]["rows"]
        for agent, members in want["agent_members"].items():
            assert [r[0] for r in _rows(
                s, "SELECT m.node_id FROM memberships m JOIN hyperedges e USING (hyperedge_id) "
                   f"WHERE e.type = 'agent' AND e.key = 'agent={agent}' ORDER BY m.node_id")
            ] == members, agent
        names = [r[0] for r in _rows(s, "SELECT table_name FROM duckdb_tables() UNION ALL "
                                        "SELECT view_name FROM duckdb_views() WHERE NOT internal")]
        assert sorted(names) == sorted([*want["table_rows"], "schema_version"])
        assert {t: _rows(s, f"SELECT count(*) FROM {t}")[0][0] for t in want["table_rows"]} \
            == want["table_rows"]
    res = CliRunner().invoke(main, ["migrate", str(path)])
    assert res.exit_code == 0 and "already at schema" in res.output


def test_store_opens_read_only_by_default(gardiner_store_path):
    with open_store(gardiner_store_path) as s:
        assert not s.writable
        with pytest.raises(ReadOnlyError):
            s.transaction()


def test_grid_round_trip_of_coordinates(gardiner_store_path):
    with open_store(gardiner_store_path) as s:
        g: Grid = s.grid
    rows = np.array([0, 5, g.height - 1])
    cols = np.array([0, 7, g.width - 1])
    x, y = g.cell_to_map(rows, cols)
    r2, c2 = g.map_to_cell(x, y)
    assert np.array_equal(r2, rows) and np.array_equal(c2, cols)


def test_store_with_trimmed_free_blocks_opens(tmp_path, gardiner_store_path):
    """A checkpoint trims free blocks off the end of the file while the header still counts
    them, so a healthy store can be shorter than all its blocks (seen after long update
    histories); the truncation check must not refuse it. A cut copy is refused in
    test_reliability."""
    path = tmp_path / "g.duckdb"
    shutil.copy(gardiner_store_path, path)
    con = duckdb.connect(str(path))
    con.execute("CREATE TABLE scratch AS SELECT range AS a, random() AS b FROM range(2000000)")
    con.close()
    con = duckdb.connect(str(path))
    con.execute("DROP TABLE scratch")
    con.close()
    con = duckdb.connect(str(path), read_only=True)
    block_size, total, free = con.execute(
        "SELECT block_size, total_blocks, free_blocks FROM pragma_database_size()").fetchone()
    con.close()
    assert free > 0 and path.stat().st_size < 3 * 4096 + block_size * total  # the scenario
    with open_store(path) as st:
        assert st.seq() >= 0
    with open_store(path, write=True) as st:
        assert st.seq() >= 0
