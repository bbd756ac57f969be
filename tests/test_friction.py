"""The friction layer is written when read, not at each change (:mod:`planner.friction`).

After a whole-map rain or its clearing a planner with a cost bank writes no cell's friction
(the costs switch to the banked level, decided from the GSNodes' factors); whatever reads the
layer later (a tile scored or composed, the abstract graph's rates, ``Planner.inputs``)
sees every cell's current factor, and the costs and answers equal a planner's that scores
every tile."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from hophy_store.store import create_store, open_store
from hophy_store.updates import Area, Block, Clear, Rain, Updater
from planner import Planner, PlannerConfig
from planner.planner import cell_inputs
from planner.friction import FrictionLayer
from planner.methods import query_with
from planner.prepare import prepare_cost_bank

PAIRS = (((30, 20), (340, 380)), ((300, 60), (60, 300)))


@pytest.fixture(scope="module")
def template(tmp_path_factory, gardiner_terrain, gardiner_hierarchy) -> Path:
    from agents.costmodel import MLPCostModel
    from agents.vehicles import load_catalog

    path = tmp_path_factory.mktemp("friction") / "gardiner.duckdb"
    create_store(path, gardiner_terrain, gardiner_hierarchy, list(load_catalog().values()),
                 map_name="gardiner")
    prepare_cost_bank(path, MLPCostModel())
    return path


@pytest.fixture()
def store(template, tmp_path) -> Path:
    dst = tmp_path / "gardiner.duckdb"
    shutil.copy(template, dst)
    shutil.copytree(str(template) + ".alt", str(dst) + ".alt")
    return dst


@pytest.fixture(scope="module")
def model():
    from agents.costmodel import MLPCostModel

    return MLPCostModel()


def _box(grid, r0: int, c0: int, r1: int, c1: int) -> Area:
    from shapely.geometry import box

    xs, ys = grid.cell_to_map(np.array([r0, r1]), np.array([c0, c1]))
    return Area(box(min(xs), min(ys), max(xs), max(ys)))


def _exact(banked: Planner, scored: Planner, label: str) -> None:
    for s, g in PAIRS:
        got = banked.query(s, g)
        want = query_with(scored, "astar", s, g, heuristic="octile")
        assert got.status == want.status, label
        if np.isfinite(want.cost):
            assert got.cost == pytest.approx(want.cost, rel=1e-9), label


def test_the_layer_equals_every_cells_node_factor_after_deferred_changes() -> None:
    rng = np.random.default_rng(7)
    h, w, n = 40, 50, 30
    node = rng.integers(-1, n, size=(h, w)).astype(np.int32)
    bbox = np.zeros((n, 4), dtype=np.int32)
    for k in range(n):
        rr, cc = np.nonzero(node == k)
        bbox[k] = (rr.min(), cc.min(), rr.max() + 1, cc.max() + 1) if rr.size else (0, 0, 0, 0)
    factors = np.ones(n)
    layer = np.ones((h, w), dtype=np.float32)
    fl = FrictionLayer(layer, node, bbox)
    for _ in range(3):  # two changes noted before one write
        changed = rng.choice(n, size=5, replace=False)
        factors = factors.copy()
        factors[changed] = rng.uniform(0.5, 1.0, size=5)
        fl.defer(changed, factors)
    assert fl.pending > 0 and fl.syncs == 0
    fl.sync()
    want = np.where(node >= 0, factors.astype(np.float32)[np.maximum(node, 0)], 1.0)
    assert np.array_equal(layer, want.astype(np.float32))
    assert fl.pending == 0
    fl.sync()  # nothing due: nothing written
    assert fl.syncs == 1


def test_a_whole_map_rain_writes_no_friction_and_later_readers_see_it(store, model) -> None:
    banked = Planner(str(store), model, "jackal", landmarks=None)
    scored = Planner(str(store), model, "jackal", landmarks=None,
                     config=PlannerConfig(cost_bank=False))
    assert banked.costs.bank is not None
    grid = banked.grid
    with open_store(store, write=True) as st:
        up = Updater(st)
        for label, op in [("light rain", Rain("light")), ("clear", Clear("rain")),
                          ("medium rain", Rain("medium"))]:
            cs = up.apply(op)
            banked.apply(cs)
            scored.apply(cs)
            assert banked.costs.ready.all(), label
            _exact(banked, scored, label)
            # the level was decided from the nodes, the queries read the banked costs only
            assert banked._friction.syncs == 0 and banked._friction.pending > 0, label
            assert banked.costs.whole_map_level() == label.split()[0].replace("clear", "dry")
        # a local change after the deferred ones: the tiles it scores or composes read the
        # friction of the medium rain, the blockage's costs are the scored planner's
        for label, op in [("west half dry", Clear("rain", area=_box(grid, 0, 0, grid.height - 1,
                                                                    grid.width // 2))),
                          ("blockage", Block(_box(grid, 150, 40, 160, 360)))]:
            cs = up.apply(op)
            banked.apply(cs)
            scored.apply(cs)
            _exact(banked, scored, label)
        assert banked._friction.syncs >= 1
        banked.costs.ensure_all()
        scored.costs.ensure_all()
        assert np.array_equal(banked.costs.costs, scored.costs.costs)
        # the public inputs are the context's, and the abstract graph's rates are a fresh
        # planner's on the same state
        assert np.array_equal(banked.inputs.friction,
                              cell_inputs(banked.snapshot, banked.agent).friction)
        cs = up.apply(Rain("light"))
        banked.apply(cs)
    fresh = Planner(str(store), model, "jackal", landmarks=None)
    assert banked._friction.pending > 0
    assert np.array_equal(banked.abstract.rates.rate, fresh.abstract.rates.rate)
    assert banked._friction.pending == 0
