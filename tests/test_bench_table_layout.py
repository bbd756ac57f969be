"""benchmarks/bench_table_layout.py end to end on a prepared gardiner store: the tables laid
out by block against the same entries one row per cell, searched by the kernels of the last
revision that read that layout, every pair's cost equal on both sides."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import run_benchmark

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_table_layout_compares_both_layouts_on_the_same_pairs(store_path, model,
                                                                     tmp_path) -> None:
    from planner.prepare import prepare_store

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_table_layout import ROWS_REV

    have = subprocess.run(["git", "cat-file", "-e", f"{ROWS_REV}^{{commit}}"], cwd=ROOT,
                          capture_output=True)
    if have.returncode != 0:
        pytest.skip(f"this clone does not hold revision {ROWS_REV} (a shallow clone)")
    prepare_store(store_path, model, ["jackal"], landmarks=4, rain_tables=0)
    out = tmp_path / "layout.json"
    proc = run_benchmark("bench_table_layout.py", "--store", str(store_path), "--seeds", "0",
                         "--pairs", "3", "--reps", "1", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["pairs"] == 3 and set(res["search_ms"]) == {"blocks", "cell rows"}
    assert all(v["n"] == 3 and v["median"] > 0 for v in res["search_ms"].values())
    assert res["median_ratio"] > 0 and set(res["tables_resident_mb"]) == {"blocks", "rows"}
    assert "table pages resident" in proc.stdout
