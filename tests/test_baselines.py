"""Baselines on the real gardiner map with the shipped cost model, as planners of their own
(prepare / query / clear): they find FEASIBLE paths scored with the shared directed costs,
report failure behind a wall, re-prepare after a change set, keep their state per planner,
and (RRT) repeat exactly for a seed; the method registry answers every method; the
evaluation harness runs end to end at a tiny scale."""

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
from planner.methods import BASELINES, METHODS, MethodRunner, get_method, query_with
from planner.path import Status

#: (start, goal) cells on gardiner: short, medium and long trips on the same river bank.
PAIRS = (((300, 60), (330, 110)), ((260, 40), (340, 200)), ((120, 200), (40, 330)))
WALL_COL = 200
BASELINE_CLASSES = {name: METHODS[name].baseline for name in BASELINES}


@pytest.fixture(scope="module")
def cost_model():
    from agents.costmodel import MLPCostModel

    return MLPCostModel()


@pytest.fixture(scope="module")
def planner(catalog_store, cost_model):
    from planner import Planner

    p = Planner(catalog_store, cost_model, "jackal")
    p.costs.ensure_all()
    return p


@pytest.fixture(scope="module")
def runner(planner):
    """One runner for the module: each baseline is prepared once and reused."""
    return MethodRunner(planner)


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


def _scipy_distances(costs: np.ndarray, shape: tuple[int, int], source: tuple[int, int]
                     ) -> np.ndarray:
    """scipy Dijkstra over the directed move graph of ``costs`` ((8, H*W)), from ``source``;
    (H*W,) float64 distances."""
    h, w = shape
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
    return dijkstra(g, indices=source[0] * w + source[1])


def _usable(planner, rc) -> bool:
    return planner.check_endpoint(rc, "start") is None


def _check_found(planner, p, s, g, method: str) -> None:
    """A baseline's path: FEASIBLE, from s to g, cost finite and equal to the sum of the
    planner's directed costs of its moves."""
    assert p.status is Status.FEASIBLE and p.feasible and p.method == method
    assert tuple(p.cells[0]) == s and tuple(p.cells[-1]) == g
    assert np.isfinite(p.cost) and p.stats["optimal"] is False
    ref = _independent_cost(planner.costs.costs, planner.grid.width, p.cells)
    assert p.cost == pytest.approx(ref, rel=1e-9)


def test_registry_names_every_method_once():
    assert list(METHODS) == ["hophy", "astar", "clear", "prm", "rrtstar", "rrtconnect"]
    assert BASELINES == ("clear", "prm", "rrtstar", "rrtconnect")
    for name, m in METHODS.items():
        assert m.name == name and m.label and m.certified == (name in ("hophy", "astar"))
        if m.is_baseline:
            assert m.baseline.method == name
    with pytest.raises(InputError, match="unknown method 'dstar'"):
        get_method("dstar")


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


@pytest.mark.parametrize("method", BASELINES)
def test_baseline_finds_scored_paths(planner, runner, method):
    found = 0
    for s, g in PAIRS:
        assert _usable(planner, s) and _usable(planner, g)
        oracle = runner.query("astar", s, g)
        assert oracle.status is Status.EXACT and oracle.feasible
        p = runner.query(method, s, g, seed=1)
        assert p.status in (Status.FEASIBLE, Status.NO_PATH)
        if not p.feasible:
            assert method in ("rrtstar", "clear"), f"{method} failed on {s}->{g}"
            continue
        found += 1
        _check_found(planner, p, s, g, method)
        assert p.cost >= oracle.cost * (1 - 1e-9), "below the exact optimum"
        assert p.length_m > 0
    assert found >= 2, f"{method} found only {found} of {len(PAIRS)} paths"


def test_certified_methods_are_exact_baselines_feasible(runner):
    """HOPHY and the oracle answer EXACT, the baselines FEASIBLE; all count as a path and
    the status dumps as its plain name."""
    s, g = PAIRS[1]
    got = {m: runner.query(m, s, g, seed=1) for m in METHODS}
    for m, p in got.items():
        want = Status.EXACT if METHODS[m].certified else Status.FEASIBLE
        assert p.status is want and p.feasible, (m, p.status)
        d = json.loads(json.dumps(p.to_dict()))
        assert d["status"] == want.value and type(p.to_dict()["status"]) is str
        assert d["feasible"] is True and d["cost"] == pytest.approx(p.cost)
        assert p.cost >= got["astar"].cost * (1 - 1e-9)
    assert got["hophy"].cost == pytest.approx(got["astar"].cost, rel=1e-9)
    assert Status.FEASIBLE == "FEASIBLE" and f"{Status.EXACT}" == "EXACT"
    assert json.dumps([Status.NO_PATH]) == '["NO_PATH"]'


def test_prm_refinement_never_worse_than_its_roadmap(runner):
    checked = 0
    for s, g in PAIRS:
        p = runner.query("prm", s, g)
        assert p.feasible
        if p.stats["roadmap_feasible"]:  # the roadmap path itself is in the corridor
            assert p.cost <= p.stats["roadmap_true_cost"] * (1 + 1e-9)
            checked += 1
        else:
            assert p.stats["roadmap_true_cost"] is None
    assert checked >= 1


@pytest.mark.parametrize("method", BASELINES)
def test_baseline_reports_no_path_behind_a_wall(walled, method):
    s, g = (200, 60), (200, 330)
    assert walled.query(s, g, method="astar").status == Status.NO_PATH
    p = query_with(walled, method, s, g)
    assert p.status is Status.NO_PATH and not p.feasible and p.message


def test_wall_really_separates(walled):
    """Independent check of the walled case: scipy finds no path across the wall."""
    w = walled.grid.width
    d = _scipy_distances(walled.costs.costs, walled.grid.shape, (200, 60))
    assert np.isinf(d[200 * w + 330]) and np.isfinite(d[200 * w + 100])


@pytest.mark.parametrize("method", ("rrtstar", "rrtconnect"))
def test_rrt_is_deterministic_for_a_seed(runner, method):
    s, g = PAIRS[1]
    a = runner.query(method, s, g, seed=7)
    b = runner.query(method, s, g, seed=7)
    c = runner.query(method, s, g, seed=8)
    assert a.status == b.status
    assert np.array_equal(a.cells, b.cells) and a.cost == b.cost
    assert [t["cost"] for t in a.stats["attempts"]] == [t["cost"] for t in b.stats["attempts"]]
    assert len(a.stats["attempts"]) == 3
    assert not (np.array_equal(a.cells, c.cells) and a.cost == c.cost)


def test_bad_requests(planner, runner):
    with pytest.raises(InputError, match="unknown method"):
        runner.query("dstar", PAIRS[0][0], PAIRS[0][1])
    with pytest.raises(InputError, match="unknown method 'prm' for Planner.query"):
        planner.query(PAIRS[0][0], PAIRS[0][1], method="prm")  # the planner knows no baselines
    with pytest.raises(InputError, match="not a baseline"):
        runner.baseline("hophy")
    with pytest.raises(InputError, match="PRMConfig"):
        BASELINE_CLASSES["prm"](planner, BASELINE_CLASSES["clear"].config_type())
    with pytest.raises(InputError, match="variant"):
        from planner.baselines import RRT_CONNECT

        BASELINE_CLASSES["rrtstar"](planner, RRT_CONNECT)
    water = tuple(int(x) for x in np.argwhere(planner.inputs.landcover == 8)[0])
    p = runner.query("clear", water, PAIRS[0][1])
    assert p.status is Status.INVALID_START and p.method == "clear" and not p.feasible
    p = runner.query("prm", PAIRS[0][0], (-1, 5))
    assert p.status is Status.INVALID_GOAL
    same = runner.query("rrtstar", PAIRS[0][0], PAIRS[0][0])
    assert same.status is Status.FEASIBLE and same.cost == 0.0 and len(same.cells) == 1
    # the baselines read map and lon/lat points as the planner does
    s, g = PAIRS[0]
    xs, ys = planner.grid.cell_to_map(np.array([s[0], g[0]]), np.array([s[1], g[1]]))
    by_map = runner.query("prm", (xs[0], ys[0]), (xs[1], ys[1]), crs="map")
    assert np.array_equal(by_map.cells, runner.query("prm", s, g).cells)


@pytest.mark.parametrize("method", BASELINES)
def test_baseline_prepare_query_clear(planner, method):
    """The OMPL-style cycle on a baseline class of its own: prepare builds, a second
    prepare is free, queries reuse the structure, clear drops it and the next query
    builds it again (reported as prepare_ms) with the same answer."""
    cls = BASELINE_CLASSES[method]
    b = cls(planner)
    assert b.method == method and not b.prepared and not b.current
    assert b.prepare() > 0.0 and b.prepared and b.current
    assert b.prepare() == 0.0
    s, g = PAIRS[1]
    first = b.query(s, g, seed=2)
    assert "prepare_ms" not in first.stats
    if first.feasible:
        _check_found(planner, first, s, g, method)
    b.clear()
    assert not b.prepared and not b.current
    assert getattr(b, {"clear": "graph", "prm": "roadmap"}.get(method, "cells")) is None
    again = b.query(s, g, seed=2)
    assert b.current and again.stats["prepare_ms"] > 0
    assert again.status == first.status and np.array_equal(again.cells, first.cells)
    assert again.cost == first.cost or not first.feasible


def _store_poly(grid, r0: int, c0: int, r1: int, c1: int):
    """A shapely box in the store CRS over cell rows [r0, r1) and cols [c0, c1)."""
    from shapely.geometry import box

    a, _, x0, _, e, y0 = grid.transform
    return box(x0 + c0 * a, y0 + r1 * e, x0 + c1 * a, y0 + r0 * e)


def test_baselines_reprepare_after_a_blockage(catalog_store, cost_model, tmp_path):
    """A real Block across the route, through the Updater on a copied store and
    ``Planner.apply``: every baseline notices the new context and re-prepares (CLEAR and
    PRM re-score the structure they built, the RRTs drop the blocked cells from their
    samples); paths found afterwards avoid the blocked cells, are scored on the new costs
    and cost at least the exact optimum (scipy's Dijkstra and the oracle).  A second
    planner that did not apply the change keeps its baselines as they were."""
    from hophy_store.store import open_store
    from hophy_store.updates import Area, Block, Updater
    from planner import Planner

    work = tmp_path / "block.duckdb"
    shutil.copy(catalog_store, work)
    s, g = PAIRS[1]
    with open_store(work, write=True) as st:
        p = Planner(st, cost_model, "jackal")
        other = Planner(st, cost_model, "jackal")  # stays at the dry state
        runner, others = MethodRunner(p), MethodRunner(other)
        dry = {m: runner.query(m, s, g, seed=1) for m in BASELINES}
        for m in BASELINES:
            others.prepare(m)
        structures = {"clear": runner.baseline("clear").graph,
                      "prm": runner.baseline("prm").roadmap}
        route = runner.query("hophy", s, g).cells
        r, c = (int(v) for v in route[len(route) // 2])
        cs = Updater(st).apply(Block(Area(_store_poly(p.grid, r - 8, c - 8, r + 9, c + 9))))
        p.apply(cs)
    blocked = p.inputs.blocked
    assert blocked[route[:, 0], route[:, 1]].any(), "the blockage must cut the dry route"
    for m in BASELINES:
        assert not runner.baseline(m).current, m  # the context changed under it
        assert others.baseline(m).current, m  # the other planner's baselines did not notice
    oracle = runner.query("astar", s, g)
    assert oracle.status is Status.EXACT
    d = _scipy_distances(p.costs.costs, p.grid.shape, s)[g[0] * p.grid.width + g[1]]
    assert oracle.cost == pytest.approx(d, rel=1e-9)
    assert not blocked[oracle.cells[:, 0], oracle.cells[:, 1]].any()
    found = 0
    for m in BASELINES:
        wet = runner.query(m, s, g, seed=1)
        assert runner.baseline(m).current and wet.stats["prepare_ms"] > 0, m
        assert wet.status in (Status.FEASIBLE, Status.NO_PATH), m
        if wet.feasible:
            found += 1
            _check_found(p, wet, s, g, m)
            assert not blocked[wet.cells[:, 0], wet.cells[:, 1]].any(), m
            assert wet.cost >= d * (1 - 1e-9) and wet.cost >= oracle.cost * (1 - 1e-9), m
        if dry[m].feasible and blocked[dry[m].cells[:, 0], dry[m].cells[:, 1]].any():
            assert not np.array_equal(wet.cells, dry[m].cells), m
    assert found >= 2
    # re-prepared in place: the same graph and roadmap, re-scored on the new costs
    assert runner.baseline("clear").graph is structures["clear"]
    assert runner.baseline("prm").roadmap is structures["prm"]
    flat = np.flatnonzero(blocked.ravel())
    for m in ("rrtstar", "rrtconnect"):
        assert not np.isin(flat, runner.baseline(m).cells).any(), m
        assert np.isin(flat, others.baseline(m).cells).any(), m


def test_two_planners_do_not_share_baseline_state(planner, walled):
    """Baselines of two planners (and of two runners on one planner) are separate objects
    with separate state: preparing one prepares nothing of the other, and each answers on
    its own planner's costs."""
    a, b = MethodRunner(planner), MethodRunner(walled)
    s, g = (200, 60), (200, 330)  # across the wall
    for m in ("clear", "prm"):
        ba, bb = a.baseline(m), b.baseline(m)
        assert ba is not bb and ba.planner is planner and bb.planner is walled
        ba.prepare()
        assert ba.current and not bb.prepared
    assert a.free is not b.free and a.free.get().size > b.free.get().size
    assert a.query("prm", s, g).feasible
    assert b.query("prm", s, g).status is Status.NO_PATH
    c = MethodRunner(planner)
    assert c.baseline("prm") is not a.baseline("prm") and not c.baseline("prm").prepared
    a.clear()
    assert not a.baseline("prm").prepared and b.baseline("prm").prepared


def test_reweight_follows_cost_changes(catalog_store, cost_model):
    """After the costs rise (rain applied through a change set) a prepared CLEAR graph
    re-scores its edges: reported costs still equal the sum along the path."""
    from hophy_store.store import open_store
    from hophy_store.updates import Rain, Updater
    from planner import Planner
    from planner.baselines import ClearPlanner

    work = catalog_store.parent / "rain.duckdb"
    shutil.copy(catalog_store, work)
    with open_store(work, write=True) as st:
        p = Planner(st, cost_model, "jackal")
        clear = ClearPlanner(p)
        s, g = PAIRS[0]
        dry = clear.query(s, g)
        p.apply(Updater(st).apply(Rain("medium")))
        assert not clear.current
        wet = clear.query(s, g)
    assert dry.feasible and wet.feasible and clear.current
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
            want = ("EXACT",) if METHODS[meth].certified else ("FEASIBLE", "NO_PATH")
            assert row[meth]["status"] in want, (meth, row[meth])
            if row[meth]["status"] != "NO_PATH":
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
