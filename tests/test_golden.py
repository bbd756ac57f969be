"""Golden values: the gardiner hierarchy and a fixed set of path costs, pinned as they are.

The store is built the way ``hophy build --map gardiner`` builds it (the CLI itself: the
shipped agents, the map's preset, 32 landmark tables per agent), the costs come from the
shipped cost model.  A change that moves any number here changes behaviour: if that is
meant, recompute the numbers with the new code and say in the commit why they moved.

Costs are exact optima (HOPHY certifies its answer against full-grid pixel A*), so every
way of asking (the default planner, narrow corridors that must widen and certify, the
octile oracle) must give the same number; the tolerance only covers summation order.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from hophy.cli import main
from hophy_store.store import open_store

GARDINER = {"gsnodes": 4886, "coarse_regions": 92, "gsnode_edges": 27348, "coarse_edges": 414}
VALID_CELLS = 143828  # of 367 x 397
GSNODES_PER_CLASS = {"forest": 44, "shrub": 1124, "herbaceous": 2962, "wetland": 0,
                     "cropland": 3, "barren": 34, "developed": 528, "water_snow": 191}
GSNODES_PER_GRADE_BIN = {0: 1193, 1: 1840, 2: 1536, 3: 317}

#: (start, goal) cells as (row, col), short to long, spread over the map.
PAIRS = (
    ((180, 180), (185, 182)),
    ((100, 100), (110, 120)),
    ((200, 50), (180, 90)),
    ((250, 350), (330, 250)),
    ((50, 250), (120, 150)),
    ((300, 60), (60, 300)),
    ((30, 20), (340, 380)),  # the README's route
    ((10, 390), (360, 10)),  # corner to corner
)
#: Cost of the optimal path for each pair, dry and unblocked (as built).
COSTS = {
    "jackal": (8.048856854438782, 40.96868133544922, 56.77448809146881, 162.35009229183197,
               168.70362639427185, 483.16006672382355, 623.0896916389465, 672.3939852714539),
    "warthog": (6.596723198890686, 25.19603395462036, 47.36889088153839, 133.87169337272644,
                126.48496270179749, 372.48147988319397, 491.0296001434326, 531.9663718938828),
}
#: After ``Rain("light")`` over the whole map: pair index -> cost.
RAIN_COSTS = {
    "jackal": {0: 8.080852150917053, 3: 169.2255915403366, 5: 511.5428065061569,
               6: 658.1003609895706},
    "warthog": {0: 6.632287979125977, 3: 137.6439778804779, 5: 385.57412827014923,
                6: 505.3160711526871},
}
RTOL = 1e-9
AGENTS = ("jackal", "warthog")


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, dict]:
    """gardiner built by ``hophy build --map gardiner`` (with its landmark tables) and the
    command's JSON report."""
    path = tmp_path_factory.mktemp("golden") / "gardiner.duckdb"
    res = CliRunner().invoke(main, ["build", "--map", "gardiner", "--store", str(path), "--json"])
    assert res.exit_code == 0, res.output
    return path, json.loads(res.output.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def model():
    from agents.costmodel import MLPCostModel

    return MLPCostModel()


@pytest.fixture(scope="module")
def planners(built, model) -> dict:
    from planner import Planner

    path, _ = built
    with open_store(path) as s:
        return {a: Planner(s, model, a) for a in AGENTS}


def _scalar(store, query: str):
    return store.sql(query).to_pylist()[0]["n"]


def _check(path, want: float, start, goal) -> None:
    assert path.status == "EXACT", (start, goal, path.status, path.message)
    assert path.cost == pytest.approx(want, rel=RTOL, abs=0), (start, goal)
    cells = np.asarray(path.cells)
    assert len(cells) >= 2
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal


# -- the hierarchy ------------------------------------------------------------------------------

def test_gardiner_hierarchy_counts(built):
    path, report = built
    with open_store(path) as s:
        got = {"gsnodes": _scalar(s, "SELECT count(*) AS n FROM gsnodes"),
               "coarse_regions": _scalar(s, "SELECT count(*) AS n FROM coarse_regions"),
               "gsnode_edges": _scalar(s, "SELECT count(*) AS n FROM gsnode_edges"),
               "coarse_edges": _scalar(s, "SELECT count(*) AS n FROM coarse_edges")}
        valid = _scalar(s, "SELECT count(*) AS n FROM layers WHERE valid")
        recorded_valid = _scalar(s, "SELECT valid_cells AS n FROM maps")
        per_class = {r["name"]: r["n"] for r in s.sql(
            "SELECT c.name, count(n.node_id) AS n FROM landcover_classes c "
            "LEFT JOIN gsnodes n USING (landcover) WHERE c.landcover > 0 GROUP BY c.name"
        ).to_pylist()}
        per_bin = {r["grade_bin"]: r["n"] for r in s.sql(
            "SELECT grade_bin, count(*) AS n FROM gsnodes GROUP BY grade_bin").to_pylist()}
        agents = [r["name"] for r in s.sql("SELECT name FROM agents ORDER BY bit").to_pylist()]
    assert got == GARDINER
    assert {k: report[k] for k in GARDINER} == GARDINER  # what `hophy build` printed
    assert valid == recorded_valid == VALID_CELLS
    assert per_class == GSNODES_PER_CLASS
    assert per_bin == GSNODES_PER_GRADE_BIN
    assert agents == list(AGENTS)


def test_library_build_gives_the_same_hierarchy(gardiner_hierarchy, gardiner_terrain):
    """The session fixture (build_hierarchy with the map's preset) is the same hierarchy."""
    h = gardiner_hierarchy
    assert h.summary() == GARDINER
    assert int(gardiner_terrain.valid.sum()) == VALID_CELLS
    from hophy_store.terrain import HOPHY_CLASSES

    counts = np.bincount(h.node_landcover, minlength=len(HOPHY_CLASSES) + 1)
    assert dict(zip(HOPHY_CLASSES, counts[1:].tolist())) == GSNODES_PER_CLASS
    assert dict(enumerate(np.bincount(h.node_grade_bin, minlength=4).tolist())) == \
        GSNODES_PER_GRADE_BIN


# -- path costs ---------------------------------------------------------------------------------

@pytest.mark.parametrize("agent", AGENTS)
def test_pinned_costs(planners, agent):
    for (start, goal), want in zip(PAIRS, COSTS[agent]):
        _check(planners[agent].query(start, goal), want, start, goal)


@pytest.mark.parametrize("agent", AGENTS)
def test_oracle_gives_the_pinned_costs(planners, agent):
    for (start, goal), want in zip(PAIRS, COSTS[agent]):
        _check(planners[agent].query(start, goal, method="astar", heuristic="octile"),
               want, start, goal)


@pytest.mark.parametrize("agent", AGENTS)
def test_narrow_corridors_give_the_pinned_costs(built, model, agent):
    """Corridors too narrow to hold the optimum at first: the widening and certification
    must still end at the pinned cost (never the whole grid at once)."""
    from planner import Planner, PlannerConfig

    config = PlannerConfig(corridor_radius=8, radius_per_extent=0.05, max_widenings=3,
                           grid_search_fraction=2.0, grid_search_fraction_alt=2.0)
    planner = Planner(built[0], model, agent, config)
    widened = 0
    for (start, goal), want in zip(PAIRS, COSTS[agent]):
        path = planner.query(start, goal)
        _check(path, want, start, goal)
        assert path.stats["strategy"].startswith("corridor")
        widened += path.stats["widenings"] > 0
    assert widened >= 3  # the case this test is about


def test_pinned_costs_after_light_rain(built, model, tmp_path):
    from hophy_store.updates import Rain, Updater
    from planner import Planner

    path, _ = built
    wet = tmp_path / "wet.duckdb"
    shutil.copy(path, wet)
    with open_store(path) as s:
        planners = {a: Planner(s, model, a) for a in AGENTS}
    with open_store(wet, write=True) as s:
        change = Updater(s).apply(Rain("light"))
        groups = _scalar(s, "SELECT count(*) AS n FROM change_node_groups WHERE seq = 1")
    summary = change.summary()
    assert (summary["seq"], summary["nodes"], summary["edges"], summary["cells"]) == \
        (1, GARDINER["gsnodes"], 0, 0)
    assert summary["rows"] == 9581 and groups == 7  # a group per class, one for the weather
    for agent, p in planners.items():
        p.apply(change)
        for i, want in RAIN_COSTS[agent].items():
            start, goal = PAIRS[i]
            assert want > COSTS[agent][i]  # rain only raises costs
            _check(p.query(start, goal), want, start, goal)
            _check(p.query(start, goal, method="astar", heuristic="octile"), want, start, goal)
