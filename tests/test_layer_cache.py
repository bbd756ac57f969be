"""The layer cache beside a store: what a snapshot reads from it equals what the store's
``layers`` table holds, and a cache that no longer matches the store is not used."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from hophy_store.derived import LAYER_COLUMNS, derived_dir, load_layer_cache
from hophy_store.snapshot import from_store
from hophy_store.store import create_store, open_store
from hophy_store.updates import Relabel, Updater

from conftest import TEST_AGENTS


def _layers_from_table(path: Path) -> dict[str, np.ndarray]:
    """The cell layers straight from the store's table (no cache involved)."""
    with open_store(path) as st:
        tab = st.con.sql("SELECT * FROM layers ORDER BY cell_id").to_arrow_table()
    return {c: tab[c].to_numpy(zero_copy_only=False) for c in LAYER_COLUMNS}


def _snapshot_layers(path: Path) -> dict[str, np.ndarray]:
    with open_store(path) as st:
        snap = from_store(st)
    t, h = snap.terrain, snap.hierarchy
    return {"valid": t.valid, "elevation_m": t.elevation_m, "landcover": t.landcover,
            "grade_pct": t.grade_pct, "roughness": t.roughness, "label": h.label,
            "gsnode_id": h.node_of_cell}


def _assert_same(snap: dict[str, np.ndarray], table: dict[str, np.ndarray]) -> None:
    for name, dtype in LAYER_COLUMNS.items():
        got = snap[name].ravel()
        assert got.dtype == dtype, name
        want = np.asarray(table[name]).astype(dtype)
        assert np.array_equal(got, want, equal_nan=got.dtype.kind == "f"), name


def _cache_in_use(path: Path) -> bool:
    with open_store(path) as st:
        return st._cached_layers() is not None


@pytest.fixture()
def built(tmp_path, gardiner_terrain, gardiner_hierarchy) -> Path:
    path = tmp_path / "g.duckdb"
    create_store(path, gardiner_terrain, gardiner_hierarchy, TEST_AGENTS, map_name="gardiner")
    return path


def test_new_store_has_a_cache_equal_to_its_table(built):
    assert (derived_dir(built) / "layers.json").is_file()
    assert _cache_in_use(built)
    _assert_same(_snapshot_layers(built), _layers_from_table(built))


def test_snapshot_without_cache_reads_the_table(built):
    with_cache = _snapshot_layers(built)
    shutil.rmtree(derived_dir(built))
    assert not _cache_in_use(built)
    without = _snapshot_layers(built)
    for name in LAYER_COLUMNS:
        assert np.array_equal(with_cache[name], without[name],
                              equal_nan=with_cache[name].dtype.kind == "f"), name
    with open_store(built) as st:
        assert st.ensure_layer_cache() is True
        assert st.ensure_layer_cache() is False
    assert _cache_in_use(built)


def test_relabel_makes_the_cache_stale_until_rewritten(built):
    with open_store(built, write=True) as st:
        node = int(np.argmax(st.load_hierarchy().node_area))
        Updater(st).apply(Relabel("barren", nodes=[node]))
    assert not _cache_in_use(built)  # the cache predates the relabel
    after = _snapshot_layers(built)
    table = _layers_from_table(built)
    _assert_same(after, table)
    assert (after["landcover"].ravel()[after["gsnode_id"].ravel() == node] ==
            table["landcover"][table["gsnode_id"] == node]).all()
    with open_store(built) as st:
        st.ensure_layer_cache()
    assert _cache_in_use(built)
    _assert_same(_snapshot_layers(built), _layers_from_table(built))


def test_cache_of_another_build_is_ignored(tmp_path, built, gardiner_terrain,
                                           gardiner_hierarchy):
    # tamper with the first store's cache, then hand it to a second build of the same map
    lc = np.load(derived_dir(built) / "layers.landcover.npy")
    np.save(derived_dir(built) / "layers.landcover.npy", np.full_like(lc, 7))
    assert _cache_in_use(built)  # same build: used (the stamp cannot see content)
    other = tmp_path / "o.duckdb"
    time.sleep(0.01)
    create_store(other, gardiner_terrain, gardiner_hierarchy, TEST_AGENTS, map_name="gardiner")
    shutil.rmtree(derived_dir(other))
    shutil.copytree(derived_dir(built), derived_dir(other))
    assert not _cache_in_use(other)
    _assert_same(_snapshot_layers(other), _layers_from_table(other))


@pytest.mark.parametrize("damage", ["format", "shape", "truncated", "dtype"])
def test_damaged_or_older_cache_is_ignored(built, damage):
    d = derived_dir(built)
    meta_p = d / "layers.json"
    meta = json.loads(meta_p.read_text())
    if damage == "format":
        meta["format"] = 0
        meta_p.write_text(json.dumps(meta))
    elif damage == "shape":
        meta["shape"] = [meta["shape"][1], meta["shape"][0]]
        meta_p.write_text(json.dumps(meta))
    elif damage == "truncated":
        p = d / "layers.elevation_m.npy"
        p.write_bytes(p.read_bytes()[:1000])
    else:
        p = d / "layers.gsnode_id.npy"
        np.save(p, np.load(p).astype(np.int64))
    with open_store(built) as st:
        mi = st.map_info
        assert load_layer_cache(built, mi.built_at, mi.grid, 0) is None
    _assert_same(_snapshot_layers(built), _layers_from_table(built))


def test_snapshots_from_the_cache_and_from_the_bus_hold_the_same_kinds_of_array(built):
    """Writable where a planner updates labels in place, read-only elsewhere, whichever way the
    snapshot came (the kernels are compiled per argument type)."""
    from hophy_store.snapshot import Snapshot

    with open_store(built) as st:
        cached = from_store(st)
    decoded = Snapshot.from_bytes(cached.to_bytes())
    for snap in (cached, decoded):
        t, h = snap.terrain, snap.hierarchy
        assert [a.flags.writeable for a in (t.landcover, h.label, t.valid, h.node_landcover,
                                            h.node_label, h.node_grade_bin)] == [True] * 6
        assert [a.flags.writeable for a in (t.elevation_m, t.grade_pct, t.roughness,
                                            h.node_of_cell)] == [False] * 4


def test_a_planner_on_a_snapshot_from_the_bus_applies_a_relabel(store_path):
    """A planner that joined with a decoded snapshot (an agent process) follows a relabel and
    answers like the full-grid oracle on the new costs."""
    from agents.costmodel import MLPCostModel
    from hophy_store.snapshot import Snapshot
    from hophy_store.terrain import CLASS_CODE
    from planner import Planner

    with open_store(store_path) as st:
        snap = Snapshot.from_bytes(from_store(st).to_bytes())
    p = Planner(snap, MLPCostModel(), "jackal")
    with open_store(store_path, write=True) as st:
        node = int(np.argmax(snap.hierarchy.node_area))
        p.apply(Updater(st).apply(Relabel("barren", nodes=[node])))
    assert (p.snapshot.terrain.landcover.ravel()[p.snapshot.hierarchy.node_of_cell.ravel() == node]
            == CLASS_CODE["barren"]).all()
    for s, g in (((30, 20), (340, 380)), ((300, 60), (60, 300))):
        got, want = p.query(s, g), p.query(s, g, method="astar", heuristic="octile")
        assert got.status == want.status
        if np.isfinite(want.cost):
            assert got.cost == pytest.approx(want.cost, rel=1e-9)


def _arrays(snap) -> dict[str, np.ndarray]:
    t, h, s = snap.terrain, snap.hierarchy, snap.state
    return {"valid": t.valid, "elevation_m": t.elevation_m, "landcover": t.landcover,
            "grade_pct": t.grade_pct, "roughness": t.roughness, "label": h.label,
            "node": h.node_of_cell, "node_label": h.node_label, "edge_src": h.edge_src,
            "friction": s.friction_factor, "blocked": snap.blocked_cell_ids}


def test_a_snapshot_without_its_layers_maps_them_from_the_cache(built):
    """Encoded with the cache's stamp, a snapshot leaves the cell layers out (a fraction of
    the bytes); decoded with that cache it equals the whole snapshot, array for array, with
    the same writable and read-only arrays; without it, or with a cache of another state,
    it is refused with what to do."""
    from hophy_store.derived import read_layer_cache
    from hophy_store.errors import InputError
    from hophy_store.snapshot import Snapshot

    with open_store(built) as st:
        stamp = st.current_layer_cache()
        snap = from_store(st)
    assert stamp is not None
    whole, thin = snap.to_bytes(), snap.to_bytes(layers_stamp=stamp)
    assert len(thin) * 4 < len(whole)
    cache = read_layer_cache(built)
    assert cache is not None and cache.stamp == stamp
    a, b = Snapshot.from_bytes(whole), Snapshot.from_bytes(thin, layers=cache)
    for name, arr in _arrays(a).items():
        assert np.array_equal(arr, _arrays(b)[name], equal_nan=arr.dtype.kind == "f"), name
        assert arr.flags.writeable == _arrays(b)[name].flags.writeable, name
    assert Snapshot.from_bytes(whole, layers=cache).seq == a.seq  # a whole one ignores it
    with pytest.raises(InputError, match="layer cache"):
        Snapshot.from_bytes(thin)
    with open_store(built, write=True) as st:  # a relabel: the cache is of an older state
        Updater(st).apply(Relabel("barren", nodes=[int(np.argmax(st.load_hierarchy().node_area))]))
        assert st.current_layer_cache() is None
        st.write_layer_cache()
    newer = read_layer_cache(built)
    assert newer is not None and newer.stamp != stamp
    with pytest.raises(InputError, match="hophy prepare"):
        Snapshot.from_bytes(thin, layers=newer)


def test_the_service_leaves_the_layers_out_only_for_its_current_cache(built):
    """Over the bus: a request naming the stamp of the service's current cache gets the thin
    snapshot, an empty request or an older stamp the whole one."""
    from hophy_store.bus import BusClient
    from hophy_store.bus_config import BusConfig, free_tcp_endpoint
    from hophy_store.derived import read_layer_cache
    from hophy_store.service import StoreService, snapshot_request
    from hophy_store.snapshot import Snapshot

    cache = read_layer_cache(built)
    assert cache is not None
    old = dict(cache.stamp, layers_seq=-1)
    ep = free_tcp_endpoint()
    with StoreService(built, BusConfig(mode="router", listen=(ep,))) as svc:
        with BusClient(BusConfig(mode="client", connect=(ep,)), svc.map_name, timeout_s=20) as c:
            _, whole = c.snapshot()
            _, thin = c.snapshot(request=snapshot_request(cache.stamp))
            _, stale = c.snapshot(request=snapshot_request(old))
            _, junk = c.snapshot(request=b"not json")
    assert len(thin) * 4 < len(whole) == len(stale) == len(junk)
    a, b = Snapshot.from_bytes(whole), Snapshot.from_bytes(thin, layers=cache)
    assert np.array_equal(a.hierarchy.node_of_cell, b.hierarchy.node_of_cell)
