"""Baselines on the real gardiner map with the shipped cost model: they find paths, report
failure behind a wall, score their paths with the shared directed costs, and (RRT) repeat
exactly for a seed; the evaluation harness runs end to end at a tiny scale."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from hophy_store.errors import InputError
from hophy_store.grid import DIRS

METHODS = ("clear", "prm", "rrtstar", "rrtconnect")
#: (start, goal) cells on gardiner: short, medium and long trips on the same river bank.
PAIRS = (((300, 60), (330, 110)), ((260, 40), (340, 200)), ((120, 200), (40, 330)))
WALL_COL = 200


@pytest.fixture(scope="module")
def cost_model():
    from agents.costmodel import MLPCostModel

    return MLPCostModel()


@pytest.fixture(scope="module")
def catalog_store(tmp_path_factory, gardiner_terrain, gardiner_hierarchy):
    from agents.vehicles import load_catalog
    from hophy_store.store import create_store

    path = tmp_path_factory.mktemp("baselines") / "gardiner.duckdb"
    create_store(path, gardiner_terrain, gardiner_hierarchy, list(load_catalog().values()),
                 map_name="gardiner")
    return path


@pytest.fixture(scope="module")
def planner(catalog_store, cost_model):
    from planner import Planner

    p = Planner(catalog_store, cost_model, "jackal")
    p.costs.ensure_all()
    return p


@pytest.fixture(scope="module")
def walled(catalog_store, cost_model):
    """A planner whose costs forbid every move into column WALL_COL (set before any use)."""
    from planner import Planner

    p = Planner(catalog_store, cost_model, "jackal")
    p.costs.ensure_all()
    h, w = p.grid.shape
    c3 = p.costs.costs.reshape(8, h, w)
    for k, (dr, dc) in enumerate(np.asarray(DIRS).tolist()):
        src_col = WALL_COL - dc
        if 0 <= src_col < w:
            c3[k, :, src_col] = np.inf
    return p


def _independent_cost(costs: np.ndarray, width: int, cells: np.ndarray) -> float:
    """Sum of the directed move costs along ``cells``, looked up with plain numpy."""
    d = np.diff(cells, axis=0)
    assert np.abs(d).max() <= 1 and (np.abs(d).sum(axis=1) > 0).all(), "not 8-neighbour moves"
    dirs = [tuple(int(x) for x in v) for v in np.asarray(DIRS)]
    k = np.array([dirs.index((int(a), int(b))) for a, b in d])
    return float(costs[k, cells[:-1, 0] * width + cells[:-1, 1]].astype(np.float64).sum())


def _usable(planner, rc) -> bool:
    return planner.check_endpoint(rc, "start") is None


def test_segments_are_scored_cell_by_cell(planner):
    from planner.kernels import baselines as K

    rng = np.random.default_rng(3)
    h, w = planner.grid.shape
    costs = planner.costs.costs
    for _ in range(200):
        r0, r1 = rng.integers(0, h, 2)
        c0, c1 = rng.integers(0, w, 2)
        cells = K.segment_cells(r0, c0, r1, c1)
        assert tuple(cells[0]) == (r0, c0) and tuple(cells[-1]) == (r1, c1)
        assert len(cells) == max(abs(r1 - r0), abs(c1 - c0)) + 1
        got = K.segment_cost(costs, w, r0, c0, r1, c1)
        want = _independent_cost(costs, w, cells) if len(cells) > 1 else 0.0
        if np.isfinite(want):
            assert got == pytest.approx(want, rel=1e-12)
        else:
            assert got == np.inf


@pytest.mark.parametrize("method", METHODS)
def test_baseline_finds_scored_paths(planner, method):
    from planner import baselines

    found = 0
    for s, g in PAIRS:
        assert _usable(planner, s) and _usable(planner, g)
        oracle = planner.query(s, g, method="astar")
        assert oracle.feasible
        p = baselines.plan(planner, method, s, g, seed=1)
        assert p.status in ("EXACT", "NO_PATH")
        if not p.feasible:
            assert method in ("rrtstar", "clear"), f"{method} failed on {s}->{g}"
            continue
        found += 1
        assert tuple(p.cells[0]) == s and tuple(p.cells[-1]) == g
        ref = _independent_cost(planner.costs.costs, planner.grid.width, p.cells)
        assert p.cost == pytest.approx(ref, rel=1e-9)
        assert p.cost >= oracle.cost * (1 - 1e-9), "below the exact optimum"
        assert p.length_m > 0 and p.method == method
    assert found >= 2, f"{method} found only {found} of {len(PAIRS)} paths"


def test_prm_refinement_never_worse_than_its_roadmap(planner):
    from planner import baselines

    checked = 0
    for s, g in PAIRS:
        p = baselines.plan(planner, "prm", s, g)
        assert p.feasible
        if p.stats["roadmap_feasible"]:  # the roadmap path itself is in the corridor
            assert p.cost <= p.stats["roadmap_true_cost"] * (1 + 1e-9)
            checked += 1
        else:
            assert p.stats["roadmap_true_cost"] is None
    assert checked >= 1


@pytest.mark.parametrize("method", METHODS)
def test_baseline_reports_no_path_behind_a_wall(walled, method):
    from planner import baselines

    s, g = (200, 60), (200, 330)
    assert walled.query(s, g, method="astar").status == "NO_PATH"
    p = baselines.plan(walled, method, s, g)
    assert p.status == "NO_PATH" and not p.feasible and p.message


def test_wall_really_separates(walled):
    """Independent check of the walled case: scipy finds no path across the wall."""
    h, w = walled.grid.shape
    costs = walled.costs.costs
    rows, cols = np.divmod(np.arange(h * w), w)
    src, dst, wt = [], [], []
    for k, (dr, dc) in enumerate(np.asarray(DIRS).tolist()):
        r2, c2 = rows + dr, cols + dc
        ok = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w) & np.isfinite(costs[k])
        src.append(np.flatnonzero(ok))
        dst.append(r2[ok] * w + c2[ok])
        wt.append(costs[k][ok].astype(np.float64))
    g = csr_matrix((np.concatenate(wt), (np.concatenate(src), np.concatenate(dst))),
                   shape=(h * w, h * w))
    d = dijkstra(g, indices=200 * w + 60)
    assert np.isinf(d[200 * w + 330]) and np.isfinite(d[200 * w + 100])


@pytest.mark.parametrize("method", ("rrtstar", "rrtconnect"))
def test_rrt_is_deterministic_for_a_seed(planner, method):
    from planner import baselines

    s, g = PAIRS[1]
    a = baselines.plan(planner, method, s, g, seed=7)
    b = baselines.plan(planner, method, s, g, seed=7)
    c = baselines.plan(planner, method, s, g, seed=8)
    assert a.status == b.status
    assert np.array_equal(a.cells, b.cells) and a.cost == b.cost
    assert [t["cost"] for t in a.stats["attempts"]] == [t["cost"] for t in b.stats["attempts"]]
    assert len(a.stats["attempts"]) == 3
    assert not (np.array_equal(a.cells, c.cells) and a.cost == c.cost)


def test_plan_rejects_bad_requests(planner):
    from planner import baselines

    with pytest.raises(InputError, match="unknown baseline method"):
        baselines.plan(planner, "dstar", PAIRS[0][0], PAIRS[0][1])
    water = tuple(int(x) for x in np.argwhere(planner.inputs.landcover == 8)[0])
    p = baselines.plan(planner, "clear", water, PAIRS[0][1])
    assert p.status == "INVALID_START"
    p = baselines.plan(planner, "prm", PAIRS[0][0], (-1, 5))
    assert p.status == "INVALID_GOAL"
    same = baselines.plan(planner, "rrtstar", PAIRS[0][0], PAIRS[0][0])
    assert same.feasible and same.cost == 0.0


def test_reweight_follows_cost_changes(catalog_store, cost_model):
    """After the costs rise (rain applied through a change set) a prepared CLEAR graph
    re-scores its edges: reported costs still equal the sum along the path."""
    from hophy_store.store import open_store
    from hophy_store.updates import Rain, Updater
    from planner import Planner, baselines

    work = catalog_store.parent / "rain.duckdb"
    shutil.copy(catalog_store, work)
    with open_store(work, write=True) as st:
        p = Planner(st, cost_model, "jackal")
        s, g = PAIRS[0]
        dry = baselines.plan(p, "clear", s, g)
        p.apply(Updater(st).apply(Rain("medium")))
        wet = baselines.plan(p, "clear", s, g)
    assert dry.feasible and wet.feasible
    ref = _independent_cost(p.costs.costs, p.grid.width, wet.cells)
    assert wet.cost == pytest.approx(ref, rel=1e-9)
    assert wet.cost > dry.cost


# ----------------------------------------------------------------------------- harness


def _harness():
    root = Path(__file__).resolve().parents[1] / "benchmarks"
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    import harness

    return harness


def test_harness_smoke(tmp_path, catalog_store):
    """paths + init on gardiner with 3 pairs: tables, JSON and the figure are written."""
    h = _harness()
    (tmp_path / "stores").mkdir()
    shutil.copy(catalog_store, tmp_path / "stores" / "gardiner.duckdb")  # skip the build
    opts = h.RunOptions(maps=("gardiner",), pairs=3, out=tmp_path, scale=0.05)
    res = h.run(("paths", "init"), opts, echo=lambda _m: None)
    paths = json.loads((tmp_path / "paths.json").read_text())["results"][0]
    assert paths["map"] == "gardiner" and paths["pairs"] == 3
    m = paths["methods"]
    assert set(m) == set(h.PATH_METHODS)
    assert m["astar"]["success"] == m["astar"]["with_path"] == 3
    assert m["hophy"]["success_pct"] == 100.0 and m["hophy"]["dcost_pct"]["max"] < 0.5
    for meth in h.PATH_METHODS:
        for row in paths["rows"]:
            if row[meth]["status"] == "EXACT":
                assert row[meth]["cost"] >= row["astar"]["cost"] * (1 - 1e-9)
    assert (tmp_path / "paths_time_vs_length_gardiner.png").stat().st_size > 1000
    init = res["init"][0]["methods"]
    assert init["hophy"]["total_s"] > 0 and init["clear"]["structure_s"] > 0
    assert (tmp_path / "pairs_gardiner.json").exists()


@pytest.mark.slow
def test_bench_all_command(tmp_path):
    """`hophy bench all` in a real process at a tiny scale: every JSON and figure."""
    exe = shutil.which("hophy") or str(Path(sys.executable).with_name("hophy"))
    out = tmp_path / "res"
    proc = subprocess.run([exe, "bench", "all", "--maps", "gardiner", "--pairs", "3",
                           "--scale", "0.02", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in ("paths", "replan", "init", "ablation", "scaling"):
        assert (out / f"{name}.json").exists()
    for png in ("paths_time_vs_length_gardiner.png", "replan_speed_quality_gardiner.png",
                "scaling.png"):
        assert (out / png).stat().st_size > 1000
    replan = json.loads((out / "replan.json").read_text())["results"][0]
    assert [s["scenario"] for s in replan["scenarios"]] == ["light rain", "medium rain", "blocked"]
    for sc in replan["scenarios"]:
        assert sc["methods"]["hophy"]["success"] == sc["methods"]["hophy"]["with_path"]
    assert "path planning on gardiner" in proc.stdout
