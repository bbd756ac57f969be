"""Every example in examples/ runs as written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str) -> str:
    proc = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=300,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_quickstart_and_sql_inspection(tmp_path):
    out = run("examples/quickstart.py", str(tmp_path))
    assert "dry: EXACT" in out and "wet: cost" in out
    sql = run("examples/sql_inspection.py", str(tmp_path / "gardiner.duckdb"))
    assert "-- terrain state by class" in sql and "herbaceous" in sql
    lines = sql.splitlines()
    a = lines[lines.index("-- shrub on 10-20 % grade that the jackal may use (an intersection of "
                          "three hyperedges)") + 1].split()[0]
    b = lines[lines.index("-- the same through the memberships table") + 1].split()[0]
    assert a == b and int(a) > 0
    assert "rain" in sql


def test_every_example_is_tested():
    tested = {"quickstart.py", "sql_inspection.py"}
    assert {p.name for p in (ROOT / "examples").glob("*.py")} == tested
