"""Mission planning: matrices against per-pair planner queries, GA against the exact optimum,
makespan consistency, feasibility, replanning after a real Block update, the CLI end to end."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.mission.exact import solve_exact
from agents.mission.ga import GAConfig, evaluate, solve_ga
from hophy_store.errors import InputError

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def planners(catalog_store):
    from agents.costmodel import MLPCostModel
    from planner import Planner

    model = MLPCostModel()
    return {t: Planner(catalog_store, model, t, landmarks=None) for t in ("jackal", "warthog")}


def _synthetic(A: int, N: int, seed: int, *, ret: bool = False):
    """Asymmetric travel times from random points (distance x noise x agent speed factor)."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 100, (A + N, 2))
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) * rng.uniform(1, 1.4, (A + N, A + N))
    travel = np.empty((A, N + 1, N))
    for a in range(A):
        f = 1 + 0.4 * a
        travel[a, 0] = d[a, A:] * f
        travel[a, 1:] = d[A:, A:] * f
    r = np.stack([d[A:, a] for a in range(A)]) if ret else np.zeros((A, N))
    return travel, r, rng.uniform(0, 10, N), np.ones((A, N), dtype=bool)


# ----------------------------------------------------------------------------- GA vs exact


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
@pytest.mark.parametrize("ret", [False, True])
def test_ga_equals_exact_optimum(seed, ret):
    travel, r, service, feas = _synthetic(2, 6, seed, ret=ret)
    ga = solve_ga(travel, r, service, feas, GAConfig(seed=seed))
    ex = solve_exact(travel, r, service, feas)
    assert ga.makespan_s == pytest.approx(ex.makespan_s, rel=1e-9)


def test_exact_is_brute_force_optimum():
    """The DP agrees with enumerating every assignment and every order (2 agents, 4 tasks)."""
    import itertools

    travel, r, service, feas = _synthetic(2, 4, 7, ret=True)
    best = np.inf
    for assign in itertools.product(range(2), repeat=4):
        for order in itertools.permutations(range(4)):
            best = min(best, evaluate(np.array(assign), np.array(order), travel, r, service).max())
    assert solve_exact(travel, r, service, feas).makespan_s == pytest.approx(best, rel=1e-12)


def test_ga_result_is_consistent():
    travel, r, service, feas = _synthetic(3, 15, 5)
    res = solve_ga(travel, r, service, feas, GAConfig(runs=3))
    order = np.concatenate(res.routes)
    assert sorted(order.tolist()) == list(range(15))
    t = evaluate(res.assign, order, travel, r, service)
    assert t.max() == pytest.approx(res.makespan_s, rel=1e-12)
    assert np.allclose(t, res.agent_time_s)
    assert len(res.run_makespans_s) == 3 and res.makespan_s == res.run_makespans_s.min()


def test_infeasible_assignments_never_chosen():
    travel, r, service, feas = _synthetic(3, 12, 3)
    rng = np.random.default_rng(0)
    feas = rng.random((3, 12)) < 0.5
    feas[rng.integers(3, size=12), np.arange(12)] = True  # every task has some agent
    travel[:, 0, :][~feas] = np.inf  # the depot cannot reach those tasks
    for ls in (False, True):
        res = solve_ga(travel, r, service, feas, GAConfig(runs=2, local_search=ls))
        assert feas[res.assign, np.arange(12)].all()
        assert np.isfinite(res.makespan_s)
    with pytest.raises(InputError, match="cannot be reached"):
        feas[:, 4] = False
        solve_ga(travel, r, service, feas)


def test_local_search_helps_on_a_larger_instance():
    travel, r, service, feas = _synthetic(5, 40, 11)
    plain = solve_ga(travel, r, service, feas,
                     GAConfig(runs=2, local_search=False, greedy_seed=False))  # the paper's GA
    ls = solve_ga(travel, r, service, feas, GAConfig(runs=2, local_search=True, greedy_seed=False))
    full = solve_ga(travel, r, service, feas, GAConfig(runs=2))
    assert ls.makespan_s < plain.makespan_s
    assert full.makespan_s < plain.makespan_s


# ----------------------------------------------------------------------------- matrices


def test_matrix_rows_equal_per_pair_queries(planners):
    from agents.mission import MissionAgent, mission_matrices, random_tasks

    tasks = random_tasks(planners, 4, seed=3)
    depot = tuple(int(v) for v in random_tasks(planners, 1, seed=99)[0])
    agents = [MissionAgent("j1", "jackal", depot), MissionAgent("w1", "warthog", depot)]
    mats = mission_matrices(planners, agents, tasks)
    A = len(agents)
    pts = mats["jackal"].points_rc
    for t, a in (("jackal", 0), ("warthog", 1)):
        m, p = mats[t], planners[t]
        for i in [a] + list(range(A, A + len(tasks))):
            for j in range(A, A + len(tasks)):
                if i == j:
                    assert m.time_s[i, j] == 0.0
                    continue
                q = p.query(tuple(pts[i]), tuple(pts[j]), method="astar")
                assert q.feasible
                assert m.cost[i, j] == pytest.approx(q.cost, rel=1e-9)
                route = m.route(i, j)
                assert tuple(route[0]) == tuple(pts[i]) and tuple(route[-1]) == tuple(pts[j])
                fig = p.path_figures(route)
                assert fig["cost"] == pytest.approx(m.cost[i, j], rel=1e-9)
                assert fig["time_s"] == pytest.approx(m.time_s[i, j], rel=1e-9)
                assert fig["energy"] == pytest.approx(m.energy[i, j], rel=1e-9)
        # the other type's depot row is not computed
        assert np.isnan(m.time_s[1 - a]).all()


def test_coarse_matrices_are_real_routes_above_the_optimum(planners):
    from agents.mission import MissionAgent, mission_matrices, random_tasks

    tasks = random_tasks(planners, 5, seed=12)
    depot = tuple(int(v) for v in random_tasks(planners, 1, seed=13)[0])
    agents = [MissionAgent("j1", "jackal", depot)]
    exact = mission_matrices(planners, agents, tasks)["jackal"]
    fast = mission_matrices(planners, agents, tasks, coarsen=2)["jackal"]
    p = planners["jackal"]
    ok = np.isfinite(exact.cost)
    assert (np.isfinite(fast.cost) == ok).all()
    assert (fast.cost[ok] >= exact.cost[ok] * (1 - 1e-9)).all()
    for i in range(fast.n_points):
        for j in range(1, fast.n_points):
            if i == j or not ok[i, j]:
                continue
            route = fast.route(i, j)
            assert tuple(route[0]) == tuple(fast.points_rc[i])
            assert tuple(route[-1]) == tuple(fast.points_rc[j])
            fig = p.path_figures(route)  # raises on a non-move
            assert fig["cost"] == pytest.approx(fast.cost[i, j], rel=1e-9)
            assert fig["time_s"] == pytest.approx(fast.time_s[i, j], rel=1e-9)


def test_coarse_allocation_has_exact_legs(planners):
    from agents.mission import MissionAgent, allocate, makespan_from_matrices, random_tasks

    tasks = random_tasks(planners, 6, seed=21)
    depots = random_tasks(planners, 2, seed=22)
    agents = [MissionAgent("j1", "jackal", tuple(depots[0])),
              MissionAgent("w1", "warthog", tuple(depots[1]))]
    exact = allocate(planners, agents, tasks, config=GAConfig(runs=2))
    fast = allocate(planners, agents, tasks, config=GAConfig(runs=2), coarsen=2)
    m, _ = makespan_from_matrices(fast.matrices, agents, fast.routes, fast.service_s)
    assert m == pytest.approx(fast.makespan_s, rel=1e-12)
    for a, ag in enumerate(agents):  # every leg of the coarse plan is the exact optimum
        stops = [a] + [2 + int(j) for j in fast.routes[a]]
        for i, j in zip(stops[:-1], stops[1:]):
            assert fast.matrices[ag.agent_type].cost[i, j] == pytest.approx(
                exact.matrices[ag.agent_type].cost[i, j], rel=1e-9)


def test_unreachable_task_is_inf_and_reported(planners):
    from agents.mission import MissionAgent, allocate, random_tasks

    p = planners["jackal"]
    # a cell the jackal cannot enter (land cover it may not use, or too steep all around)
    lc = p.inputs.landcover
    bad = np.argwhere(p.inputs.valid & ~np.isin(lc, p.agent.allowed_codes))
    if len(bad) == 0:
        pytest.skip("gardiner has no cell the jackal may not enter")
    tasks = np.concatenate([random_tasks(planners, 3, seed=5), bad[:1]])
    depot = tuple(int(v) for v in random_tasks(planners, 1, seed=6)[0])
    agents = [MissionAgent("j1", "jackal", depot), MissionAgent("w1", "warthog", depot)]
    warthog_ok = np.isin(lc[tuple(bad[0])], planners["warthog"].agent.allowed_codes)
    if not warthog_ok:
        with pytest.raises(InputError, match="cannot be served"):
            allocate(planners, agents, tasks, config=GAConfig(runs=1))
        return
    plan = allocate(planners, agents, tasks, config=GAConfig(runs=1))
    assert plan.assign[3] == 1
    assert any(d["agent_type"] == "jackal" and d["to"] == 2 + 3 for d in plan.infeasible)


def test_allocate_makespan_recomputed_from_matrices(planners):
    from agents.mission import MissionAgent, allocate, makespan_from_matrices, random_tasks

    tasks = random_tasks(planners, 7, seed=8)
    depots = random_tasks(planners, 3, seed=9)
    agents = [MissionAgent("j1", "jackal", tuple(depots[0])),
              MissionAgent("j2", "jackal", tuple(depots[1])),
              MissionAgent("w1", "warthog", tuple(depots[2]))]
    for ret in (False, True):
        plan = allocate(planners, agents, tasks, service_s=20.0, return_to_depot=ret,
                        config=GAConfig(runs=2))
        m, times = makespan_from_matrices(plan.matrices, agents, plan.routes, plan.service_s,
                                          return_to_depot=ret)
        assert m == pytest.approx(plan.makespan_s, rel=1e-12)
        assert np.allclose(times, plan.agent_time_s, rtol=1e-12)
        for a, ag in enumerate(agents):
            path = plan.paths[a]
            assert tuple(path[0]) == tuple(ag.depot_rc)
            steps = np.abs(np.diff(path, axis=0)).max(axis=1) if len(path) > 1 else np.ones(0)
            assert (steps == 1).all()
            fig = planners[ag.agent_type].path_figures(path)
            travel = plan.agent_time_s[a] - 20.0 * len(plan.routes[a])
            assert fig["time_s"] == pytest.approx(travel, rel=1e-9, abs=1e-6)


# ----------------------------------------------------------------------------- replanning


def test_replan_remaining_avoids_a_block(tmp_path, catalog_store):
    from shapely.geometry import box

    from agents.costmodel import MLPCostModel
    from agents.mission import replan_remaining
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Updater
    from planner import Planner

    store = tmp_path / "g.duckdb"
    shutil.copy(catalog_store, store)
    p = Planner(store, MLPCostModel(), "jackal", landmarks=None)
    h, w = p.grid.shape
    path = p.query((h // 2, 20), (h // 2, w - 20))
    assert path.feasible
    cells = path.cells
    mid = cells[len(cells) // 2]
    r0, c0 = int(mid[0]) - 4, int(mid[1]) - 4
    x0, y0 = p.grid.cell_to_map(np.array([r0 + 9]), np.array([c0]))
    x1, y1 = p.grid.cell_to_map(np.array([r0]), np.array([c0 + 9]))
    with open_store(store, write=True) as st:
        up = Updater(st)
        cs = up.apply(Block(area=box(float(x0[0]), float(y0[0]), float(x1[0]), float(y1[0]))))
        cs2 = up.apply(Clear("rain"))  # no rain to clear: touches no GSNode
    new = replan_remaining(p, cells, 5, cs)
    assert new is not None and len(new) > 0
    assert tuple(new[0]) == tuple(cells[5]) and tuple(new[-1]) == tuple(cells[-1])
    assert not p.inputs.blocked[new[:, 0], new[:, 1]].any()
    assert p.inputs.blocked[cells[:, 0], cells[:, 1]].any()  # the old route crossed the block
    assert len(cs2.affected_nodes()) == 0
    assert replan_remaining(p, cells, 5, cs2) is None
    # an agent already past every touched GSNode keeps its route
    node = p.snapshot.hierarchy.node_of_cell[cells[:, 0], cells[:, 1]]
    touched = np.flatnonzero(np.isin(node, cs.affected_nodes()))
    if touched.max() + 1 < len(cells):
        assert replan_remaining(p, cells, int(touched.max()) + 1, cs) is None
    with pytest.raises(InputError):
        replan_remaining(p, cells, len(cells), cs)


# ----------------------------------------------------------------------------- CLI


def _tasks_geojson(path: Path, planners, n: int, seed: int) -> None:
    from agents.mission import random_tasks
    from agents.mission.export import cells_lonlat

    grid = planners["jackal"].grid
    ll = cells_lonlat(grid, random_tasks(planners, n, seed))
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "geometry": {"type": "Point", "coordinates": [float(x), float(y)]},
         "properties": {"service_s": 15.0}} for x, y in ll]}))


def _read_nav2_yaml(text: str) -> list[dict[str, float]]:
    """Minimal reader for the block-style list the Nav2 demo parses with yaml.safe_load."""
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert lines[0] == "waypoints:"
    out: list[dict[str, float]] = []
    for ln in lines[1:]:
        key, _, val = ln.strip().lstrip("- ").partition(": ")
        if ln.strip().startswith("- "):
            out.append({})
        out[-1][key] = float(val)
    return out


def test_mission_cli_end_to_end(tmp_path, catalog_store, planners):
    tasks = tmp_path / "tasks.geojson"
    _tasks_geojson(tasks, planners, 6, seed=4)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "hophy.cli", "mission", str(catalog_store), "--agents",
           "jackal:2,warthog:1", "--tasks", str(tasks), "--seed", "3", "--runs", "3",
           "--json", "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    o = json.loads(res.stdout)
    assert o["n_tasks"] == 6 and len(o["agents"]) == 3
    assert sorted(sum((a["tasks"] for a in o["agents"]), [])) == list(range(6))
    assert o["matrix_s"] > 0 and o["optimise_s"] > 0
    # re-check the allocation from the written matrices alone
    z = np.load(out / "matrices.npz")
    types = list(z["types"])
    A = int(z["n_depots"])
    times = []
    for a, a_type in enumerate(z["agent_types"]):
        T = z["time_s"][types.index(a_type)]
        route = [int(j) for j in z["routes"][a] if j >= 0]
        t, prev = 0.0, a
        for j in route:
            t += T[prev, A + j] + z["service_s"][j]
            prev = A + j
        times.append(t)
    assert max(times) == pytest.approx(o["makespan_s"], rel=1e-9)
    gj = json.loads((out / "routes.geojson").read_text())
    lines = [f for f in gj["features"] if f["properties"]["kind"] == "route"]
    assert len(lines) == 3
    lon, lat = np.array(lines[0]["geometry"]["coordinates"]).T
    assert (-111 < lon).all() and (lon < -110).all() and (44 < lat).all() and (lat < 46).all()
    for a in o["agents"]:
        wps = _read_nav2_yaml((out / f"waypoints_{a['name']}.yaml").read_text())
        assert all(set(w) == {"latitude", "longitude", "yaw"} for w in wps)
        if a["tasks"]:
            assert len(wps) >= len(a["tasks"])
    assert (out / "plan.png").stat().st_size > 10_000
    bad = subprocess.run([sys.executable, "-m", "hophy.cli", "mission", str(catalog_store),
                          "--agents", "jackal:1", "--random", "3", "--agents", "nobody:1"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert bad.returncode != 0 and "nobody" in bad.stderr


def test_nearest_matrices_are_exact_where_flagged_and_plans_use_only_exact_legs(planners):
    """Bounded searches (each point's 3 nearest targets): flagged entries equal the full
    exact matrices, chained entries are real routes at or above the optimum, and a plan made
    on them ends with every leg exact and its makespan recomputed from exact entries."""
    from agents.mission import MissionAgent, allocate, mission_matrices, random_tasks
    from agents.mission.plan import _legs

    tasks = random_tasks(planners, 9, seed=5)
    depots = random_tasks(planners, 2, seed=55)
    agents = [MissionAgent("j1", "jackal", tuple(int(v) for v in depots[0])),
              MissionAgent("w1", "warthog", tuple(int(v) for v in depots[1]))]
    full = mission_matrices(planners, agents, tasks)
    near = mission_matrices(planners, agents, tasks, nearest=3)
    for t in full:
        f, n = full[t], near[t]
        ok = ~np.isnan(f.cost)
        assert n.exact[ok].any() and not n.exact[ok].all()
        ex = n.exact & ok
        assert np.array_equal(n.cost[ex], f.cost[ex])
        assert (n.cost[ok & ~ex] >= f.cost[ok & ~ex] * (1 - 1e-12)).all()
        i, j = map(int, np.argwhere(ok & ~ex)[0])
        fig = planners[t].path_figures(n.route(i, j))
        assert fig["cost"] == pytest.approx(n.cost[i, j], rel=1e-9)
    plan = allocate(planners, agents, tasks, nearest=3, config=GAConfig(runs=2))
    for a, ag in enumerate(agents):
        m = plan.matrices[ag.agent_type]
        for i, j in _legs(a, plan.routes[a], 2, False):
            assert m.is_exact(i, j)
            assert m.time_s[i, j] == pytest.approx(full[ag.agent_type].time_s[i, j], rel=1e-9)
    on_full = evaluate(plan.assign, np.concatenate(plan.routes),
                       *__import__("agents.mission.plan", fromlist=["x"]).problem_arrays(
                           full, agents, plan.service_s)[:3])
    assert on_full.max() == pytest.approx(plan.makespan_s, rel=1e-9)


def test_ga_is_deterministic_for_its_seeds():
    travel, r, service, feas = _synthetic(4, 30, 2)
    a = solve_ga(travel, r, service, feas, GAConfig(runs=3, seed=4))
    b = solve_ga(travel, r, service, feas, GAConfig(runs=3, seed=4))
    assert a.makespan_s == b.makespan_s and np.array_equal(a.assign, b.assign)


def test_bench_mission_cli_with_oracle_nearest_and_baseline(tmp_path):
    """``hophy bench mission`` end to end on gardiner: with every oracle pair computed, the
    GA on pixel-A* matrices gives HOPHY's makespan; nearest-K and a baseline's matrices run."""
    out = tmp_path / "m.json"
    cmd = [sys.executable, "-m", "hophy.cli", "bench", "mission", "--maps", "gardiner",
           "--cases", "2x5", "--runs", "2", "--oracle-pairs", "0", "--coarsen", "",
           "--nearest", "3", "--baseline", "prm", "--cache", str(tmp_path / "stores"),
           "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    row = json.loads(out.read_text())["rows"][0]
    assert row["oracle"]["all_pairs"] and row["oracle"]["max_rel_diff_cost"] < 1e-9
    assert row["oracle_makespan_s"] == pytest.approx(row["makespan_s"], rel=1e-9)
    near = row["nearest"][0]
    assert near["nearest"] == 3 and near["makespan_on_exact_s"] == pytest.approx(
        near["makespan_s"], rel=1e-9)  # the reported makespan is on exact legs
    base = row["baseline"]
    assert base["method"] == "prm" and base["pairs"] > 0
    assert "error" in base or base["makespan_on_exact_s"] >= row["makespan_s"] * (1 - 0.05)
    assert "prm matrices" in res.stdout
