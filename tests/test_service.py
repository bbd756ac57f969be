"""The store service over real Zenoh sessions on loopback and a real DuckDB file.

Covers the typed update endpoint (accepted and refused requests, store unchanged on refusal),
the read-only SQL endpoint, snapshot and changelog replies, the serve lock, and the CLI
(`hophy update` on a file, `hophy serve` refusing a served file, clean exit on SIGTERM).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hophy_store.bus import BusClient, RemoteError
from hophy_store.bus_config import BusConfig, free_tcp_endpoint
from hophy_store.changes import ChangeSet
from hophy_store.errors import InputError, StoreError
from hophy_store.service import StoreService, find_services, parse_update_request
from hophy_store.snapshot import Snapshot
from hophy_store.store import open_store
from hophy_store.updates import Block, Clear, Rain, SetAgentFeasibility
from helpers import area_lonlat, read_json_line, stop_process


ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def service(store_path):
    ep = free_tcp_endpoint()
    with StoreService(store_path, BusConfig(mode="router", listen=(ep,)),
                      sql_max_rows=1000, sql_timeout_s=5.0) as svc:
        yield svc, BusConfig(mode="client", connect=(ep,))


@pytest.fixture(scope="module")
def sql_service(catalog_store, tmp_path_factory):
    """One service for the read-only SQL tests (they never change the store)."""
    path = tmp_path_factory.mktemp("sql") / "gardiner.duckdb"
    shutil.copy(catalog_store, path)
    ep = free_tcp_endpoint()
    with StoreService(path, BusConfig(mode="router", listen=(ep,)),
                      sql_max_rows=1000, sql_timeout_s=5.0) as svc:
        yield svc, BusConfig(mode="client", connect=(ep,))


def _seq_of(store: Path) -> int:
    with open_store(store) as s:
        return s.seq()


# -- request parsing (no bus) ---------------------------------------------------------------------

def test_parse_update_request_builds_the_operators():
    area = {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 0]]]}
    assert isinstance(parse_update_request(b'{"op": "rain", "level": "light"}'), Rain)
    assert parse_update_request({"op": "rain", "level": "medium", "within": ["landcover=forest"]}
                                ).within == ("landcover=forest",)
    b = parse_update_request({"op": "block", "area": area, "min_cells": 2, "min_fraction": 0.5})
    assert isinstance(b, Block) and b.min_cells == 2 and b.min_fraction == 0.5
    assert parse_update_request({"op": "clear", "what": "rain"}) == Clear("rain")
    a = parse_update_request({"op": "agent", "agent": "jackal", "feasible": False, "nodes": [3, 1]})
    assert isinstance(a, SetAgentFeasibility) and a.nodes == (1, 3)


@pytest.mark.parametrize("bad, needle", [
    (b"not json", "not JSON"),
    (b"[1, 2]", "JSON object"),
    (b'{"level": "light"}', "'op' must be one of"),
    (b'{"op": "__import__"}', "'op' must be one of"),
    (b'{"op": "rain", "level": "light", "sql": "DROP TABLE gsnodes"}', "unknown key"),
    (b'{"op": "rain"}', "needs ['level']"),
    (b'{"op": "rain", "level": 3}', "short string"),
    (b'{"op": "rain", "level": "heavy"}', "heavy"),
    (b'{"op": "block", "area": "/etc/passwd"}', "GeoJSON object"),
    (b'{"op": "block", "area": {"type": "Point", "coordinates": [0, 0]}}', "Polygon"),
    (b'{"op": "block", "area": {"type": "Polygon", "coordinates": []}, "min_cells": true}',
     "integer"),
    (b'{"op": "clear", "what": "everything"}', "everything"),
    (b'{"op": "agent", "agent": "jackal", "feasible": 1, "nodes": [1]}', "true or false"),
    (b'{"op": "agent", "agent": "jackal", "feasible": true, "nodes": ["1; DROP"]}', "integer"),
    (b'{"op": "rain", "level": "light", "within": "landcover=forest"}', "list"),
    (b'{"op": "block", "area": {}, "min_fraction": NaN}', "number"),
])
def test_parse_update_request_refuses(bad, needle):
    with pytest.raises(InputError, match="update request refused") as info:
        parse_update_request(bad)
    assert needle in str(info.value)


def test_parse_update_request_refuses_oversized():
    big = json.dumps({"op": "rain", "level": "light", "pad": "x" * 2_000_000}).encode()
    with pytest.raises(InputError, match="over the limit"):
        parse_update_request(big)


# -- over the bus ---------------------------------------------------------------------------------

def test_update_snapshot_changelog_through_the_service(service, gardiner_terrain):
    svc, cfg = service
    area = area_lonlat(gardiner_terrain.grid, 0.2, 0.5, 0.2, 0.5)
    with BusClient(cfg, "gardiner", timeout_s=10) as c:
        rain = {"op": "rain", "level": "light", "area": area}
        r1 = json.loads(c.update(json.dumps(rain).encode()))
        r2 = json.loads(c.update(json.dumps({"op": "block", "area": area}).encode()))
        assert (r1["seq"], r1["operator"], r2["seq"], r2["operator"]) == (1, "rain", 2, "block")
        assert r1["nodes"] > 0 and r2["cells"] > 0 and r2["edges"] > 0
        seq, payload = c.snapshot()
        snap = Snapshot.from_bytes(payload)
        assert seq == snap.seq == 2 == svc.seq
        assert snap.blocked_cell_ids.size == r2["cells"]
        entries = c.changelog(0)
        assert [s for s, _ in entries] == [1, 2]
        assert [ChangeSet.from_bytes(p).operator for _, p in entries] == ["rain", "block"]
        assert [s for s, _ in c.changelog(1)] == [2]
        assert c.changelog(2) == []
    assert svc._snapshot is not None and svc._snapshot[0] == 2  # encoded once per seq
    cs = svc.apply(Clear())
    assert cs.seq == 3 and svc.seq == 3
    assert svc._snapshot is None, "the encoded snapshot of an older seq is not kept"
    info = find_services(cfg, timeout_s=5)
    assert [i["map"] for i in info] == ["gardiner"] and info[0]["seq"] == 3


def test_malformed_and_oversized_updates_leave_the_store_unchanged(service):
    svc, cfg = service
    bad = [
        b"\xff\xfe", b"{}", b'{"op": "rain", "level": "light", "extra": 1}',
        b'{"op": "block", "area": {"type": "Polygon", "coordinates": [[[0, 0], [1, 1], [0, 0]]]}}',
        # SQL injection through an operator parameter: the key is looked up, never pasted
        json.dumps({"op": "rain", "level": "light",
                    "within": ["landcover=forest' OR 1=1; DROP TABLE gsnodes; --"]}).encode(),
        json.dumps({"op": "agent", "agent": "nobody'; DELETE FROM agents; --",
                    "feasible": False, "nodes": [1]}).encode(),
        json.dumps({"op": "rain", "level": "light", "pad": "x" * (2 * 1024 * 1024)}).encode(),
    ]
    with BusClient(cfg, "gardiner", timeout_s=10) as c:
        for payload in bad:
            with pytest.raises(RemoteError):
                c.update(payload)
        # still serving, and nothing was committed
        rows = json.loads(c.sql(json.dumps({"sql": "SELECT max(seq) AS s, (SELECT count(*) FROM"
                                                   " gsnodes) AS n, (SELECT count(*) FROM agents)"
                                                   " AS a FROM changelog"}).encode()))
    assert rows["rows"] == [[0, svc.store.counts()["gsnodes"], 2]]
    assert svc.seq == 0


@pytest.mark.parametrize("query, error", [
    ("DELETE FROM gsnodes", "only SELECT"),
    ("UPDATE gsnodes SET feasible = false", "only SELECT"),
    ("CREATE TABLE x AS SELECT 1", "only SELECT"),
    ("SELECT * FROM read_csv('/etc/passwd')", "disabled by configuration"),
    ("SELECT * FROM read_text('/etc/passwd')", "disabled by configuration"),
    ("COPY gsnodes TO '/tmp/hophy-leak.csv'", "only SELECT"),
    ("ATTACH '/tmp/other.duckdb'", "only SELECT"),
    ("SELECT 1; DROP TABLE gsnodes", "one statement"),
    ("SELECT * FROM layers", "more than 1000 rows"),
    ("PRAGMA database_list", "only SELECT"),
])
def test_sql_endpoint_refuses(sql_service, query, error):
    _svc, cfg = sql_service
    with BusClient(cfg, "gardiner", timeout_s=10) as c:
        with pytest.raises(RemoteError) as info:
            c.sql(json.dumps({"sql": query}).encode())
        assert error in str(info.value)
        ok = json.loads(c.sql(json.dumps({"sql": "SELECT count(*) AS n FROM gsnodes"}).encode()))
    assert ok["columns"] == ["n"] and ok["rows"][0][0] > 0
    assert not os.path.exists("/tmp/hophy-leak.csv")


def test_sql_request_schema_refused(sql_service):
    _svc, cfg = sql_service
    with BusClient(cfg, "gardiner", timeout_s=10) as c:
        for payload in (b"SELECT 1", b'{"sql": 1}', b'{"sql": "SELECT 1", "max_rows": -1}',
                        b'{"sql": "SELECT 1", "write": true}'):
            with pytest.raises(RemoteError):
                c.sql(payload)
        # a client may lower the limits, never raise them
        with pytest.raises(RemoteError, match="more than 1000 rows"):
            c.sql(json.dumps({"sql": "SELECT * FROM layers", "max_rows": 10**9}).encode())


def test_second_service_on_the_same_file_refuses(service, store_path):
    with pytest.raises(StoreError, match="already served by another process"):
        StoreService(store_path, BusConfig(listen=(free_tcp_endpoint(),))).open()
    # (a plain writer in another process is refused by DuckDB's lock: see the CLI test)


# -- CLI (real processes) -------------------------------------------------------------------------

def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hophy.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_cli_update_on_the_file_without_a_service(store_path, gardiner_terrain, tmp_path):
    area = tmp_path / "area.geojson"
    area.write_text(json.dumps(area_lonlat(gardiner_terrain.grid, 0.4, 0.6, 0.4, 0.6)))
    r = _cli("update", str(store_path), "rain", "--level", "light", "--area", str(area), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert (out["seq"], out["operator"], out["via"]) == (1, "rain", "file") and out["nodes"] > 0
    r = _cli("update", str(store_path), "block", "--area", str(area))
    assert r.returncode == 0 and r.stdout.startswith("seq 2: block"), r.stderr
    r = _cli("update", str(store_path), "clear", "--what", "block", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["seq"] == 3, r.stderr
    assert _seq_of(store_path) == 3
    r = _cli("update", str(store_path), "block", "--area", str(tmp_path / "missing.geojson"))
    assert r.returncode == 2 and r.stderr.startswith("error: area file")
    assert _seq_of(store_path) == 3


def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hophy.cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_cli_serve_refuses_a_served_file_and_stops_on_sigterm(store_path, gardiner_terrain,
                                                              tmp_path):
    ep = free_tcp_endpoint()
    proc = _spawn("serve", str(store_path), "--listen", ep, "--json")
    try:
        ready = read_json_line(proc, 60)
        assert ready["map"] == "gardiner" and ready["seq"] == 0
        second = _cli("serve", str(store_path), "--listen", free_tcp_endpoint())
        assert second.returncode == 2
        assert "is already served by another process" in second.stderr
        assert second.stderr.count("\n") == 1  # one clear line, no traceback
        # the file is locked: update works only through the service
        r = _cli("update", str(store_path), "rain", "--level", "medium", "--json")
        assert r.returncode == 2 and "another process" in r.stderr
        r = _cli("update", str(store_path), "rain", "--level", "medium", "--connect", ep, "--json")
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["via"] == "service" and json.loads(r.stdout)["seq"] == 1
        r = _cli("sql", str(store_path), "SELECT operator FROM changelog WHERE seq = 1",
                 "--connect", ep, "--json")
        assert r.returncode == 0 and json.loads(r.stdout)["rows"] == [["rain"]], r.stderr
        r = _cli("sql", str(store_path), "DROP TABLE gsnodes", "--connect", ep)
        assert r.returncode == 2 and "only SELECT" in r.stderr
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        stop_process(proc, kill=True)
    assert _seq_of(store_path) == 1  # committed, and the file is free again


def test_cli_help_for_every_bus_command():
    from click.testing import CliRunner

    from hophy.cli import main

    runner = CliRunner()
    for args in (("serve", "--help"), ("agent", "--help"), ("update", "--help"),
                 ("update", "S", "rain", "--help"), ("update", "S", "block", "--help"),
                 ("update", "S", "clear", "--help"), ("update", "S", "agent", "--help"),
                 ("query", "--help"), ("sql", "--help")):
        r = runner.invoke(main, list(args))
        assert r.exit_code == 0 and "Usage:" in r.output, (args, r.output)
        if args[0] in ("query", "sql", "update") and len(args) > 2 or args[0] in ("query", "sql"):
            assert "--connect" in r.output, args
