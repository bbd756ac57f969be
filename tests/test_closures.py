"""Agent closures: GSNodes closed for one agent keep every search for that agent out of them.

The reference is scipy's Dijkstra on the costs `hophy costs --weather current` exports, and
the costs themselves are checked against what was asked (a closed cell stays +inf to enter).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.sparse.csgraph import dijkstra as scipy_dijkstra

from hophy.cli import main
from hophy_store.store import open_store
from hophy_store.updates import Relabel, SetAgentFeasibility, Updater
from planner import Planner, PlannerConfig
from planner.methods import MethodRunner
from test_kernels import directed_csr

START, GOAL = (30, 20), (340, 300)  # (row, col): the gardiner route


@pytest.fixture()
def store(store_path) -> Path:
    """A writable copy of the catalog store (conftest's ``store_path``)."""
    return store_path


def _box_geojson(grid, r0: int, c0: int, r1: int, c1: int) -> dict:
    """A lon/lat polygon over cells rows r0..r1, cols c0..c1 (inclusive)."""
    from rasterio.warp import transform

    xs, ys = grid.cell_to_map(np.array([r0, r1]), np.array([c0, c1]))
    x0, x1 = sorted(xs)
    y0, y1 = sorted(ys)
    lon, lat = transform(grid.crs, "EPSG:4326", [x0, x1, x1, x0], [y0, y0, y1, y1])
    ring = [[float(a), float(b)] for a, b in zip(lon, lat)]
    return {"type": "Polygon", "coordinates": [ring + [ring[0]]]}


def _cli(*args: str) -> dict:
    res = CliRunner().invoke(main, [*args, "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.output.strip().splitlines()[-1])


def _exported(store: Path, tmp_path: Path, agent: str) -> np.ndarray:
    from agents.export import read_costs

    out = tmp_path / f"costs_{agent}.tif"
    _cli("costs", str(store), "--agent", agent, "--weather", "current", "--out", str(out))
    return read_costs(out)


def _dijkstra(costs: np.ndarray, s: tuple[int, int], g: tuple[int, int]) -> float:
    w = costs.shape[2]
    return float(scipy_dijkstra(directed_csr(costs), indices=s[0] * w + s[1])[g[0] * w + g[1]])


def _closed_cells(store: Path, agent: str) -> np.ndarray:
    """Bool (H, W) from SQL alone: cells of GSNodes whose bit for ``agent`` is clear although
    the agent may enter their class (what the user closed)."""
    with open_store(store) as s:
        bit = s.agent_bit(agent)
        codes = list(s.agent(agent).allowed_codes)
        closed = s.sql(f"SELECT node_id FROM gsnodes WHERE (agent_mask >> {bit}) & 1 = 0 AND "
                       f"landcover IN ({', '.join(map(str, codes))})").to_pydict()["node_id"]
        node = s.con.sql("SELECT gsnode_id FROM layers ORDER BY cell_id").fetchnumpy()["gsnode_id"]
        shape = s.grid.shape
    node = np.asarray(node, dtype=np.int64).reshape(shape)
    mark = np.zeros(int(node.max()) + 2, dtype=bool)
    mark[np.asarray(closed, dtype=np.int64)] = True
    return mark[node]  # node -1 reads mark[-1], which stays False


def _close_middle(store: Path, tmp_path: Path, route_cells: np.ndarray, feasible: bool
                  ) -> dict:
    with open_store(store) as s:
        grid = s.grid
    r, c = (int(v) for v in route_cells[len(route_cells) // 2])
    area = tmp_path / "box.geojson"
    area.write_text(json.dumps(_box_geojson(grid, r - 15, c - 15, r + 15, c + 15)))
    flag = "--feasible" if feasible else "--infeasible"
    return _cli("update", str(store), "agent", "--agent", "jackal", flag, "--area", str(area))


def test_closure_keeps_routes_out_and_reopening_restores_them(store, tmp_path, model):
    warm = Planner(str(store), model, "jackal")
    other = Planner(str(store), model, "warthog")
    before = warm.query(START, GOAL)
    warthog_before = other.query(START, GOAL).cost
    assert before.status == "EXACT"

    out = _close_middle(store, tmp_path, before.cells, feasible=False)
    closed = _closed_cells(store, "jackal")
    assert out["nodes"] > 10 and out["agent_cells"]["jackal"]["passable"] == 0
    assert out["agent_cells"]["jackal"]["impassable"] == int(closed.sum()) > 0
    assert closed[before.cells[:, 0], before.cells[:, 1]].sum() > 20  # the old route crossed it

    costs = _exported(store, tmp_path, "jackal")
    into = np.isinf(costs)  # every move into a closed cell is +inf in the export
    rr, cc = np.nonzero(closed)
    from hophy_store.grid import DIRS
    for k, (dr, dc) in enumerate(DIRS):
        src_r, src_c = rr - dr, cc - dc
        ok = (src_r >= 0) & (src_r < costs.shape[1]) & (src_c >= 0) & (src_c < costs.shape[2])
        assert into[k, src_r[ok], src_c[ok]].all()
    ref = _dijkstra(costs, START, GOAL)
    assert ref > before.cost

    with open_store(store) as s:
        from hophy_store.updates import changes_since

        cs = changes_since(s, 0)[-1]
    warm.apply(cs)
    other.apply(cs)
    fresh = Planner(str(store), model, "jackal")
    answers = {
        "warm": warm.query(START, GOAL),
        "fresh": fresh.query(START, GOAL),
        "oracle": fresh.query(START, GOAL, method="astar", heuristic="octile"),
        "forward": Planner(str(store), model, "jackal",
                           PlannerConfig(bidirectional=False)).query(START, GOAL),
    }
    for name, r in answers.items():
        assert r.status == "EXACT", name
        assert r.cost == pytest.approx(ref, rel=1e-5), name
        assert not closed[r.cells[:, 0], r.cells[:, 1]].any(), name
    assert other.query(START, GOAL).cost == pytest.approx(warthog_before, rel=1e-12)

    out = _close_middle(store, tmp_path, before.cells, feasible=True)
    assert out["agent_cells"]["jackal"] == {"impassable": 0, "passable": int(closed.sum())}
    assert not _closed_cells(store, "jackal").any()
    with open_store(store) as s:
        warm.apply(changes_since(s, 0)[-1])
    reopened = _dijkstra(_exported(store, tmp_path, "jackal"), START, GOAL)
    assert reopened == pytest.approx(before.cost, rel=1e-5)
    assert warm.query(START, GOAL).cost == pytest.approx(before.cost, rel=1e-12)
    assert Planner(str(store), model, "jackal").query(START, GOAL).cost == pytest.approx(
        before.cost, rel=1e-12)


def test_reopening_is_a_change_that_may_lower_costs(store, tmp_path, model):
    """Tables refreshed on the closed state overestimate once the area reopens: the planner
    must drop them, and its answers stay those of the plain octile oracle."""
    p = Planner(str(store), model, "jackal", PlannerConfig(refresh_landmarks=True))
    before = p.query(START, GOAL)
    with open_store(store, write=True) as s:
        up = Updater(s)
        grid = s.grid
        r, c = (int(v) for v in before.cells[len(before.cells) // 2])
        area = _box_geojson(grid, r - 15, c - 15, r + 15, c + 15)
        close = up.apply(SetAgentFeasibility("jackal", False, area=area))
        p.apply(close)
        p.refresh_landmarks(wait=True)  # tables on the closed costs
        assert p.landmarks is not p._base_landmarks
        reopen = up.apply(SetAgentFeasibility("jackal", True, area=area))
    p.apply(reopen)
    assert p.landmarks is p._base_landmarks
    got = p.query(START, GOAL)
    want = p.query(START, GOAL, method="astar", heuristic="octile")
    assert got.cost == pytest.approx(want.cost, rel=1e-12) == before.cost


def test_endpoint_in_a_closed_gsnode_is_a_clear_status(store, model):
    with open_store(store, write=True) as s:
        node = int(s.sql(f"SELECT gsnode_id FROM layers WHERE cell_id = "
                         f"{START[0] * s.grid.width + START[1]}").to_pylist()[0]["gsnode_id"])
        Updater(s).apply(SetAgentFeasibility("jackal", False, nodes=[node]))
    p = Planner(str(store), model, "jackal")
    r = p.query(START, GOAL)
    assert r.status == "INVALID_START" and f"GSNode {node}" in r.message
    assert "closed for agent 'jackal'" in r.message
    r = p.query(GOAL, START)
    assert r.status == "INVALID_GOAL" and "closed for agent 'jackal'" in r.message
    runner = MethodRunner(p)
    for method in ("clear", "prm"):
        assert runner.query(method, START, GOAL).status == "INVALID_START"
    assert Planner(str(store), model, "warthog").query(START, GOAL).status == "EXACT"


def test_baselines_stay_out_of_closed_gsnodes(store, tmp_path, model):
    p = Planner(str(store), model, "jackal")
    before = p.query(START, GOAL)
    _close_middle(store, tmp_path, before.cells, feasible=False)
    closed = _closed_cells(store, "jackal")
    runner = MethodRunner(Planner(str(store), model, "jackal"))
    for method in ("clear", "prm", "rrtconnect"):
        r = runner.query(method, START, GOAL, seed=1)
        if r.status == "NO_PATH":
            continue
        assert len(r.cells) and not closed[r.cells[:, 0], r.cells[:, 1]].any(), method
        assert np.isfinite(r.cost), method


def test_reopening_never_opens_a_class_the_agent_may_not_enter(store, model):
    with open_store(store, write=True) as s:
        up = Updater(s)
        water = s.sql("SELECT count(*) AS n FROM gsnodes WHERE landcover = 8").to_pylist()[0]["n"]
        cs = up.apply(SetAgentFeasibility("jackal", True, within=("landcover=water_snow",)))
        n_set = s.sql(f"SELECT count(*) AS n FROM gsnodes WHERE landcover = 8 AND "
                      f"(agent_mask >> {s.agent_bit('jackal')}) & 1 = 1").to_pylist()[0]["n"]
    if water == 0:
        pytest.skip("gardiner has no water GSNode")
    assert len(cs.nodes) == 0 and n_set == 0


def test_relabel_keeps_a_closed_gsnode_closed(store, model):
    with open_store(store, write=True) as s:
        up = Updater(s)
        nodes = s.sql("SELECT node_id FROM gsnodes WHERE landcover = 1 ORDER BY area_cells DESC "
                      "LIMIT 3").to_pydict()["node_id"]
        up.apply(SetAgentFeasibility("jackal", False, nodes=nodes))
        up.apply(Relabel("shrub", nodes=nodes))
        bit = s.agent_bit("jackal")
        bits = s.sql(f"SELECT (agent_mask >> {bit}) & 1 AS b FROM gsnodes WHERE node_id IN "
                     f"({', '.join(map(str, nodes))})").to_pydict()["b"]
    assert bits == [0, 0, 0]


def test_mission_task_in_a_closed_gsnode_goes_to_another_type_or_says_why(store, model):
    from agents.mission import MissionAgent, allocate, random_tasks
    from agents.mission.ga import GAConfig
    from hophy_store.errors import InputError

    planners = {t: Planner(str(store), model, t, landmarks=None) for t in ("jackal", "warthog")}
    tasks = random_tasks(planners, 4, seed=3)
    depots = random_tasks(planners, 2, seed=4)
    r, c = (int(v) for v in tasks[2])
    with open_store(store, write=True) as s:
        node = int(s.sql(f"SELECT gsnode_id FROM layers WHERE cell_id = {r * s.grid.width + c}"
                         ).to_pylist()[0]["gsnode_id"])
        Updater(s).apply(SetAgentFeasibility("jackal", False, nodes=[node]))
    planners = {t: Planner(str(store), model, t, landmarks=None) for t in ("jackal", "warthog")}
    team = [MissionAgent("j1", "jackal", tuple(depots[0])),
            MissionAgent("w1", "warthog", tuple(depots[1]))]
    plan = allocate(planners, team, tasks, config=GAConfig(runs=1))
    assert plan.assign[2] == 1  # the warthog serves it
    assert not _closed_cells(store, "jackal")[plan.paths[0][:, 0], plan.paths[0][:, 1]].any()
    with pytest.raises(InputError, match=r"task 2 .*closed for agent 'jackal'"):
        allocate({"jackal": planners["jackal"]}, team[:1], tasks, config=GAConfig(runs=1))


def test_schema_3_store_gains_the_steep_nodes_of_its_agents(tmp_path):
    """Schema 3 left nodes steeper than an agent's limit out of its bit; schema 4 puts them
    in, except where the user changed that agent's feasibility on the node.

    The schema-3 store is the committed one in tests/data/stores (make_old_stores.py made
    it); its history closed one steep node for jackal."""
    import duckdb

    from hophy_store.store import SCHEMA_VERSION, stored_schema_version

    data = Path(__file__).parent / "data" / "stores"
    want = json.loads((data / "expected.json").read_text())
    closed = want["about"]["closed_steep_node"]
    assert closed["agent"] == "jackal"
    store = tmp_path / "schema3.duckdb"
    shutil.copy(data / "schema3.duckdb", store)

    def read(con) -> dict:
        bits = dict(con.execute("SELECT name, bit FROM agents").fetchall())
        masks = con.execute("SELECT node_id, agent_mask FROM gsnodes ORDER BY node_id").fetchall()
        members = con.execute(
            "SELECT m.node_id FROM memberships m JOIN hyperedges e USING (hyperedge_id) "
            "WHERE e.key = 'agent=jackal' ORDER BY m.node_id").fetchall()
        return {"masks": [[n, m] for n, m in masks], "members": [r[0] for r in members],
                **{a: {n for n, m in masks if (m >> b) & 1} for a, b in bits.items()},
                "steep": {r[0] for r in con.execute(  # of classes both agents may enter
                    "SELECT node_id FROM gsnodes WHERE grade_bin = 3 AND landcover <> 8"
                ).fetchall()}}

    with duckdb.connect(str(store), read_only=True) as con:  # the schema-3 layout
        before = read(con)
    steep = before["steep"]
    assert stored_schema_version(store) == 3
    assert len(steep) > 5 and closed["node_id"] in steep
    assert not steep & before["jackal"]  # limit 35 %: every steep node out, the closed one too
    assert steep <= before["warthog"]  # limit 50 %: none out
    _cli("migrate", str(store))
    assert stored_schema_version(store) == SCHEMA_VERSION
    open_store(store).close()  # a current store now
    with duckdb.connect(str(store), read_only=True) as con:
        after = read(con)
    cols = want["gsnodes"]["columns"]
    i, j = cols.index("node_id"), cols.index("agent_mask")
    assert after["masks"] == [[r[i], r[j]] for r in want["gsnodes"]["rows"]]
    assert after["members"] == want["agent_members"]["jackal"] == sorted(after["jackal"])
    # the steep nodes join jackal's set, but the one it closed stays out; warthog unchanged
    assert after["jackal"] == before["jackal"] | (steep - {closed["node_id"]})
    assert after["warthog"] == before["warthog"]
