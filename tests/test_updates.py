"""Update operators on a real gardiner store: change sets against brute-force recomputation,
inverses, commutation, the outbox transaction, change-set read-back, parameter checks, the
store's write contract and operators written outside the library."""

from __future__ import annotations

import shutil
import threading
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as hst
from shapely.geometry import Polygon, box

from hophy_store.changes import AGENT_PREFIX, ChangeSet
from hophy_store.errors import InputError, NotFoundError, ReadOnlyError, StoreError
from hophy_store.store import open_store
from hophy_store.terrain import CLASS_CODE, HOPHY_CLASSES
from hophy_store.updates import (Block, ChangeRows, Clear, Inverse, Operator, Rain, Relabel,
                                 SetAgentFeasibility, UpdateContext, Updater, changed_nodes,
                                 changes_since)
from hophy_store.weather import RAIN_FRICTION_REDUCTION


@pytest.fixture()
def store(tmp_path, gardiner_store_path):
    path = tmp_path / "g.duckdb"
    shutil.copy(gardiner_store_path, path)
    with open_store(path, write=True) as s:
        yield s


@pytest.fixture(scope="module")
def gardiner_grid(gardiner_store_path):
    with open_store(gardiner_store_path) as s:
        return s.grid


@pytest.fixture()
def up(store):
    return Updater(store)


# -- brute-force references (scan everything in numpy) ---------------------------------------

def read_state(s) -> dict[str, np.ndarray]:
    con = s.con
    n = con.execute("SELECT node_id, friction_factor, weather, feasible, blocked_cells, agent_mask,"
                    " landcover, label, grade_bin, area_cells FROM gsnodes ORDER BY node_id"
                    ).fetchnumpy()
    e = con.execute("SELECT src, dst, feasible FROM gsnode_edges ORDER BY src, dst").fetchnumpy()
    b = con.execute("SELECT cell_id, node_id FROM blocked_cells ORDER BY cell_id").fetchnumpy()
    c = con.execute("SELECT landcover, label, gsnode_id, valid FROM layers ORDER BY cell_id"
                    ).fetchnumpy()
    m = con.execute("SELECT m.hyperedge_id, m.node_id FROM memberships m JOIN hyperedges h "
                    "USING (hyperedge_id) WHERE h.type IN ('terrain', 'agent') "
                    "ORDER BY 1, 2").fetchnumpy()
    out = {f"node_{k}": np.asarray(v) for k, v in n.items()}
    out.update({f"edge_{k}": np.asarray(v) for k, v in e.items()})
    out.update({f"blocked_{k}": np.asarray(v) for k, v in b.items()})
    out.update({f"cell_{k}": np.asarray(v) for k, v in c.items()})
    out.update({f"member_{k}": np.asarray(v) for k, v in m.items()})
    return out


def assert_same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def cell_centres_in(s, geom) -> np.ndarray:
    """Flat bool: cell centre strictly inside ``geom`` (shapely, independent of rasterize)."""
    g = s.grid
    rows, cols = np.divmod(np.arange(g.n_cells), g.width)
    x, y = g.cell_to_map(rows, cols)
    return shapely.contains_xy(geom, x, y)


def node_rows(cs: ChangeSet, attr: str) -> dict[int, tuple[float, float]]:
    sel = cs.nodes.attribute == attr
    return {int(i): (float(o), float(n)) for i, o, n in
            zip(cs.nodes.ids["node_id"][sel], cs.nodes.old[sel], cs.nodes.new[sel])}


def expected_rain(state: dict, touched: np.ndarray, level: str) -> tuple[dict, dict]:
    li = {"light": 0, "medium": 1}[level]
    fr, we = {}, {}
    for node in touched:
        lc = int(state["node_landcover"][node])
        new_f = 1.0 - RAIN_FRICTION_REDUCTION[HOPHY_CLASSES[lc - 1]][li]
        old_f = float(state["node_friction_factor"][node])
        if new_f != old_f:
            fr[int(node)] = (old_f, new_f)
        old_w = {"dry": 0.0, "light": 1.0, "medium": 2.0}[state["node_weather"][node]]
        if old_w != li + 1:
            we[int(node)] = (old_w, float(li + 1))
    return fr, we


def touched_nodes(state: dict, mask: np.ndarray) -> np.ndarray:
    nodes = state["cell_gsnode_id"][mask & state["cell_valid"]]
    return np.unique(nodes[nodes >= 0])


def an_area(s, frac=(0.2, 0.25, 0.55, 0.6)):
    x0, y0, x1, y1 = s.grid.bounds()
    c = s.grid.cell_size_m
    w, h = x1 - x0, y1 - y0
    # offsets of 0.3 cells keep every cell centre off the boundary
    return box(x0 + frac[0] * w + 0.3 * c, y0 + frac[1] * h + 0.3 * c,
               x0 + frac[2] * w + 0.3 * c, y0 + frac[3] * h + 0.3 * c)


# -- rain ------------------------------------------------------------------------------------

def test_rain_in_area_matches_brute_force(store, up):
    area = an_area(store)
    before = read_state(store)
    cs = up.apply(Rain("light", area))
    fr, we = expected_rain(before, touched_nodes(before, cell_centres_in(store, area)), "light")
    assert node_rows(cs, "friction_factor") == fr
    assert node_rows(cs, "weather") == we
    assert len(cs.edges) == 0 and len(cs.cells) == 0
    assert set(np.unique(cs.nodes.attribute)) == {"friction_factor", "weather"}
    after = read_state(store)
    ids = np.array(sorted(fr))
    assert np.array_equal(after["node_friction_factor"][ids], [fr[i][1] for i in ids])
    untouched = np.setdiff1d(np.arange(after["node_node_id"].size), list(we))
    assert (after["node_weather"][untouched] == "dry").all()
    row = store.con.execute("SELECT type, key FROM hyperedges WHERE created_seq = ?",
                            [cs.seq]).fetchall()
    assert row and row[0][0] == "weather"


@pytest.mark.parametrize("frac", [(0.2, 0.25, 0.55, 0.6), (0.3, 0.3, 0.42, 0.4),
                                  (0.0, 0.0, 1.0, 1.0)])
@pytest.mark.parametrize("scan", [1, 10**9])
def test_area_cells_by_rows_or_by_a_grid_mask_are_the_brute_force_cells(store, up, frac, scan,
                                                                         monkeypatch):
    """An area's cells are the valid cells whose centre lies in it, whether they are read
    off the window row by row (``scan`` 1: only a whole-grid window takes the mask) or off a
    grid-sized mask (``scan`` huge: every window does)."""
    from hophy_store.updates import ChangeRows, Operator
    from hophy_store.updates import context as ctx_mod
    from hophy_store.updates.areas import Area

    class ReadCells(Operator):  # a user's operator that only reads the area's cells
        operator = "read_cells"
        kind = "cost"

        def __init__(self, area):
            self.area, self.cells = Area.parse(area), None

        def params(self):
            return {"area": self.area.to_params()}

        def plan(self, ctx):
            self.cells = ctx.area_cells(self.area)
            return ChangeRows()

    monkeypatch.setattr(ctx_mod, "WHOLE_GRID_SCAN", scan)
    area = an_area(store, frac)
    state = read_state(store)
    want = np.flatnonzero(cell_centres_in(store, area).ravel() & state["cell_valid"])
    op = ReadCells(area)
    up.apply(op)
    assert op.cells.dtype == np.int64
    np.testing.assert_array_equal(op.cells, want)


def test_rain_everywhere_light_then_medium(store, up):
    before = read_state(store)
    every = np.arange(before["node_node_id"].size)
    cs1 = up.apply(Rain("light"))
    fr, we = expected_rain(before, every, "light")
    assert node_rows(cs1, "friction_factor") == fr and node_rows(cs1, "weather") == we
    mid = read_state(store)
    cs2 = up.apply(Rain("medium"))
    fr2, we2 = expected_rain(mid, every, "medium")
    assert node_rows(cs2, "friction_factor") == fr2 and node_rows(cs2, "weather") == we2
    # water/snow keeps friction 1.0 but still gets wet
    water = np.flatnonzero(before["node_landcover"] == CLASS_CODE["water_snow"])
    if water.size:
        assert not set(water.tolist()) & set(fr)
        assert set(water.tolist()) <= set(we)
    # the 'all' weather hyperedge is reused by the second rain
    n_he = store.con.execute("SELECT count(*) FROM hyperedges WHERE type = 'weather'").fetchall()
    assert n_he[0][0] == 1


# -- block -----------------------------------------------------------------------------------

def expected_block(state: dict, mask: np.ndarray, min_cells=4, min_fraction=0.08):
    valid = state["cell_valid"]
    blocked = np.zeros(valid.size, dtype=bool)
    blocked[state["blocked_cell_id"]] = True
    new = mask & valid & ~blocked
    all_blocked = blocked | new
    nodes = state["cell_gsnode_id"]
    count = np.bincount(nodes[all_blocked], minlength=state["node_node_id"].size)
    closed = (count >= min_cells) & (count >= min_fraction * state["node_area_cells"])
    feas = state["node_feasible"] & ~closed
    efeas = feas[state["edge_src"]] & feas[state["edge_dst"]]
    return np.flatnonzero(new), count, feas, efeas


def check_block(store, cs, before, mask, **kw):
    new_cells, count, feas, efeas = expected_block(before, mask, **kw)
    sel = cs.cells.attribute == "blocked"
    assert np.array_equal(cs.cells.ids["cell_id"][sel], new_cells)
    assert (cs.cells.new[sel] == 1).all() and (cs.cells.old[sel] == 0).all()
    old_count = before["node_blocked_cells"]
    exp_counts = {int(i): (float(old_count[i]), float(count[i]))
                  for i in np.flatnonzero(count != old_count)}
    assert node_rows(cs, "blocked_cells") == exp_counts
    exp_feas = {int(i): (float(before["node_feasible"][i]), float(feas[i]))
                for i in np.flatnonzero(feas != before["node_feasible"])}
    assert node_rows(cs, "feasible") == exp_feas
    changed = np.flatnonzero(efeas != before["edge_feasible"])
    got = sorted(zip(cs.edges.ids["src"].tolist(), cs.edges.ids["dst"].tolist()))
    assert got == sorted(zip(before["edge_src"][changed].tolist(),
                             before["edge_dst"][changed].tolist()))
    after = read_state(store)
    assert np.array_equal(after["node_blocked_cells"], count)
    assert np.array_equal(after["node_feasible"], feas)
    assert np.array_equal(after["edge_feasible"], efeas)
    assert np.array_equal(np.sort(after["blocked_cell_id"]),
                          np.flatnonzero(new_cells_mask(before, new_cells)))


def new_cells_mask(before, new_cells):
    m = np.zeros(before["cell_valid"].size, dtype=bool)
    m[before["blocked_cell_id"]] = True
    m[new_cells] = True
    return m


def test_block_matches_brute_force(store, up):
    area = an_area(store, (0.4, 0.4, 0.5, 0.5))
    before = read_state(store)
    cs = up.apply(Block(area))
    assert len(cs.edges) > 0 and node_rows(cs, "feasible")
    check_block(store, cs, before, cell_centres_in(store, area))
    assert store.con.execute("SELECT count(*) FROM hyperedges WHERE type = 'blockage'"
                             ).fetchall()[0][0] == 1


def test_block_thresholds_are_configurable(store, up):
    area = an_area(store, (0.4, 0.4, 0.45, 0.45))
    before = read_state(store)
    cs = up.apply(Block(area, min_cells=50, min_fraction=0.5))
    check_block(store, cs, before, cell_centres_in(store, area), min_cells=50, min_fraction=0.5)


def test_block_then_rain_then_overlapping_block(store, up):
    a1 = an_area(store, (0.3, 0.3, 0.5, 0.5))
    a2 = an_area(store, (0.45, 0.45, 0.7, 0.6))
    before = read_state(store)
    cs = up.apply(Block(a1))
    check_block(store, cs, before, cell_centres_in(store, a1))
    mid = read_state(store)
    cs = up.apply(Rain("medium", a2))
    fr, we = expected_rain(mid, touched_nodes(mid, cell_centres_in(store, a2)), "medium")
    assert node_rows(cs, "friction_factor") == fr and node_rows(cs, "weather") == we
    assert len(cs.edges) == 0
    mid2 = read_state(store)
    cs = up.apply(Block(a2))
    check_block(store, cs, mid2, cell_centres_in(store, a2))


def test_clear_everything_restores_the_build_state(store, up):
    initial = read_state(store)
    up.apply(Block(an_area(store, (0.3, 0.3, 0.5, 0.5))))
    up.apply(Rain("light"))
    up.apply(Rain("medium", an_area(store)))
    cs = up.apply(Clear())
    assert cs.kind == "feasibility"
    # feasibility rows come before cost rows
    attrs = list(dict.fromkeys(cs.nodes.attribute.tolist()))
    assert attrs == ["blocked_cells", "feasible", "friction_factor", "weather"]
    assert_same_state(read_state(store), initial)


def test_clear_in_area_only_touches_that_area(store, up):
    a1 = an_area(store, (0.1, 0.1, 0.3, 0.3))
    a2 = an_area(store, (0.6, 0.6, 0.8, 0.8))
    up.apply(Block(a1))
    up.apply(Rain("light", a1))
    keep = read_state(store)
    up.apply(Block(a2))
    up.apply(Rain("light", a2))
    up.apply(Clear("block", area=a2))
    up.apply(Clear("rain", area=a2))
    assert_same_state(read_state(store), keep)


def blocked_run_rows(s) -> np.ndarray:
    return np.array(s.con.execute("SELECT cell_lo, cell_hi, seq FROM blocked_runs "
                                  "ORDER BY cell_lo").fetchall(), dtype=np.int64).reshape(-1, 3)


def test_blocked_runs_keep_each_cells_seq_through_partial_clears(store, up, gardiner_grid):
    """The run table against a per-cell reference: overlapping blocks at two seqs, then a clear
    of an area cutting across both; runs stay disjoint and non-empty, each cell keeps the seq
    that blocked it."""
    n = gardiner_grid.height * gardiner_grid.width
    ref = np.zeros(n, dtype=np.int64)  # 0: not blocked, else the seq that blocked it
    for frac in ((0.1, 0.1, 0.5, 0.5), (0.3, 0.3, 0.7, 0.7)):
        cs = up.apply(Block(an_area(store, frac)))
        on = cs.cells.ids["cell_id"][cs.cells.new == 1]
        assert (ref[on] == 0).all()  # a block changes only cells not blocked before
        ref[on] = cs.seq
    cs = up.apply(Clear("block", area=an_area(store, (0.2, 0.4, 0.6, 0.45))))
    assert len(cs.cells) > 0
    ref[cs.cells.ids["cell_id"]] = 0
    runs = blocked_run_rows(store)
    assert (runs[:, 1] > runs[:, 0]).all() and (runs[1:, 0] >= runs[:-1, 1]).all()
    got = np.zeros(n, dtype=np.int64)
    for lo, hi, seq in runs:
        got[lo:hi] = seq
    assert np.array_equal(got, ref)
    view = store.con.execute("SELECT cell_id, node_id, seq FROM blocked_cells ORDER BY cell_id"
                             ).fetchnumpy()
    assert np.array_equal(view["cell_id"], np.flatnonzero(ref))
    assert np.array_equal(view["seq"], ref[ref > 0])
    assert np.array_equal(view["node_id"], up.mirror.node_of_cell[np.flatnonzero(ref)])
    assert np.array_equal(store.blocked_cell_ids(), np.flatnonzero(ref))


def test_cell_changes_are_stored_as_runs_and_read_back_exactly(store, up):
    css = [up.apply(Block(an_area(store, (0.1, 0.1, 0.5, 0.5)))),
           up.apply(Relabel("barren", area=an_area(store, (0.4, 0.2, 0.6, 0.3)))),
           up.apply(Clear("block", area=an_area(store, (0.2, 0.2, 0.3, 0.6))))]
    n_cells = sum(len(cs.cells) for cs in css)
    n_runs = store.con.execute("SELECT count(*) FROM change_cell_runs").fetchall()[0][0]
    assert 0 < n_runs < n_cells / 10  # polygons make long runs
    assert changes_since(store, 0) == css
    rows = store.con.execute("SELECT seq, cell_id, attribute, old_value, new_value FROM "
                             "change_cells ORDER BY seq, attribute, cell_id").fetchall()
    want = sorted(((cs.seq, int(i), str(a), float(o), float(n)) for cs in css
                   for i, a, o, n in zip(cs.cells.ids["cell_id"], cs.cells.attribute,
                                         cs.cells.old, cs.cells.new)),
                  key=lambda r: (r[0], r[2], r[1]))
    assert [tuple(r) for r in rows] == want


# -- inverses, commutation, relabel, agents ---------------------------------------------------

def test_each_change_set_then_its_inverse_restores_the_state(store, up):
    area = an_area(store, (0.35, 0.35, 0.55, 0.55))
    up.apply(Rain("light"))  # a non-trivial starting state
    up.apply(Block(an_area(store, (0.5, 0.5, 0.6, 0.6))))
    ops = [Rain("medium", area), Block(area), Clear("block"), Clear(),
           Relabel("barren", area=area), SetAgentFeasibility("jackal", False, area=area),
           Relabel("water_snow", within=("landcover=shrub", "grade_bin=1"))]
    for op in ops:
        start = read_state(store)
        cs = up.apply(op)
        assert not cs.is_empty(), op
        inv = up.apply(Inverse(cs))
        assert inv.kind == cs.kind and inv.params["inverse_of"] == cs.seq
        assert_same_state(read_state(store), start)
        up.apply(op)  # leave the change in place for the next operator


def test_inverse_out_of_order_is_refused(store, up):
    area = an_area(store)
    cs1 = up.apply(Rain("light", area))
    up.apply(Rain("medium", area))
    with pytest.raises(InputError, match="newest first"):
        up.apply(Inverse(cs1))


def test_disjoint_operators_commute(tmp_path, gardiner_store_path):
    ops = []
    states = []
    for order in (0, 1):
        path = tmp_path / f"c{order}.duckdb"
        shutil.copy(gardiner_store_path, path)
        with open_store(path, write=True) as s:
            up = Updater(s)
            ops = [Rain("medium", an_area(s, (0.2, 0.2, 0.6, 0.6))),
                   Block(an_area(s, (0.4, 0.4, 0.7, 0.7))),
                   SetAgentFeasibility("husky", False, within=("landcover=forest",))]
            for op in (ops if order == 0 else ops[::-1]):
                up.apply(op)
            states.append(read_state(s))
    assert_same_state(states[0], states[1])


def test_relabel_keeps_nodes_cells_and_memberships_consistent(store, up):
    area = an_area(store, (0.3, 0.3, 0.5, 0.5))
    up.apply(Rain("light", area))
    cs = up.apply(Relabel("wetland", area=area))
    st = read_state(store)
    nodes = touched_nodes(st, cell_centres_in(store, area))
    assert (st["node_landcover"][nodes] == CLASS_CODE["wetland"]).all()
    gb = st["node_grade_bin"].astype(int)
    lab = np.where(gb == 3, 25, 3 * (st["node_landcover"].astype(int) - 1) + gb + 1)
    assert np.array_equal(st["node_label"], lab)
    cells = np.isin(st["cell_gsnode_id"], nodes) & st["cell_valid"]
    assert (st["cell_landcover"][cells] == CLASS_CODE["wetland"]).all()
    lc_he = dict(store.con.execute("SELECT key, hyperedge_id FROM hyperedges").fetchall())
    wet = st["member_node_id"][st["member_hyperedge_id"] == lc_he["landcover=wetland"]]
    assert np.array_equal(np.sort(wet), np.flatnonzero(st["node_landcover"] == CLASS_CODE["wetland"]))
    # rained nodes take wetland's friction
    fr = node_rows(cs, "friction_factor")
    assert fr and all(abs(new - (1 - RAIN_FRICTION_REDUCTION["wetland"][0])) < 1e-12
                      for _, new in fr.values())
    # agent bitmask equals the agent hyperedge membership for every agent
    for name, bit in store.con.execute("SELECT name, bit FROM agents").fetchall():
        members = st["member_node_id"][st["member_hyperedge_id"] == lc_he[f"agent={name}"]]
        bits = np.flatnonzero((st["node_agent_mask"].astype(np.uint64) >> np.uint64(bit)) & np.uint64(1))
        assert np.array_equal(np.sort(members), bits), name


def test_agent_feasibility_within_hyperedges(store, up):
    st = read_state(store)
    cs = up.apply(SetAgentFeasibility("jackal", False,
                                      within=("landcover=forest", "grade_bin=0", "agent=jackal")))
    bit = store.agent_bit("jackal")
    has = ((st["node_agent_mask"].astype(np.uint64) >> np.uint64(bit)) & np.uint64(1)) == 1
    exp = np.flatnonzero((st["node_landcover"] == 1) & (st["node_grade_bin"] == 0) & has)
    assert np.array_equal(cs.nodes.ids["node_id"], exp) and exp.size
    assert cs.params["agent_bits"] == {"jackal": bit}


def test_scan_dispatch_gives_the_same_change_sets(tmp_path, gardiner_store_path):
    results = []
    for dispatch in ("indexed", "scan"):
        path = tmp_path / f"{dispatch}.duckdb"
        shutil.copy(gardiner_store_path, path)
        with open_store(path, write=True) as s:
            up = Updater(s, dispatch=dispatch)
            area = an_area(s)
            ops = [Rain("light", area), Block(area), Clear("rain", area=area),
                   SetAgentFeasibility("husky", False, within=("landcover=shrub", "agent=jackal")),
                   Relabel("forest", within=("landcover=herbaceous", "grade_bin=2")), Clear()]
            results.append([up.apply(op) for op in ops])
    for a, b in zip(*results):
        assert a.nodes.equals(b.nodes) and a.edges.equals(b.edges) and a.cells.equals(b.cells)


# -- outbox, read-back, no-ops ---------------------------------------------------------------

def test_a_failure_mid_transaction_commits_nothing(store):
    def fail(con, cs):
        con.execute("SELECT * FROM no_such_table").fetchall()

    initial = read_state(store)
    log = store.con.execute("SELECT count(*) FROM changelog").fetchall()
    up = Updater(store, before_commit=fail)
    area = an_area(store)
    for op in (Rain("light", area), Block(area), Relabel("barren", area=area)):
        with pytest.raises(Exception, match="no_such_table"):
            up.apply(op)
        assert_same_state(read_state(store), initial)
        assert store.con.execute("SELECT count(*) FROM changelog").fetchall() == log
        for t in ("change_nodes", "change_edges", "change_cells"):
            assert store.con.execute(f"SELECT count(*) FROM {t}").fetchall()[0][0] == 0
        assert store.con.execute("SELECT count(*) FROM hyperedges WHERE created_seq > 0"
                                 ).fetchall()[0][0] == 0
    up.before_commit = None
    cs = up.apply(Block(area))  # the mirror was not touched by the failed attempts
    assert cs.seq == 1
    check_block(store, cs, initial, cell_centres_in(store, area))


def test_changes_since_equals_what_apply_returned(store, up):
    area = an_area(store)
    ops = [Rain("light"), Block(area), Relabel("developed", area=area),
           SetAgentFeasibility("husky", True, nodes=[0, 1, 2]), Clear("rain"), Clear()]
    returned = [up.apply(op) for op in ops]
    assert [c.seq for c in returned] == list(range(1, len(ops) + 1))
    back = up.changes_since(0)
    assert len(back) == len(returned)
    for a, b in zip(returned, back):
        assert a == b, a.seq
        assert ChangeSet.from_bytes(a.to_bytes()) == a
    assert up.changes_since(3) == returned[3:]
    assert up.changes_since(len(ops)) == []
    rows = store.con.execute("SELECT n_nodes, n_edges, n_cells FROM changelog WHERE seq > 0 "
                             "ORDER BY seq").fetchall()
    assert rows == [c.counts() for c in returned]
    for c in returned:  # counts are distinct ids, not rows (a node can change several attributes)
        assert c.counts()[0] == len(set(c.nodes.ids["node_id"].tolist()))


def test_a_no_op_update_still_takes_a_seq(store, up):
    cs = up.apply(Clear())
    assert cs.is_empty() and cs.seq == 1
    assert store.seq() == 1


def test_one_statement_updates_several_columns_and_keeps_the_others(store, up):
    """Rain changes the weather of every node but the friction only where the class has a
    reduction (not water/snow): the one wide UPDATE must leave those frictions alone."""
    before = read_state(store)
    cs = up.apply(Rain("light"))
    after = read_state(store)
    fr, we = node_rows(cs, "friction_factor"), node_rows(cs, "weather")
    assert set(fr) < set(we), "some nodes change weather only"
    expect_f = before["node_friction_factor"].copy()
    for node, (_, new) in fr.items():
        expect_f[node] = new
    assert np.array_equal(after["node_friction_factor"], expect_f)
    assert set(after["node_weather"].tolist()) == {"light"}
    for k in before:
        if k not in ("node_friction_factor", "node_weather"):
            assert np.array_equal(before[k], after[k]), k


def test_a_second_writer_is_refused_with_the_fix(store):
    first, second = Updater(store), Updater(store)
    first.apply(Rain("light"))
    with pytest.raises(StoreError, match="one Updater per store"):
        second.apply(Rain("medium"))
    assert store.seq() == 1
    assert first.apply(Clear()).seq == 2  # the first updater still writes


# -- bad parameters ------------------------------------------------------------------------------

def test_bad_parameters_say_the_fix(store, up):
    with pytest.raises(InputError, match="light"):
        Rain("heavy")
    with pytest.raises(InputError, match="Clear"):
        Rain("dry")
    with pytest.raises(InputError, match="min_cells"):
        Block(an_area(store), min_cells=0)
    with pytest.raises(InputError, match="min_fraction"):
        Block(an_area(store), min_fraction=1.5)
    with pytest.raises(InputError, match="needs an area"):
        Block(None)
    with pytest.raises(InputError, match="empty"):
        Rain("light", Polygon())
    with pytest.raises(InputError, match="not a valid polygon"):
        Rain("light", Polygon([(0, 0), (1, 1), (1, 0), (0, 1)]))
    with pytest.raises(InputError, match="Polygon"):
        Rain("light", shapely.Point(0, 0).buffer(1).exterior)
    with pytest.raises(InputError, match="does not exist"):
        Rain("light", "/no/such/area.geojson")
    with pytest.raises(InputError, match="lon/lat"):
        Rain("light", {"type": "Polygon", "coordinates": [[(5e5, 4e6), (5e5 + 10, 4e6),
                                                           (5e5, 4e6 + 10), (5e5, 4e6)]]})
    with pytest.raises(InputError, match="outside the map"):
        up.apply(Rain("light", box(0, 0, 100, 100)))
    with pytest.raises(InputError, match="Clear"):
        Clear("snow")
    with pytest.raises(InputError, match="HOPHY class"):
        Relabel("lava", nodes=[1])
    with pytest.raises(InputError, match="nodes="):
        Relabel("forest")
    with pytest.raises(InputError, match="out of range"):
        up.apply(Relabel("forest", nodes=[10**7]))
    with pytest.raises(NotFoundError, match="known agents"):
        up.apply(SetAgentFeasibility("rover", True, nodes=[1]))
    with pytest.raises(NotFoundError, match="hyperedge"):
        up.apply(Rain("light", within=("region=nowhere",)))
    with pytest.raises(InputError, match="dispatch"):
        Updater(store, dispatch="fast")
    assert store.seq() == 0  # nothing was committed


def test_lonlat_geojson_area(store, up, tmp_path):
    from rasterio.warp import transform_geom
    from shapely.geometry import mapping

    area = an_area(store)
    lonlat = transform_geom(store.grid.crs, "EPSG:4326", mapping(area))
    f = tmp_path / "area.geojson"
    import json
    f.write_text(json.dumps({"type": "Feature", "geometry": lonlat, "properties": {}}))
    cs_file = up.apply(Rain("light", f))
    nodes_store_crs = touched_nodes(read_state(store), cell_centres_in(store, area))
    got = np.unique(cs_file.nodes.ids["node_id"])
    # reprojection moves edges by well under a cell: the node sets nearly coincide
    assert np.setdiff1d(got, nodes_store_crs).size <= 0.05 * got.size


def test_read_only_store_refuses_an_updater(gardiner_store_path):
    with open_store(gardiner_store_path) as s:
        with pytest.raises(InputError, match="write=True"):
            Updater(s)
        with pytest.raises(ReadOnlyError):
            s.transaction()


def _threads(s) -> int:
    return int(s._raw_con().execute("SELECT current_setting('threads')").fetchall()[0][0])


def test_updates_run_on_one_duckdb_thread_and_any_other_use_restores_them(store):
    store._raw_con().execute("SET threads = 2")
    up = Updater(store)
    up.apply(Rain("light"))
    assert _threads(store) == 1  # kept for the next update
    up.apply(Clear("rain"))
    assert _threads(store) == 1
    assert store.sql("SELECT count(*) AS n FROM gsnodes").column("n")[0].as_py() > 0
    assert _threads(store) == 2  # a read gets every thread back
    cs = up.apply(Rain("medium"))
    assert cs.seq == 3 and store.seq() == 3 and _threads(store) == 2


@settings(max_examples=60, deadline=None)
@given(hst.integers(0, 2**31 - 1), hst.integers(1, 3), hst.booleans(), hst.floats(0.3, 300.0))
def test_area_cells_equal_a_centre_scan_of_every_cell(gardiner_grid, seed, parts, hole, size):
    """Random star-shaped polygons (some with holes, some multi-part, some smaller than a
    cell, some running off the map): the cells an area selects are exactly the cells whose
    centre lies strictly inside it, as a shapely scan of every cell centre finds them (or the
    touched cells for an area inside one cell)."""
    from shapely.geometry import MultiPolygon
    from shapely.ops import unary_union

    from hophy_store.updates import Area

    g = gardiner_grid
    rng = np.random.default_rng(seed)
    a = abs(g.transform[0])
    x0, y0, x1, y1 = g.bounds()
    polys = []
    for _ in range(parts):
        cx, cy = rng.uniform(x0 - 5 * a, x1 + 5 * a), rng.uniform(y0 - 5 * a, y1 + 5 * a)
        ang = np.sort(rng.uniform(0, 2 * np.pi, 9))
        rad = size * a * rng.uniform(0.4, 1.0, 9)
        shell = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], axis=1)
        holes = [np.stack([cx + 0.25 * rad * np.cos(ang), cy + 0.25 * rad * np.sin(ang)], axis=1)
                 ] if hole else []
        polys.append(Polygon(shell, holes))
    polys = [p for p in polys if p.is_valid]
    try:
        geom = unary_union(polys)
    except shapely.errors.GEOSException:  # a degenerate draw; nothing to compare
        return
    if not polys or not geom.is_valid or geom.is_empty or geom.geom_type not in ("Polygon", "MultiPolygon"):
        return
    if isinstance(geom, MultiPolygon) and len(geom.geoms) == 0:
        return
    gx0, gy0, gx1, gy1 = geom.bounds
    area = Area(geom)
    if gx1 < x0 or gx0 > x1 or gy1 < y0 or gy0 > y1:
        with pytest.raises(InputError, match="outside"):
            area.cell_mask(g)
        return
    rows, cols = np.divmod(np.arange(g.n_cells), g.width)
    x, y = g.cell_to_map(rows, cols)
    want = shapely.contains_xy(geom, x, y)
    if not want.any():
        hx, hy = abs(g.transform[0]) / 2, abs(g.transform[4]) / 2
        want = shapely.intersects(geom, shapely.box(x - hx, y - hy, x + hx, y + hy))
    if not want.any():
        with pytest.raises(InputError, match="covers no cell"):
            area.cell_mask(g)
        return
    got = area.cell_mask(g).ravel()
    assert np.array_equal(got, want)


def test_area_digest_equals_the_packed_whole_grid_mask():
    """The span-limited digest names an area exactly as hashing the whole packed mask does
    (hyperedge keys of stores written before stay valid)."""
    import hashlib

    from hophy_store.updates.areas import cells_digest

    rng = np.random.default_rng(5)
    for n in (1, 7, 8, 9, 64, 1001):
        for k in (0, 1, 3, n):
            cells = np.sort(rng.choice(n, min(k, n), replace=False)).astype(np.int64)
            bits = np.zeros(n, dtype=bool)
            bits[cells] = True
            want = hashlib.sha1(np.packbits(bits).tobytes()).hexdigest()
            assert cells_digest(cells, n) == want, (n, k)


# -- the package layout and the store's write contract ----------------------------------------

def test_every_name_code_imports_from_the_updates_package_still_imports():
    import hophy_store.updates as updates
    from hophy_store.updates import areas, context, mirror, operators, rows, updater, writer

    for name in ("Rain", "Block", "Clear", "SetAgentFeasibility", "Relabel", "Inverse", "Area",
                 "Updater", "changes_since", "define_hyperedge", "Operator",
                 "UpdateContext", "ChangeRows", "changed_nodes", "changed_cells", "Mirror"):
        assert hasattr(updates, name), name
    assert updates.Rain is operators.Rain and updates.Area is areas.Area
    assert updates.Updater is updater.Updater and updates.Mirror is mirror.Mirror
    assert updates.UpdateContext is context.UpdateContext and updates.ChangeRows is rows.ChangeRows
    assert writer.write_state.__module__ == "hophy_store.updates.writer"


def _held_by_this_thread(store) -> bool:
    """Whether another thread finds the store lock taken."""
    got: list[bool] = []

    def try_lock() -> None:
        got.append(store._lock.acquire(blocking=False))
        if got[0]:
            store._lock.release()

    t = threading.Thread(target=try_lock)
    t.start()
    t.join()
    return not got[0]


def test_store_write_commits_or_rolls_back_and_runs_on_one_thread(store):
    store.con.execute("SET threads = 2")
    with store.write() as con:
        assert _held_by_this_thread(store)
        assert con.execute("SELECT current_setting('threads')").fetchall()[0][0] == 1
        con.execute("UPDATE gsnodes SET friction_factor = 0.5 WHERE node_id = 3")
    assert not _held_by_this_thread(store)
    with pytest.raises(RuntimeError, match="boom"):
        with store.write() as con:
            con.execute("UPDATE gsnodes SET friction_factor = 0.25 WHERE node_id = 3")
            raise RuntimeError("boom")
    assert not _held_by_this_thread(store)
    with store.read() as con:
        assert _held_by_this_thread(store)
        assert con.execute("SELECT current_setting('threads')").fetchall()[0][0] == 2
        got = con.execute("SELECT friction_factor FROM gsnodes WHERE node_id = 3").fetchall()
    assert got == [(0.5,)]
    store.close()
    with pytest.raises(StoreError, match="closed"):
        store.write().__enter__()
    with pytest.raises(StoreError, match="closed"):
        store.read().__enter__()
    assert not _held_by_this_thread(store)


def test_store_write_is_refused_on_a_read_only_store(gardiner_store_path):
    with open_store(gardiner_store_path) as s:
        with pytest.raises(ReadOnlyError, match="write=True"):
            s.write()
        with s.read() as con:  # reading is fine
            assert con.execute("SELECT count(*) FROM gsnodes").fetchall()[0][0] > 0


# -- operators written outside the library ------------------------------------------------------

@dataclass(frozen=True)
class SetFriction(Operator):
    """Every GSNode of one land-cover class takes the friction factor ``factor``."""

    landcover: str
    factor: float
    operator: ClassVar[str] = "set_friction"

    @property
    def kind(self) -> str:
        return "cost"

    def params(self) -> dict[str, Any]:
        return {"landcover": self.landcover, "factor": self.factor}

    def plan(self, ctx: UpdateContext) -> ChangeRows:
        rows = ctx.support(("friction_factor",),
                           ctx.within_filters((f"landcover={self.landcover}",)))
        ids = rows["node_id"]
        return ChangeRows(nodes=[changed_nodes(ids, "friction_factor", rows["friction_factor"],
                                               np.full(ids.shape, self.factor))])


@dataclass(frozen=True)
class CloseAround(Operator):
    """Close for ``agent`` every GSNode with a cell within ``radius`` cells of (row, col)."""

    agent: str
    row: int
    col: int
    radius: int
    operator: ClassVar[str] = "close_around"

    @property
    def kind(self) -> str:
        return "feasibility"

    def params(self) -> dict[str, Any]:
        return {"agent": self.agent, "cell": [self.row, self.col], "radius": self.radius}

    def plan(self, ctx: UpdateContext) -> ChangeRows:
        g, r = ctx.grid, self.radius
        rr, cc = np.mgrid[max(self.row - r, 0):min(self.row + r + 1, g.height),
                          max(self.col - r, 0):min(self.col + r + 1, g.width)]
        near = (rr - self.row) ** 2 + (cc - self.col) ** 2 <= r * r
        nodes = ctx.mirror.touched_nodes((rr * g.width + cc)[near])
        bit = ctx.agent_bit(self.agent)
        rows = ctx.support(("agent_mask",), [("nodes", nodes), ("agent", bit)])
        ids = rows["node_id"]
        return ChangeRows(nodes=[changed_nodes(ids, AGENT_PREFIX + self.agent,
                                               np.ones(ids.size), np.zeros(ids.size))],
                          agent_bits={self.agent: bit})


@pytest.mark.parametrize("dispatch", ["indexed", "scan"])
def test_a_user_operator_sets_friction_as_a_scan_of_gsnodes_says(store, dispatch):
    up = Updater(store, dispatch=dispatch)
    up.apply(Rain("light", an_area(store)))  # some shrub nodes already have the new factor
    factor = 1.0 - RAIN_FRICTION_REDUCTION["shrub"][0]
    scan = store.con.execute("SELECT node_id, landcover, friction_factor FROM gsnodes "
                             "ORDER BY node_id").fetchnumpy()
    shrub = scan["landcover"] == CLASS_CODE["shrub"]
    want = {int(i): (float(f), factor) for i, f in
            zip(scan["node_id"][shrub], scan["friction_factor"][shrub]) if f != factor}
    assert want and (shrub & (scan["friction_factor"] == factor)).any()

    cs = up.apply(SetFriction("shrub", factor))
    assert (cs.seq, cs.operator, cs.kind) == (2, "set_friction", "cost")
    assert cs.params == {"landcover": "shrub", "factor": factor}
    assert node_rows(cs, "friction_factor") == want
    assert set(cs.nodes.attribute.tolist()) == {"friction_factor"}
    assert len(cs.edges) == 0 and len(cs.cells) == 0
    after = store.con.execute("SELECT friction_factor FROM gsnodes ORDER BY node_id").fetchnumpy()
    expect = scan["friction_factor"].copy()
    expect[shrub] = factor
    assert np.array_equal(after["friction_factor"], expect)
    assert changes_since(store, 1) == [cs]
    assert up.changes_since(0)[-1] == cs
    inv = up.apply(Inverse(cs))  # the inverse works on a user operator's change set too
    assert node_rows(inv, "friction_factor") == {i: (n, o) for i, (o, n) in want.items()}


def test_a_user_operator_closes_nodes_near_a_point_for_one_agent(store, up):
    g = store.grid
    row, col, radius = g.height // 2, g.width // 3, 12
    # brute force, before: every cell of the layers table, every GSNode of the gsnodes table
    cells = store.con.execute("SELECT cell_row, cell_col, gsnode_id FROM layers "
                              "ORDER BY cell_id").fetchnumpy()
    near = ((cells["cell_row"].astype(np.int64) - row) ** 2
            + (cells["cell_col"].astype(np.int64) - col) ** 2 <= radius ** 2)
    touched = np.unique(cells["gsnode_id"][near & (cells["gsnode_id"] >= 0)])
    was = store.con.execute("SELECT agent_mask FROM gsnodes ORDER BY node_id").fetchnumpy()
    was = was["agent_mask"].astype(np.uint64)
    bit, other = store.agent_bit("jackal"), store.agent_bit("husky")

    def has(masks, b):
        return ((masks >> np.uint64(b)) & np.uint64(1)) == 1

    want_ids = touched[has(was[touched], bit)]
    assert want_ids.size > 1

    cs = up.apply(CloseAround("jackal", row, col, radius))
    assert (cs.operator, cs.kind) == ("close_around", "feasibility")
    assert cs.nodes.ids["node_id"].tolist() == want_ids.tolist()
    assert set(cs.nodes.attribute.tolist()) == {"agent:jackal"}
    assert (cs.nodes.old == 1).all() and (cs.nodes.new == 0).all()
    assert len(cs.edges) == 0 and len(cs.cells) == 0
    assert cs.params["agent_bits"] == {"jackal": bit}
    # the updater counts the cells that became impassable (none was blocked)
    n_cells = int(np.isin(cells["gsnode_id"], want_ids).sum())
    assert cs.params["agent_cells"] == {"jackal": {"impassable": n_cells, "passable": 0}}

    after = read_state(store)
    now = after["node_agent_mask"].astype(np.uint64)
    expect = was.copy()
    expect[want_ids] &= ~(np.uint64(1) << np.uint64(bit))
    assert np.array_equal(now, expect)  # only jackal's bit, only on those nodes
    assert np.array_equal(has(now, other), has(was, other))
    he = dict(store.con.execute("SELECT key, hyperedge_id FROM hyperedges").fetchall())
    members = after["member_node_id"][after["member_hyperedge_id"] == he["agent=jackal"]]
    assert np.array_equal(np.sort(members), np.flatnonzero(has(now, bit)))
    assert changes_since(store, 0) == [cs]


def test_a_user_operator_that_breaks_the_contract_commits_nothing(store, up):
    @dataclass(frozen=True)
    class NoRows(SetFriction):
        def plan(self, ctx: UpdateContext) -> ChangeRows:
            return None  # type: ignore[return-value]

    @dataclass(frozen=True)
    class NoBit(CloseAround):
        def plan(self, ctx: UpdateContext) -> ChangeRows:
            rows = super().plan(ctx)
            return ChangeRows(nodes=rows.nodes)

    @dataclass(frozen=True)
    class BadColumn(SetFriction):
        def plan(self, ctx: UpdateContext) -> ChangeRows:
            ctx.support(("mean_elev_m",), [])
            raise AssertionError("unreachable")

    @dataclass(frozen=True)
    class BadAttribute(SetFriction):
        def plan(self, ctx: UpdateContext) -> ChangeRows:
            return ChangeRows(nodes=[changed_nodes(np.array([1]), "speed", [1.0], [2.0])])

    initial = read_state(store)
    g = store.grid
    with pytest.raises(InputError, match="unknown change attribute"):
        up.apply(BadAttribute("shrub", 0.5))
    with pytest.raises(InputError, match="must return ChangeRows"):
        up.apply(NoRows("shrub", 0.5))
    with pytest.raises(InputError, match="agent_bits"):
        up.apply(NoBit("jackal", g.height // 2, g.width // 3, 12))
    with pytest.raises(InputError, match="support column"):
        up.apply(BadColumn("shrub", 0.5))
    with pytest.raises(NotImplementedError, match="plan"):
        up.apply(type("Bare", (Operator,), {"kind": "cost", "params": lambda self: {}})())
    assert_same_state(read_state(store), initial)
    assert store.seq() == 0
    assert up.apply(SetFriction("shrub", 0.5)).seq == 1  # the updater goes on


def test_mirror_touched_nodes_are_the_distinct_nodes_of_the_cells(store, up):
    """The nodes of any cell set, nodeless cells left out, sorted and distinct, as a plain
    ``np.unique`` of the store's cell layer gives them."""
    node_of_cell = store.con.execute(
        "SELECT gsnode_id FROM layers ORDER BY cell_id").fetchnumpy()["gsnode_id"]
    node_of_cell = np.asarray(node_of_cell, dtype=np.int64)
    rng = np.random.default_rng(3)
    n = node_of_cell.size
    nodeless = np.flatnonzero(node_of_cell < 0)
    assert nodeless.size, "the map has no cell of no node: the case below tests nothing"
    for cells in (np.arange(n), rng.choice(n, 500, replace=False), np.zeros(0, dtype=np.int64),
                  nodeless[:50], np.concatenate([nodeless[:5], [int(np.argmax(node_of_cell))]]),
                  rng.integers(0, n, 2000)):
        want = np.unique(node_of_cell[cells][node_of_cell[cells] >= 0])
        got = up.mirror.touched_nodes(cells)
        assert got.dtype == np.int32
        np.testing.assert_array_equal(got, want)
