"""benchmarks/bench_query_parts.py end to end on a prepared gardiner store: both workspace
page sizes and the whole query against the search alone, every pair's cost equal."""

from __future__ import annotations

import json

from helpers import run_benchmark


def test_bench_query_parts_measures_each_part_on_the_same_pairs(store_path, model, tmp_path
                                                                 ) -> None:
    from planner.prepare import prepare_store

    prepare_store(store_path, model, ["jackal"], landmarks=4, rain_tables=0)
    out = tmp_path / "parts.json"
    proc = run_benchmark("bench_query_parts.py", "--store", str(store_path), "--seeds", "0,1",
                         "--pairs", "3", "--reps", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["pairs"] == 6 and res["reps"] == 2
    assert set(res["pages"]) == {"2 MB pages", "4 kB pages"}
    assert set(res["query"]) == {"Planner.query", "search alone"}
    for part in (*res["pages"].values(), *res["query"].values()):
        assert part["n"] == 12 and part["median"] > 0
    assert res["path_figures_ms"]["n"] == 12 and res["pages_ratio_median"] > 0
    assert "2 MB / 4 kB pages" in proc.stdout


def test_bench_query_parts_refuses_a_missing_store(tmp_path) -> None:
    proc = run_benchmark("bench_query_parts.py", "--store", str(tmp_path / "none.duckdb"),
                         timeout=300)
    assert proc.returncode == 2 and "no store at" in proc.stderr
