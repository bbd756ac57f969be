"""benchmarks/bench_placement.py end to end on gardiner: both placements' tables built on one
store, every answer checked against the other placement's and the octile oracle's."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bench_placement_compares_placements_on_the_same_pairs(tmp_path) -> None:
    out = tmp_path / "placement.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_placement.py"), "--map", "gardiner",
         "--landmarks", "8", "--seeds", "0,1", "--pairs", "4",
         "--store-dir", str(tmp_path / "stores"), "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["exact"] and res["placements"] == ["mixed", "border"]
    assert [s["seed"] for s in res["sets"]] == [0, 1]
    for s in res["sets"]:
        ref, other = s["placements"]["mixed"], s["placements"]["border"]
        assert ref["expansions_ratio"] == 1.0 and ref["expansions"] > 0
        assert other["expansions_ratio"] == other["expansions"] / ref["expansions"]
    assert "| seed |" in proc.stdout


def test_bench_placement_refuses_an_unknown_placement(tmp_path) -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_placement.py"), "--placements",
         "border,random", "--store-dir", str(tmp_path)], cwd=ROOT, capture_output=True,
        text=True, timeout=300)
    assert proc.returncode == 2 and "placements must be" in proc.stderr
