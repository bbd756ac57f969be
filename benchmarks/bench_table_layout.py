"""Warm searches on landmark tables laid out by block against one row of all landmarks per cell.

    python benchmarks/bench_table_layout.py --store results/stores/zion-fine.duckdb
        [--seeds 0,1,2] [--pairs 21] [--reps 2] [--rows-rev 2255322] [--out results/layout.json]

Both sides run in one process, on the same planner's costs and the same search workspace,
alternating pair by pair, so that drifting load and the page cache hit both alike:

- **blocks**: the library as it is, its tables (format 3);
- **cell rows**: the same entries copied into one row of all landmarks per cell (table
  format 2, ``(H*W, L)``), searched with the kernels of ``--rows-rev`` (the last revision
  that read that layout), imported as their own package by
  ``bench_kernel_variants.kernels_at`` and swapped in at the library's call sites.

Both sides are timed alike, around the search's driver
(``BidirectionalSearch.run``) on validated input.  The first round warms up and is not
counted.  Every pair's cost must be equal on both
sides.  Prints each side's median, p95 and worst search ms, the median of the per-pair
ratios blocks / rows and the ratio of the summed times (below 1: blocks are faster), and
the MB of each side's table files resident in the process after the searches (the pages
they touched), and writes them as JSON.  The best case (every tile ready, the pairs seen).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

#: The last revision whose kernels read landmark tables one row of all landmarks per cell.
ROWS_REV = "2255322"


def resident_mb(paths: list[Path]) -> float:
    """MB of this process's mappings of ``paths`` resident now (``Rss`` in
    ``/proc/self/smaps``): the table pages the searches touched."""
    names = {str(p) for p in paths}
    total = 0
    current = None
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split()
            if head and "-" in head[0] and len(head) >= 5:
                current = head[5] if len(head) > 5 else None
            elif current in names and line.startswith("Rss:"):
                total += int(head[1])
    return total / 1024


def _mapped_copy(arr: np.ndarray, folder: Path, name: str) -> np.ndarray:
    """``arr`` written to ``folder`` and memory-mapped back, as a planner maps its tables:
    both sides then read file pages of the same kind (an in-memory copy would get huge pages
    that the mapped files do not)."""
    path = folder / f"{name}.npy"
    np.save(path, arr)
    return np.load(path, mmap_mode="c")


class RowTables:
    """The planner's tables with their entries one row of all landmarks per cell: what the
    kernels of :data:`ROWS_REV` read (the attributes and methods their driver uses)."""

    def __init__(self, lm, folder: Path) -> None:
        from planner.search import cell_slots

        blocks, slots = cell_slots(lm.shape)
        self.shape = lm.shape
        self.fwd_cells = _mapped_copy(lm.fwd_cells[blocks, :, slots], folder, "rows.fwd")
        self.rev_cells = _mapped_copy(lm.rev_cells[blocks, :, slots], folder, "rows.rev")
        self.quant = lm.quant
        self.meta = lm.meta

    def finite_max(self) -> float:
        return float(self.meta["finite_max"])

    def quantum_max(self) -> float:
        return float(self.meta["quantum_max"])


def _blocks_copy(lm, folder: Path):
    """The planner's tables as they are, written beside the rows' copy and mapped alike."""
    from planner.search import Landmarks

    return Landmarks(lm.shape, lm.cells, _mapped_copy(lm.fwd_cells, folder, "blocks.fwd"),
                     _mapped_copy(lm.rev_cells, folder, "blocks.rev"), lm.quant, lm.build_s,
                     lm.meta)


def run(store: str, agent: str, seeds: list[int], n_pairs: int, reps: int,
        rows_rev: str) -> dict:
    from agents.costmodel import MLPCostModel
    from bench_contexts import pairs_in_largest_scc
    from bench_kernel_variants import kernels_at
    from hophy_store.mapped import advise
    from planner import Planner

    planner = Planner(store, MLPCostModel(), agent)
    if planner.landmarks is None:
        raise SystemExit(f"{store} has no landmark tables for {agent}: run `hophy prepare`")
    pairs = np.concatenate([pairs_in_largest_scc(planner, n_pairs, s)[0] for s in seeds])
    with tempfile.TemporaryDirectory(dir=Path(store).resolve().parent,
                                     prefix=".table-layout-") as tmp:
        folder = Path(tmp)
        lm = _blocks_copy(planner.landmarks, folder)
        rows = RowTables(planner.landmarks, folder)
        for tab in (lm.fwd_cells, lm.rev_cells, rows.fwd_cells, rows.rev_cells):
            advise(tab, "MADV_DONTNEED")  # what np.save left mapped: nothing resident yet
        res = _alternate(planner, pairs, lm, rows, kernels_at(rows_rev), store, agent, seeds,
                         reps, rows_rev)
        res["tables_resident_mb"] = {
            side: resident_mb([folder / f"{side}.{d}.npy" for d in ("fwd", "rev")])
            for side in ("blocks", "rows")}
        return res


def _alternate(planner, pairs, lm, rows, old, store, agent, seeds, reps, rows_rev) -> dict:
    """The two sides, pair by pair in alternating order; the figures."""
    from bench_kernel_variants import Swap, kernels_at
    from harness import alternating, stats
    from planner.search import _lower_bound

    shape = planner.grid.shape
    w = shape[1]
    ws = planner._bidir
    out_cm = planner.costs.search_costs()
    h_params = _lower_bound(planner.lower_bound, planner.grid.cell_size_m)
    budget = shape[0] * shape[1] * 16

    def side(tables, kernels: dict):
        def go(s, g):  # both sides timed alike: the search alone, on validated input
            with Swap(kernels), ws.lock:
                t = time.perf_counter()
                _status, mu, _path, _exp = ws.run(out_cm, shape, s[0] * w + s[1],
                                                  g[0] * w + g[1], h_params, tables, budget,
                                                  None)
                return 1e3 * (time.perf_counter() - t), mu
        return go

    ms = alternating(pairs, reps, {"blocks": side(lm, kernels_at("WORKTREE")),
                                   "cell rows": side(rows, old)})
    planner.close()
    a, b = np.array(ms["blocks"]), np.array(ms["cell rows"])
    return {"store": store, "agent": agent, "seeds": seeds, "pairs": int(len(pairs)),
            "reps": reps, "rows_rev": rows_rev, "search_ms": {k: stats(v) for k, v in ms.items()},
            "median_ratio": float(np.median(a / b)), "sum_ratio": float(a.sum() / b.sum())}


def main(argv: list[str] | None = None) -> int:
    from harness import add_store_pair_args, checked_seeds, write_figures

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_store_pair_args(ap, 2, "timed rounds after the warm-up")
    ap.add_argument("--rows-rev", default=ROWS_REV,
                    help=f"the revision whose kernels read cell rows (default {ROWS_REV})")
    a = ap.parse_args(argv)
    res = run(a.store, a.agent, checked_seeds(ap, a), a.pairs, a.reps, a.rows_rev)
    print(f"{res['store']} / {res['agent']}: {res['pairs']} pairs x {res['reps']}")
    for k, v in res["search_ms"].items():
        print(f"  {k:<10} median {v['median']:7.2f}  p95 {v['p95']:7.2f}  max {v['max']:7.1f} ms")
    print(f"  blocks / cell rows: median per-pair ratio {res['median_ratio']:.3f}, "
          f"summed {res['sum_ratio']:.3f}")
    mb = res["tables_resident_mb"]
    print(f"  table pages resident after the searches: blocks {mb['blocks']:.0f} MB, "
          f"cell rows {mb['rows']:.0f} MB")
    write_figures(a.out, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
