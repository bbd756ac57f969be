"""The ``hophy`` command line, run as a real process on the shipped gardiner map."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import rasterio

from hophy_store.grid import DIRS


def hophy(*args: str, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "hophy.cli", *args], capture_output=True,
                          text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"hophy {' '.join(args)} failed ({proc.returncode}):\n"
                             f"{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "g.duckdb"
    out = hophy("build", "--map", "gardiner", "--store", str(path), "--landmarks", "4", "--json")
    rep = json.loads(out.stdout)
    assert rep["gsnodes"] > 1000 and rep["coarse_regions"] > 10
    assert set(rep["landmarks"]) == {"jackal", "warthog"}
    return path


def test_every_command_has_help():
    out = hophy("--help").stdout
    commands = [ln.split()[0] for ln in out.split("Commands:")[1].splitlines()
                if ln.startswith("  ") and not ln.startswith("   ")]
    assert {"build", "info", "sql", "query", "costs", "demo"} <= set(commands)
    for cmd in commands:
        assert "Usage:" in hophy(cmd, "--help").stdout


def test_info_json(store):
    info = json.loads(hophy("info", str(store), "--json").stdout)
    assert info["map"] == "gardiner" and info["height"] == 367 and info["width"] == 397
    assert info["counts"]["gsnodes"] > 1000 and info["seq"] == 0


def test_sql_reads_and_refuses_writes(store):
    out = json.loads(hophy("sql", str(store), "SELECT count(*) AS n FROM gsnodes", "--json").stdout)
    assert out["columns"] == ["n"] and out["rows"][0][0] > 1000
    bad = hophy("sql", str(store), "DELETE FROM gsnodes", check=False)
    assert bad.returncode == 2 and "only SELECT" in bad.stderr
    assert "Traceback" not in bad.stderr
    after = json.loads(hophy("sql", str(store), "SELECT count(*) AS n FROM gsnodes", "--json").stdout)
    assert after == out


def test_query_cost_equals_exported_costs_along_path(store, tmp_path):
    tif = tmp_path / "costs.tif"
    hophy("costs", str(store), "--agent", "jackal", "--out", str(tif))
    with rasterio.open(tif) as ds:
        assert ds.count == 8
        bands = ds.read()
    for method in ("hophy", "astar"):
        res = json.loads(hophy("query", str(store), "--start", "20,30", "--goal", "380,340",
                               "--method", method, "--json").stdout)
        assert res["status"] == "EXACT" and res["feasible"]
        cells = np.array(res["path_cells"])
        assert tuple(cells[0]) == (30, 20) and tuple(cells[-1]) == (340, 380)  # X,Y = col,row
        steps = np.diff(cells, axis=0)
        lut = {tuple(d): k for k, d in enumerate(DIRS.tolist())}
        ks = [lut[tuple(s)] for s in steps.tolist()]
        total = float(sum(bands[k, r, c] for k, (r, c) in zip(ks, cells[:-1].tolist())))
        assert total == pytest.approx(res["cost"], rel=1e-5)
        for key in ("length_m", "time_s", "energy", "query_ms", "expansions"):
            assert key in res


def test_query_pairs_file(store, tmp_path):
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("sx,sy,gx,gy\n20,30,380,340\n100,100,120,110\n-5,0,10,10\n")
    lines = hophy("query", str(store), "--pairs", str(pairs)).stdout.strip().splitlines()
    rows = [json.loads(x) for x in lines]
    assert [r["status"] for r in rows] == ["EXACT", "EXACT", "INVALID_START"]
    assert "outside the map" in rows[2]["message"]


def test_bad_inputs_give_one_clear_line(store, tmp_path):
    cases = [
        (("build", "--map", "atlantis", "--store", str(tmp_path / "x.duckdb")), "atlantis"),
        (("info", str(tmp_path / "missing.duckdb")), "does not exist"),
        (("query", str(store), "--start", "1,2,3", "--goal", "4,5"), "two numbers"),
        (("query", str(store), "--start", "1,2", "--goal", "4,5", "--agent", "tank"), "tank"),
        (("build", "--map", "gardiner", "--store", str(store)), "already exists"),
    ]
    for args, needle in cases:
        proc = hophy(*args, check=False)
        assert proc.returncode != 0, args
        assert needle in proc.stderr, (args, proc.stderr)
        assert "Traceback" not in proc.stderr, args
    assert not (tmp_path / "x.duckdb").exists()
