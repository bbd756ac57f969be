"""A/B of search-kernel variants: the written-out copies against the shared helpers.

Both sides run in one process on the same data.  The "written" side is ``planner/kernels/``
as of a git revision (default :data:`WRITTEN_REV`, the tree before the helpers were shared),
imported as a separate package from a scratch directory; the "shared" side is the working
tree's ``planner.kernels`` (or another revision with ``--shared REV``).  Each case calls the
kernels where the library calls them (``planner.search.astar`` / ``dijkstra``,
``planner.bidirectional.bidirectional_astar``, ``MLPCostModel.directed_costs`` /
``cell_costs``) by pointing the call site's kernel module at one side or the other; kernels
that are only called from other kernels are called directly.

Data: the gardiner map, jackal's MLP costs on the whole grid (dry, nothing blocked).  Every
case is run once per side as a warm-up (numba compile excluded), then ``--repeats`` times
per side, alternating A, B, B, A, ... so that drifting load hits both alike.  Reported: the
median wall time of each side and the ratio shared / written (> 1: shared is slower).  The
two sides' outputs are compared on the warm-up run.

    python benchmarks/bench_kernel_variants.py                 # table + results/kernel_variants.json
    python benchmarks/bench_kernel_variants.py --repeats 31 --cases dijkstra astar
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: The tree whose kernels still had each copy written out.
WRITTEN_REV = "93c95c2"
SCRATCH = Path(os.environ.get("TMPDIR", "/tmp")) / "hophy_kernel_variants"
KERNEL_FILES = ("baselines", "bidir", "corridor", "cost", "graph", "heap", "layers", "matrix",
                "search")
#: Kernel files that later revisions import from the ones above (copied where the revision
#: has them).
HELPER_FILES = ("cuts", "intrinsics")


# ----------------------------------------------------------------------------- the two sides


def kernels_at(rev: str) -> dict[str, Any]:
    """``planner/kernels`` at ``rev`` imported as its own package (``"WORKTREE"``: the
    installed ``planner.kernels``).  Files are rewritten only when they change, so numba's
    on-disk cache stays valid between runs."""
    if rev == "WORKTREE":
        return {f: importlib.import_module(f"planner.kernels.{f}") for f in KERNEL_FILES}
    sha = subprocess.run(["git", "rev-parse", "--short=10", rev], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout.strip()
    pkg = f"kv_{sha}"
    where = SCRATCH / pkg
    where.mkdir(parents=True, exist_ok=True)
    for f in ("__init__",) + KERNEL_FILES + HELPER_FILES:
        shown = subprocess.run(["git", "show", f"{sha}:planner/kernels/{f}.py"], cwd=ROOT,
                               check=f not in HELPER_FILES, capture_output=True, text=True)
        if shown.returncode != 0:
            continue  # a helper this revision does not have (nor import)
        text = shown.stdout
        dest = where / f"{f}.py"
        if not dest.exists() or dest.read_text() != text:
            dest.write_text(text)
    if str(SCRATCH) not in sys.path:
        sys.path.insert(0, str(SCRATCH))
    return {f: importlib.import_module(f"{pkg}.{f}") for f in KERNEL_FILES}


class Swap:
    """Points the library's call sites at one side's kernel modules."""

    def __init__(self, mods: dict[str, Any]) -> None:
        self.mods = mods

    def __enter__(self) -> dict[str, Any]:
        import agents.costmodel as cm
        import planner.bidirectional as pb
        import planner.search as ps

        self._saved = (ps.K, pb.K, pb.KB, cm.K)
        ps.K = pb.K = self.mods["search"]
        pb.KB = self.mods["bidir"]
        cm.K = self.mods["cost"]
        return self.mods

    def __exit__(self, *exc: object) -> None:
        import agents.costmodel as cm
        import planner.bidirectional as pb
        import planner.search as ps

        ps.K, pb.K, pb.KB, cm.K = self._saved


# ----------------------------------------------------------------------------- data


class Data:
    """gardiner, jackal: costs, random segments and query pairs, a CSR copy of the grid."""

    def __init__(self, seed: int = 7) -> None:
        from agents.costmodel import MLPCostModel
        from agents.vehicles import get_agent, rain_friction_factor
        from hophy_store.maps import load_map
        from planner.costs import CellInputs

        t = load_map("gardiner")
        self.shape = t.grid.shape
        h, w = self.shape
        self.cell_m = float(t.grid.cell_size_m)
        self.inputs = CellInputs(
            grid=t.grid, elevation_m=t.elevation_m, landcover=t.landcover,
            roughness=np.nan_to_num(t.roughness), valid=t.valid,
            friction=rain_friction_factor(t.landcover, "dry"),
            blocked=np.zeros(self.shape, dtype=bool))
        self.agent = get_agent("jackal")
        self.model = MLPCostModel()
        self.lower_bound = self.model.lower_bound(self.agent)
        self.costs3 = self.model.directed_costs(self.inputs, self.agent)
        self.costs = np.ascontiguousarray(self.costs3.reshape(8, h * w))
        rng = np.random.default_rng(seed)
        ok = np.flatnonzero(np.isfinite(self.costs).any(axis=0))
        self.valid_cells = ok
        self.cell_set = np.sort(rng.choice(h * w, size=(h * w) // 10, replace=False)).astype(np.int64)
        # segments: random valid start, random offset up to 60 cells
        m = 20000
        a = rng.choice(ok, size=m)
        src = np.stack(divmod(a, w), axis=1).astype(np.int64)
        off = rng.integers(-60, 61, size=(m, 2))
        dst = np.clip(src + off, 0, [h - 1, w - 1]).astype(np.int64)
        self.seg_src, self.seg_dst = src, dst
        self.free = np.isfinite(self.costs).any(axis=0).astype(np.uint8)
        # one-to-all sources and query pairs among cells the centre reaches both ways
        from planner.kernels.matrix import reachable
        centre = int(ok[np.argmin(np.abs(ok - (h // 2) * w - w // 2))])
        self.centre = centre
        both = np.flatnonzero(reachable(self.costs, h, w, centre, False)
                              & reachable(self.costs, h, w, centre, True))
        pairs = []
        while len(pairs) < 12:
            s, g = rng.choice(both, size=2)
            if abs(s // w - g // w) + abs(s % w - g % w) > (h + w) // 3:
                pairs.append((divmod(int(s), w), divmod(int(g), w)))
        self.pairs = pairs
        # the grid as a CSR graph (8-neighbour moves), for the graph kernels
        src_e, dst_e, wt = [], [], []
        from hophy_store.grid import DIR_DC, DIR_DR
        rr, cc = np.divmod(np.arange(h * w), w)
        for k in range(8):
            vr, vc = rr + DIR_DR[k], cc + DIR_DC[k]
            keep = (vr >= 0) & (vr < h) & (vc >= 0) & (vc < w) & np.isfinite(self.costs[k])
            src_e.append(np.flatnonzero(keep))
            dst_e.append((vr * w + vc)[keep])
            wt.append(self.costs[k][keep].astype(np.float64))
        from planner.kernels.graph import to_csr
        self.indptr, self.indices, self.weights, _ = to_csr(
            h * w, np.concatenate(src_e), np.concatenate(dst_e), np.concatenate(wt))
        (sr, sc), (gr, gc) = pairs[0]
        self.g_src, self.g_dst = int(sr * w + sc), int(gr * w + gc)
        self.landmarks = None

    def tables(self):
        if self.landmarks is None:
            from planner.search import Landmarks
            self.landmarks = Landmarks.build(self.costs, self.shape, 8, progress=False)
        return self.landmarks


# ----------------------------------------------------------------------------- cases


def _cases(d: Data) -> dict[str, tuple[str, Callable[[dict[str, Any]], Any]]]:
    """name -> (the pair it measures, fn(kernel modules) -> comparable output)."""
    h, w = d.shape

    def segments(k):
        return k["baselines"].segments_cost_serial(d.costs, w, d.seg_src, d.seg_dst)

    def guide(k):
        return k["baselines"].segments_guide_cost_serial(d.costs, w, d.free, d.seg_src,
                                                         d.seg_dst, 50.0)

    def cells(k):
        return np.concatenate([k["baselines"].segment_cells(*d.seg_src[i], *d.seg_dst[i])
                               for i in range(2000)])

    def graph_route(k):
        one = np.array([d.g_src]), np.zeros(1)
        two = np.array([d.g_dst]), np.zeros(1)
        return k["baselines"].graph_route(d.indptr, d.indices, d.weights, *one, *two)

    def csr_astar(k):
        n = d.indptr.shape[0] - 1
        return k["graph"].csr_astar(d.indptr, d.indices, d.weights, np.ones(n, np.bool_),
                                    np.zeros(n), np.array([d.g_src]), np.array([d.g_dst]))

    def dijkstra(k):
        from planner.search import dijkstra as dj
        rc = np.array(divmod(d.centre, w))
        return dj(d.costs, d.shape, rc), dj(d.costs, d.shape, rc, reverse=True)

    def dijkstra_heap(k):
        empty = np.empty(0, np.uint8)
        src = np.array([d.centre])
        ks = k["search"]
        return (ks._dijkstra_heap(ks.search_layout(d.costs, h, w, False), h, w, src, empty,
                                  False),
                ks._dijkstra_heap(ks.search_layout(d.costs, h, w, True), h, w, src, empty,
                                  True))

    def reachable(k):
        return (k["matrix"].reachable(d.costs, h, w, d.centre, False),
                k["matrix"].reachable(d.costs, h, w, d.centre, True))

    def astar(k):
        from planner.search import SearchWorkspace
        from planner.search import astar as a
        ws = SearchWorkspace(h * w)
        return [a(d.costs, d.shape, s, g, cell_size_m=d.cell_m, lower_bound=d.lower_bound,
                  workspace=ws).cost for s, g in d.pairs]

    def bidir(k):
        from planner.bidirectional import BidirectionalSearch, bidirectional_astar
        out_cm = d.out_cm
        bs = BidirectionalSearch(h * w)
        try:
            return [bidirectional_astar(out_cm, d.shape, s, g, cell_size_m=d.cell_m,
                                        lower_bound=d.lower_bound, landmarks=d.tables(),
                                        search=bs).cost for s, g in d.pairs]
        finally:
            bs.close()

    def window_costs(k):
        return d.model.directed_costs(d.inputs, d.agent)

    def cell_costs(k):
        return d.model.cell_costs(d.inputs, d.agent, d.cell_set)

    return {
        "segments_cost": ("baselines.py segment_cost ~ segment_guide_cost ~ _advance", segments),
        "segments_guide_cost": ("baselines.py segment_guide_cost ~ segment_cost", guide),
        "segment_cells": ("baselines.py segment_cells (Bresenham step)", cells),
        "graph_route": ("baselines.py graph_route ~ graph.py csr_astar (route chain)", graph_route),
        "csr_astar": ("graph.py csr_astar ~ baselines.py graph_route (route chain)", csr_astar),
        "dijkstra": ("search.py _dijkstra_buckets ~ _dijkstra_heap (edge)", dijkstra),
        "dijkstra_heap": ("search.py _dijkstra_heap ~ _dijkstra_buckets (edge, pop)", dijkstra_heap),
        "reachable": ("matrix.py reachable ~ search.py Dijkstra (edge)", reachable),
        "astar": ("search.py astar_run ~ bidir.py bidir_run (pop)", astar),
        "bidir": ("bidir.py bidir_run ~ search.py astar_run (pop)", bidir),
        "window_costs": ("cost.py window_costs ~ cell_costs (queue a move)", window_costs),
        "cell_costs": ("cost.py cell_costs ~ window_costs (queue a move)", cell_costs),
    }


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    return a == b or (a != a and b != b)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--written", default=WRITTEN_REV, help="revision of the written-out kernels")
    ap.add_argument("--shared", default="WORKTREE", help="revision of the shared kernels")
    ap.add_argument("--repeats", type=int, default=15, help="timed runs per side (>= 15)")
    ap.add_argument("--cases", nargs="*", default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "kernel_variants.json")
    args = ap.parse_args()

    sides = {"written": kernels_at(args.written), "shared": kernels_at(args.shared)}
    print("loading gardiner and its costs ...", file=sys.stderr, flush=True)
    d = Data()
    from planner.bidirectional import cell_major_costs
    d.out_cm = cell_major_costs(d.costs, d.shape)
    cases = _cases(d)
    names = args.cases or list(cases)
    rows = []
    for name in names:
        what, fn = cases[name]
        outs = {}
        for side, mods in sides.items():  # warm-up: compile (or load the cache) and check
            with Swap(mods):
                outs[side] = fn(mods)
        same = _same(outs["written"], outs["shared"])
        times: dict[str, list[float]] = {"written": [], "shared": []}
        order = ("written", "shared")
        for i in range(args.repeats):
            for side in (order if i % 2 == 0 else order[::-1]):
                with Swap(sides[side]):
                    t0 = time.perf_counter()
                    fn(sides[side])
                    times[side].append(time.perf_counter() - t0)
        mw = statistics.median(times["written"])
        ms = statistics.median(times["shared"])
        row = {"case": name, "pair": what, "written_ms": mw * 1e3, "shared_ms": ms * 1e3,
               "ratio": ms / mw, "same_output": same, "repeats": args.repeats,
               "written_all_ms": [t * 1e3 for t in times["written"]],
               "shared_all_ms": [t * 1e3 for t in times["shared"]]}
        rows.append(row)
        print(f"{name:20s} written {row['written_ms']:9.2f} ms  shared {row['shared_ms']:9.2f} ms"
              f"  ratio {row['ratio']:.3f}  same={same}", file=sys.stderr, flush=True)

    print("\n| case | pair | written ms | shared ms | shared / written | same output |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['pair']} | {r['written_ms']:.2f} | {r['shared_ms']:.2f} | "
              f"{r['ratio']:.3f} | {'yes' if r['same_output'] else 'NO'} |")
    load = os.getloadavg()
    meta = {"date": _dt.date.today().isoformat(), "written_rev": args.written,
            "shared_rev": args.shared, "repeats": args.repeats, "map": "gardiner",
            "agent": "jackal", "python": platform.python_version(),
            "loadavg_after": load, "cpus": os.cpu_count()}
    print(f"\n{meta['date']}, {args.repeats} alternating runs per side, load average after "
          f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
