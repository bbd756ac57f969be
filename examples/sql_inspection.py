"""Inspect a store with plain SQL: terrain by class, a hyperedge intersection, the changelog.

    python examples/sql_inspection.py STORE.duckdb
"""

import sys

import duckdb

QUERIES = {
    "terrain state by class": """
        SELECT landcover_name, count(*) AS gsnodes, sum(area_cells) AS cells,
               round(avg(friction_factor), 3) AS friction, sum(blocked_cells) AS blocked
        FROM gsnodes_named GROUP BY ALL ORDER BY cells DESC""",
    "shrub on 10-20 % grade that the jackal may use (an intersection of three hyperedges)": """
        SELECT count(*) AS gsnodes, sum(area_cells) AS cells FROM gsnodes
        WHERE landcover = 2 AND grade_bin = 1
          AND (agent_mask >> (SELECT bit FROM agents WHERE name = 'jackal')) & 1 = 1""",
    "the same through the memberships table": """
        SELECT count(*) AS gsnodes FROM (
          SELECT node_id FROM memberships WHERE hyperedge_id IN (
            SELECT hyperedge_id FROM hyperedges
            WHERE key IN ('landcover=shrub', 'grade_bin=1', 'agent=jackal'))
          GROUP BY node_id HAVING count(*) = 3)""",
    "changelog": "SELECT seq, operator, kind, n_nodes, n_edges, n_cells FROM changelog ORDER BY seq",
}


def main(path: str) -> dict[str, list[tuple]]:
    # any DuckDB client can read the store; read-only so a running service is not disturbed
    con = duckdb.connect(path, read_only=True)
    out = {}
    try:
        for title, sql in QUERIES.items():
            rows = con.execute(sql).fetchall()
            out[title] = rows
            print(f"-- {title}")
            for r in rows:
                print("  ", *r)
    finally:
        con.close()
    return out


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python examples/sql_inspection.py STORE.duckdb")
    main(sys.argv[1])
