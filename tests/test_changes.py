"""ChangeSet: canonical order, inverse, Arrow IPC encoding, mirroring a state; weather table."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from shapely.geometry import box

from hophy_store.changes import (ChangeSet, ChangeTable, apply_to_labels, cell_changes,
                                 cell_runs, concat, distinct_count, edge_changes, expand_runs,
                                 node_changes, CELL_IDS, EDGE_IDS, NODE_IDS)
from hophy_store.errors import InputError
from hophy_store.snapshot import NodeState, from_store
from hophy_store.store import open_store
from hophy_store.terrain import CLASS_CODE
from hophy_store.updates import Block, Rain, Relabel, SetAgentFeasibility, Updater
from hophy_store.weather import RAIN_FRICTION_REDUCTION, friction_factor, friction_table


def small_set(seq=3) -> ChangeSet:
    nodes = concat([node_changes(np.array([5, 2]), "friction_factor", [1.0, 1.0], [0.9, 0.85]),
                    node_changes(np.array([2]), "feasible", [1.0], [0.0]),
                    node_changes(np.array([7]), "agent:jackal", [1.0], [0.0])], NODE_IDS)
    return ChangeSet(seq, "rain", "cost", {"level": "light", "agent_bits": {"jackal": 0}},
                     "2024-01-01T00:00:00.000000+00:00", nodes,
                     edge_changes(np.array([2, 3]), np.array([3, 2]), "feasible", [1, 1], [0, 0]),
                     cell_changes(np.array([10, 11], dtype=np.int64), "blocked", [0, 0], [1, 1]),
                     elapsed_ms=1.5).canonical()


def test_canonical_order_puts_feasibility_before_cost():
    cs = small_set()
    assert cs.nodes.attribute.tolist() == ["feasible", "agent:jackal", "friction_factor",
                                           "friction_factor"]
    assert cs.nodes.ids["node_id"].tolist() == [2, 7, 2, 5]
    assert cs.affected_nodes().tolist() == [2, 3, 5, 7]


def test_inverse_swaps_and_reverses():
    cs = small_set()
    inv = cs.inverse()
    assert inv.nodes.ids["node_id"].tolist() == [5, 2, 7, 2]
    assert np.array_equal(inv.nodes.old, cs.nodes.new[::-1])
    assert np.array_equal(inv.nodes.new, cs.nodes.old[::-1])
    assert inv.inverse().nodes.equals(cs.nodes)


def test_bytes_round_trip_and_malformed_input():
    cs = small_set()
    data = cs.to_bytes()
    assert ChangeSet.from_bytes(data) == cs
    empty = ChangeSet(9, "clear", "feasibility", {}, "t")
    assert ChangeSet.from_bytes(empty.to_bytes()) == empty
    for bad in (b"", b"nonsense", data[:20], data[:-3], data + b"x",
                b"HOPHYCHG" + b"\x03\x00\x00\x00" + data[12:]):
        with pytest.raises(InputError):
            ChangeSet.from_bytes(bad)


@settings(max_examples=50, deadline=None)
@given(st.binary(max_size=300))
def test_from_bytes_never_crashes_unexpectedly(data):
    try:
        ChangeSet.from_bytes(b"HOPHYCHG" + data)
    except InputError:
        pass


def test_apply_to_state_checks_old_values():
    n = 10
    state = NodeState(np.ones(n), np.ones(n, bool), np.zeros(n, np.int32),
                      np.ones(n, np.uint64), ["dry"] * n)
    cs = small_set()
    new, blocked = cs.apply_to_state(state, np.array([3], dtype=np.int64))
    assert new.friction_factor[5] == 0.9 and new.friction_factor[2] == 0.85
    assert not new.feasible[2] and new.agent_mask[7] == 0 and new.agent_mask[6] == 1
    assert blocked.tolist() == [3, 10, 11]
    assert state.friction_factor[5] == 1.0  # input untouched
    back, b2 = cs.inverse().apply_to_state(new, blocked)
    assert np.array_equal(back.friction_factor, state.friction_factor)
    assert np.array_equal(back.agent_mask, state.agent_mask) and b2.tolist() == [3]
    with pytest.raises(InputError, match="resync"):
        cs.apply_to_state(new, blocked)  # applied twice: old values no longer match


def test_weather_table():
    t = friction_table()
    assert t.shape == (3, 9) and (t[0] == 1.0).all()
    assert friction_factor(CLASS_CODE["forest"], 1) == pytest.approx(0.92)
    assert friction_factor(CLASS_CODE["wetland"], 2) == pytest.approx(0.70)
    assert friction_factor(CLASS_CODE["water_snow"], 2) == 1.0
    assert len(RAIN_FRICTION_REDUCTION) == 8
    with pytest.raises(InputError):
        friction_factor(9, 1)


def test_planner_mirror_equals_the_store(tmp_path, gardiner_store_path):
    """A state mirrored with apply_to_state / apply_to_labels equals a fresh snapshot."""
    path = tmp_path / "m.duckdb"
    shutil.copy(gardiner_store_path, path)
    with open_store(path, write=True) as s:
        snap = from_store(s)
        state, blocked = snap.state, snap.blocked_cell_ids
        h, t = snap.hierarchy, snap.terrain
        lab = [h.node_landcover.copy(), h.node_label.copy(), h.node_grade_bin.copy(),
               t.landcover.copy(), h.label.copy()]
        up = Updater(s)
        x0, y0, x1, y1 = s.grid.bounds()
        a = box(x0 + 0.3 * (x1 - x0), y0 + 0.3 * (y1 - y0), x0 + 0.6 * (x1 - x0),
                y0 + 0.6 * (y1 - y0))
        for op in (Rain("medium", a), Block(a), Relabel("barren", area=a),
                   SetAgentFeasibility("husky", False, area=a)):
            cs = ChangeSet.from_bytes(up.apply(op).to_bytes())
            state, blocked = cs.apply_to_state(state, blocked)
            apply_to_labels(cs, *lab)
        fresh = from_store(s)
    for name in ("friction_factor", "feasible", "blocked_cells", "agent_mask"):
        assert np.array_equal(getattr(state, name), getattr(fresh.state, name)), name
    assert state.weather == fresh.state.weather
    assert np.array_equal(blocked, fresh.blocked_cell_ids)
    f = fresh.hierarchy
    for mine, theirs in zip(lab, [f.node_landcover, f.node_label, f.node_grade_bin,
                                  fresh.terrain.landcover, f.label]):
        assert np.array_equal(mine, theirs)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.integers(-2**40, 2**40), max_size=40), st.integers(0, 3))
def test_distinct_count_equals_unique(values, spread):
    ids = np.array(values, dtype=np.int64) >> (10 * spread)  # dense and sparse spans
    assert distinct_count(ids) == np.unique(ids).size


def test_weather_rows_apply_to_many_nodes_at_once():
    n = 5000
    state = NodeState(np.ones(n), np.ones(n, bool), np.zeros(n, np.int32),
                      np.zeros(n, np.uint64), ["dry"] * n)
    ids = np.arange(0, n, 3)
    cs = ChangeSet(1, "rain", "cost", {}, "2024-01-01T00:00:00.000000+00:00",
                   node_changes(ids, "weather", np.zeros(ids.size), np.full(ids.size, 2.0)))
    new, _ = cs.apply_to_state(state, np.zeros(0, np.int64))
    assert new.weather == ["medium" if i % 3 == 0 else "dry" for i in range(n)]
    assert state.weather == ["dry"] * n  # the input is not modified
    with pytest.raises(InputError, match="out of step"):
        cs.apply_to_state(new, np.zeros(0, np.int64))


@settings(max_examples=120, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 60), st.sampled_from(["blocked", "label", "landcover"]),
                          st.sampled_from([0.0, 1.0, 3.0, float("nan")]),
                          st.sampled_from([0.0, 1.0, 7.0])), max_size=80, unique_by=lambda r: r[:2]))
def test_cell_runs_round_trip_against_rows(rows):
    """Run encoding of canonical cell rows decodes to the same rows, and no two neighbouring
    runs could have been one (every run is maximal)."""
    t = cell_changes(np.array([r[0] for r in rows], dtype=np.int64),
                     np.array([r[1] for r in rows], dtype=str) if rows else "blocked",
                     [r[2] for r in rows], [r[3] for r in rows]).canonical(("blocked", "landcover",
                                                                           "label"))
    runs = t.to_runs()
    assert ChangeTable.from_runs(runs).equals(t)
    lo, hi = runs["cell_lo"].to_numpy(), runs["cell_hi"].to_numpy()
    assert (hi > lo).all() and int((hi - lo).sum()) == len(t)
    attr = np.asarray(runs["attribute"].to_pylist(), dtype=object)
    old, new = runs["old"].to_numpy(), runs["new"].to_numpy()
    same = ((hi[:-1] == lo[1:]) & (attr[:-1] == attr[1:])
            & ((old[:-1] == old[1:]) | (np.isnan(old[:-1]) & np.isnan(old[1:])))
            & (new[:-1] == new[1:]))
    assert not same.any()


@settings(max_examples=120, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 30), st.integers(0, 30),
                          st.sampled_from(["feasible", "friction_factor", "agent:jackal"]),
                          st.sampled_from([0.0, 1.0, 0.9, float("nan")]),
                          st.sampled_from([0.0, 1.0, 0.8])), max_size=80,
                unique_by=lambda r: (r[0], r[1], r[2])))
def test_change_groups_round_trip_against_rows(rows):
    """Grouped node and edge rows (the store's change tables) decode to the same rows up to
    order, every group is one (attribute, old, new) and no two groups share one."""
    attr = np.array([r[2] for r in rows], dtype=str)
    old = np.array([r[3] for r in rows], dtype=np.float64)
    new = np.array([r[4] for r in rows], dtype=np.float64)
    edges = ChangeTable({"src": np.array([r[0] for r in rows], dtype=np.int32),
                         "dst": np.array([r[1] for r in rows], dtype=np.int32)}, attr, old, new)
    g = edges.to_groups()
    assert g.column_names == ["attribute", "old", "new", "src_ids", "dst_ids"]
    back = ChangeTable.from_groups(g, EDGE_IDS)

    def key(t: ChangeTable) -> list:
        return sorted(zip(t.ids["src"].tolist(), t.ids["dst"].tolist(), t.attribute.tolist(),
                          np.nan_to_num(t.old, nan=-1).tolist(), t.new.tolist()))

    assert key(back) == key(edges)
    heads = [(a, -1.0 if np.isnan(o) else o, n) for a, o, n in
             zip(g["attribute"].to_pylist(), g["old"].to_pylist(), g["new"].to_pylist())]
    assert len(set(heads)) == len(heads) == len(set(zip(attr.tolist(),
                                                        np.nan_to_num(old, nan=-1).tolist(),
                                                        new.tolist())))
    for src, dst in zip(g["src_ids"].to_pylist(), g["dst_ids"].to_pylist()):
        assert list(zip(src, dst)) == sorted(zip(src, dst))


def test_expand_runs_and_cell_runs_invert_each_other():
    ids = np.array([3, 4, 5, 9, 10, 11, 12, 40], dtype=np.int64)
    seq = np.array([1, 1, 2, 2, 2, 2, 2, 5])
    lo, hi, s = cell_runs(ids, seq)
    assert lo.tolist() == [3, 5, 9, 40] and hi.tolist() == [5, 6, 13, 41]
    assert s.tolist() == [1, 2, 2, 5]
    back, run = expand_runs(lo, hi)
    assert np.array_equal(back, ids) and np.array_equal(s[run], seq)
    with pytest.raises(InputError, match="non-empty"):
        expand_runs(np.array([4]), np.array([4]))


def test_run_helpers_live_in_runs_and_stay_importable_from_changes():
    from hophy_store import changes, runs, store

    assert changes.cell_runs is runs.cell_runs and changes.expand_runs is runs.expand_runs
    assert store.cell_runs is runs.cell_runs  # the store needs only these, not change sets
    lo, hi, v = runs.cell_runs(np.array([0, 1, 2, 3]), np.array([np.nan, np.nan, 1.0, 1.0]))
    assert lo.tolist() == [0, 2] and hi.tolist() == [2, 4]  # NaNs agree with each other


def test_wire_encoding_of_a_blockage_is_small(tmp_path, gardiner_store_path):
    path = tmp_path / "g.duckdb"
    shutil.copy(gardiner_store_path, path)
    with open_store(path, write=True) as s:
        x0, y0, x1, y1 = s.grid.bounds()
        cs = Updater(s).apply(Block(box(x0 + 0.2 * (x1 - x0), y0 + 0.2 * (y1 - y0),
                                        x0 + 0.6 * (x1 - x0), y0 + 0.6 * (y1 - y0))))
    assert len(cs.cells) > 10_000
    data = cs.to_bytes()
    no_cells = ChangeSet(cs.seq, cs.operator, cs.kind, cs.params, cs.applied_at, cs.nodes,
                         cs.edges, elapsed_ms=cs.elapsed_ms).to_bytes()
    assert len(data) - len(no_cells) < len(cs.cells) / 4  # runs: well under a byte per cell
    assert ChangeSet.from_bytes(data) == cs


@pytest.mark.parametrize("scattered", [False, True])
def test_assign_cells_equals_a_scatter(scattered):
    """Run-by-run writes of cell rows (long runs) and cell-by-cell ones (scattered rows) both
    equal numpy's scatter of the new values."""
    rng = np.random.default_rng(11)
    n = 5000
    if scattered:
        ids = np.sort(rng.choice(n, 400, replace=False))
    else:
        ids = np.concatenate([np.arange(100, 900), np.arange(2000, 3500), np.arange(4000, 4010)])
    lab = rng.integers(0, 5, ids.size).astype(float)
    t = concat([cell_changes(ids, "blocked", np.zeros(ids.size), np.ones(ids.size)),
                cell_changes(ids, "label", np.zeros(ids.size), lab)], CELL_IDS).canonical(
        ("blocked", "landcover", "label"))
    for attr, dtype, vals in (("blocked", bool, np.ones(ids.size, dtype=bool)),
                              ("label", np.uint8, lab.astype(np.uint8))):
        got = np.zeros(n, dtype=dtype)
        t.assign_cells(attr, got)
        want = np.zeros(n, dtype=dtype)
        want[ids] = vals
        assert np.array_equal(got, want), attr
    untouched = np.full(n, 7, dtype=np.uint8)
    t.assign_cells("landcover", untouched)
    assert (untouched == 7).all()
