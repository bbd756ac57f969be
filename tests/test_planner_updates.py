"""A planner that applies change sets answers exactly like a planner built fresh from the
store at the same seq (real DuckDB file, real update operators)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from shapely.geometry import box

from hophy_store.errors import InputError


@pytest.fixture()
def store_copy(tmp_path, gardiner_terrain, gardiner_hierarchy):
    from agents.vehicles import load_catalog
    from hophy_store.store import create_store

    path = tmp_path / "g.duckdb"
    create_store(path, gardiner_terrain, gardiner_hierarchy, list(load_catalog().values()),
                 map_name="gardiner")
    return path


def _area(grid, r0, c0, r1, c1):
    x0, y0 = grid.cell_to_map(np.array([r1]), np.array([c0]))
    x1, y1 = grid.cell_to_map(np.array([r0]), np.array([c1]))
    return box(float(x0[0]), float(y0[0]), float(x1[0]), float(y1[0]))


def _pairs(planner, n, seed):
    rng = np.random.default_rng(seed)
    ok = np.argwhere(planner.inputs.valid & np.isin(planner.inputs.landcover,
                                                     planner.agent.allowed_codes))
    return [(tuple(map(int, ok[rng.integers(len(ok))])), tuple(map(int, ok[rng.integers(len(ok))])))
            for _ in range(n)]


def test_following_planner_equals_fresh_planner(store_copy):
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Rain, Updater
    from planner import Planner

    model = MLPCostModel()
    follower = Planner(store_copy, model, "jackal", landmarks=None)
    grid = follower.grid
    h, w = grid.shape
    pairs = _pairs(follower, 6, seed=11)
    for s, g in pairs:  # warm every cache the updates must then invalidate
        follower.query(s, g)
    ops = [Rain("light", area=_area(grid, 0, 0, h // 2, w // 2)),
           Block(area=_area(grid, h // 3, w // 3, h // 3 + 25, w // 3 + 25)),
           Rain("medium"),
           Clear("rain", area=_area(grid, 0, 0, h // 2, w)),
           Clear("all")]
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        for op in ops:
            cs = up.apply(op)
            info = follower.apply(cs)
            assert info["seq"] == cs.seq == follower.seq
            st.con.execute("CHECKPOINT")
            fresh = Planner(st, model, "jackal", landmarks=None)
            follower.costs.ensure_all()
            fresh.costs.ensure_all()
            assert np.array_equal(follower.costs.costs, fresh.costs.costs), op
            assert np.array_equal(follower.abstract.allowed, fresh.abstract.allowed), op
            for s, g in pairs:
                a, b = follower.query(s, g), fresh.query(s, g)
                assert a.status == b.status, op
                if a.feasible:
                    assert a.cost == pytest.approx(b.cost, rel=1e-9), op


def test_blocked_cells_are_avoided(store_copy):
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Updater
    from planner import Planner

    p = Planner(store_copy, MLPCostModel(), "jackal")
    s, g = _pairs(p, 1, seed=5)[0]
    before = p.query(s, g)
    assert before.feasible
    mid = before.cells[len(before.cells) // 2]
    r0, c0 = max(int(mid[0]) - 3, 0), max(int(mid[1]) - 3, 0)
    with open_store(store_copy, write=True) as st:
        cs = Updater(st).apply(Block(area=_area(p.grid, r0, c0, r0 + 6, c0 + 6)))
    p.apply(cs)
    after = p.query(s, g)
    assert after.feasible
    blocked = p.inputs.blocked
    assert not blocked[after.cells[:, 0], after.cells[:, 1]].any()
    assert after.cost >= before.cost


def test_out_of_order_change_set_refused(store_copy):
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Rain, Updater
    from planner import Planner

    p = Planner(store_copy, MLPCostModel(), "jackal", landmarks=None)
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        up.apply(Rain("light"))
        second = up.apply(Rain("medium"))
    with pytest.raises(InputError, match="does not follow"):
        p.apply(second)


def test_landmarks_built_in_rain_stay_admissible_after_clear(store_copy):
    """Tables are always computed on the as-built costs, so clearing rain (which lowers costs
    again) cannot make them overestimate."""
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Clear, Rain, Updater
    from planner import Planner

    model = MLPCostModel()
    p = Planner(store_copy, model, "jackal", landmarks=None)
    pairs = _pairs(p, 5, seed=21)
    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Rain("medium")))
        p.build_landmarks(4)
        p.apply(up.apply(Clear("rain")))
    plain = Planner(store_copy, model, "jackal", landmarks=None)
    for s, g in pairs:
        a = p.query(s, g, method="astar")
        b = plain.query(s, g, method="astar")
        assert a.status == b.status
        if a.feasible:
            assert a.cost == pytest.approx(b.cost, rel=1e-9)


def test_refreshed_landmarks_after_rain_and_revert_after_clear(store_copy):
    """Tables rebuilt on rainy costs tighten the bounds; clearing the rain (costs fall again)
    must put the as-built tables back.  Answers stay exact throughout."""
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Clear, Rain, Updater
    from planner import Planner

    model = MLPCostModel()
    p = Planner(store_copy, model, "jackal", landmarks=None)
    base = p.build_landmarks(4)
    pairs = _pairs(p, 6, seed=31)

    def check(st):
        plain = Planner(st, model, "jackal", landmarks=None)
        for s, g in pairs:
            a, b = p.query(s, g, method="astar"), plain.query(s, g, method="astar")
            assert a.status == b.status
            if a.feasible:
                assert a.cost == pytest.approx(b.cost, rel=1e-9)

    with open_store(store_copy, write=True) as st:
        up = Updater(st)
        p.apply(up.apply(Rain("medium")))
        stale = sum(p.query(s, g, method="astar").expansions for s, g in pairs)
        assert p.refresh_landmarks(wait=True)
        assert p.landmarks is not base
        fresh = sum(p.query(s, g, method="astar").expansions for s, g in pairs)
        assert fresh <= stale
        check(st)
        p.apply(up.apply(Clear("rain")))
        assert p.landmarks is base, "costs fell: the rainy tables could overestimate"
        check(st)
