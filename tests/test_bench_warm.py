"""benchmarks/bench_warm.py end to end on a prepared gardiner store: the counted pairs' search
and query times, and the comparison against another run on the same pairs (a changed cost
refused)."""

from __future__ import annotations

import json

from helpers import run_benchmark


def test_bench_warm_times_the_pairs_and_compares_two_runs(store_path, model, tmp_path) -> None:
    from planner.prepare import prepare_store

    prepare_store(store_path, model, ["jackal"], landmarks=4, rain_tables=0)
    args = ["--store", str(store_path), "--seeds", "0,1", "--pairs", "3", "--rounds", "2"]
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    proc = run_benchmark("bench_warm.py", *args, "--out", str(first))
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(first.read_text())
    assert res["pairs"] == 6 and res["ms"]["n"] == res["search_ms"]["n"] == 6
    assert len(res["per_pair"]["cost"]) == 6 and res["ms"]["median"] > 0
    proc = run_benchmark("bench_warm.py", *args, "--out", str(second), "--against", str(first))
    assert proc.returncode == 0, proc.stderr[-3000:]
    ratios = json.loads(second.read_text())["against"]
    assert ratios["search_ms"]["median_ratio"] > 0 and ratios["query_ms"]["sum_ratio"] > 0
    assert "median per-pair ratio" in proc.stderr
    res["per_pair"]["cost"][2] += 1.0  # another answer: the runs are not comparable
    first.write_text(json.dumps(res))
    proc = run_benchmark("bench_warm.py", *args, "--against", str(first))
    assert proc.returncode != 0 and "pair 2: cost" in proc.stderr


def test_bench_warm_refuses_a_missing_store(tmp_path) -> None:
    proc = run_benchmark("bench_warm.py", "--store", str(tmp_path / "none.duckdb"), timeout=300)
    assert proc.returncode == 2 and "no store at" in proc.stderr
