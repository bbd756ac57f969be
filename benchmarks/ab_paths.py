"""A/B of the path benchmark between two revisions of HOPHY, in alternating processes.

Checks out both revisions as git worktrees (in ``--work``), then runs
``benchmarks/bench_paths.py`` of each revision on its own code (``PYTHONPATH`` = its
worktree), A, B, A, B, … (``--runs`` each, after one warm-up run each that compiles the
kernels and builds the stores, not counted).  Both sides use their own store folder unless
``--stores`` names folders that hold prepared stores to link in.  Prints, per map, HOPHY's
median and p95 per run, the oracle's median (the same code on both sides up to the revision
under test: a drift there is the machine), the speed-up against the oracle in the same run,
whether the costs agree pair by pair, and new/old as the median over runs; writes JSON::

    python benchmarks/ab_paths.py --old fd39557 --new HEAD --maps gardiner zion --runs 5
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _worktree(rev: str, work: Path) -> Path:
    sha = subprocess.run(["git", "rev-parse", rev], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.strip()
    path = work / f"tree-{sha[:10]}"
    if not path.exists():
        subprocess.run(["git", "worktree", "add", "--detach", str(path), sha], cwd=ROOT,
                       check=True, capture_output=True)
    return path


def _run(tree: Path, maps: list[str], pairs: int, cache: Path, out: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, "benchmarks/bench_paths.py", "--maps", *maps, "--pairs", str(pairs),
           "--cache", str(cache), "--out", str(out)]
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} in {tree} failed:\n{proc.stderr[-3000:]}")
    return json.loads(out.read_text())


def _costs(m: dict) -> np.ndarray:
    return np.array([np.nan if r["hophy_cost"] is None else r["hophy_cost"] for r in m["rows"]],
                    dtype=float)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    both_nan = np.isnan(a) & np.isnan(b)
    close = np.isclose(a, b, rtol=1e-9, atol=0.0) | (np.isinf(a) & np.isinf(b) & (a == b))
    return bool(a.shape == b.shape and np.all(both_nan | close))


def summarise(runs: dict[str, list[dict]]) -> dict:
    """Per map: each side's per-run figures and the new/old ratios (medians over runs)."""
    out: dict[str, dict] = {}
    maps = [m["map"] for m in runs["old"][0]["maps"]]
    for name in maps:
        side = {k: [next(m for m in r["maps"] if m["map"] == name) for r in v]
                for k, v in runs.items()}
        row: dict = {}
        for k, ms in side.items():
            row[k] = {"hophy_median_ms": [m["hophy_ms"]["median"] for m in ms],
                      "hophy_p95_ms": [m["hophy_ms"]["p95"] for m in ms],
                      "oracle_median_ms": [m["oracle_ms"]["median"] for m in ms],
                      "speedup": [m["speedup_median_of_ratios"] for m in ms],
                      "planner_init_s": [m["planner_init_s"] for m in ms]}
        ref = _costs(side["old"][0])
        row["costs_equal"] = all(_same(ref, _costs(m)) for ms in side.values() for m in ms)
        for stat in ("hophy_median_ms", "hophy_p95_ms", "oracle_median_ms"):
            row[f"new_over_old_{stat}"] = (statistics.median(row["new"][stat])
                                           / statistics.median(row["old"][stat]))
        out[name] = row
    return out


def table(summary: dict) -> str:
    lines = []
    for name, row in summary.items():
        lines.append(f"{name}: costs equal pair by pair in every run: {row['costs_equal']}")
        for k in ("old", "new"):
            r = row[k]
            lines.append(f"  {k}: HOPHY median {' '.join(f'{x:.2f}' for x in r['hophy_median_ms'])}"
                         f" | p95 {' '.join(f'{x:.1f}' for x in r['hophy_p95_ms'])}"
                         f" | oracle median {' '.join(f'{x:.1f}' for x in r['oracle_median_ms'])}"
                         f" | speed-up {' '.join(f'{x:.1f}' for x in r['speedup'])}")
        lines.append(f"  new/old (median over runs): HOPHY median "
                     f"{row['new_over_old_hophy_median_ms']:.3f}, p95 "
                     f"{row['new_over_old_hophy_p95_ms']:.3f}, oracle median "
                     f"{row['new_over_old_oracle_median_ms']:.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old", required=True, help="git revision A (e.g. a commit)")
    ap.add_argument("--new", default="HEAD", help="git revision B")
    ap.add_argument("--maps", nargs="+", default=["gardiner", "zion"])
    ap.add_argument("--pairs", type=int, default=90)
    ap.add_argument("--runs", type=int, default=5, help="counted runs per side")
    ap.add_argument("--work", default=str(ROOT / "results" / "ab"),
                    help="folder for the worktrees, stores and results")
    ap.add_argument("--out", default=str(ROOT / "results" / "ab_paths.json"))
    a = ap.parse_args(argv)
    if a.runs < 1:
        ap.error("--runs must be at least 1")
    work = Path(a.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    trees = {"old": _worktree(a.old, work), "new": _worktree(a.new, work)}
    runs: dict[str, list[dict]] = {"old": [], "new": []}
    for i in range(a.runs + 1):  # run 0 warms up (kernels compiled, stores built)
        for side, tree in trees.items():
            t = time.perf_counter()
            res = _run(tree, a.maps, a.pairs, work / f"stores-{side}", work / f"{side}-{i}.json")
            print(f"[{side} run {i}{' (warm-up)' if i == 0 else ''}] {time.perf_counter() - t:.0f} s, "
                  f"load {os.getloadavg()[0]:.2f}", file=sys.stderr, flush=True)
            if i:
                runs[side].append(res)
    summary = summarise(runs)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"old": a.old, "new": a.new, "maps": a.maps, "pairs": a.pairs,
                               "runs": a.runs, "summary": summary,
                               "command": " ".join(sys.argv)}, indent=1))
    print(table(summary))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
