"""benchmarks/bench_cuts.py end to end on a prepared gardiner store: two planners right after
the wall, and the search with and without its cut, every answer the oracle's."""

from __future__ import annotations

import json

from helpers import run_benchmark


def test_bench_cuts_measures_both_sides_on_the_same_pairs(store_path, model, tmp_path
                                                              ) -> None:
    from planner.prepare import prepare_store

    prepare_store(store_path, model, ["jackal"], landmarks=4, rain_tables=0)
    out = tmp_path / "cuts.json"
    proc = run_benchmark("bench_cuts.py", "--store", str(store_path), "--pairs", "4", "--reps",
                         "1", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    (res,) = json.loads(out.read_text())["contexts"]
    assert res["context"] == "blockage wall"
    assert res["cut"]["axis"] == 0  # the wall's row
    assert res["pairs"] == 4 and res["exact"] is True
    for group in ("right_after", "search", "expanded"):
        assert set(res[group]) == {"cut", "no cut"}
    assert res["right_after"]["cut"]["n"] == 4 and res["search"]["cut"]["n"] == 4
    assert res["expanded"]["no cut"]["median"] > 0
    assert "cut / no cut" in proc.stdout


def test_bench_cuts_refuses_a_missing_store(tmp_path) -> None:
    proc = run_benchmark("bench_cuts.py", "--store", str(tmp_path / "none.duckdb"), timeout=300)
    assert proc.returncode == 2 and "no store at" in proc.stderr
