"""The cost bank: pre-scored dry / light / medium costs beside the store.

A planner that starts from the bank and copies tiles out of it must hold, in every context,
exactly the costs the cost model scores for that context (checked against a planner without a
bank, which scores every tile), and its answers must equal the full-grid oracle's."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from hophy_store.mapped import memmap_of
from hophy_store.store import create_store, open_store
from hophy_store.updates import Area, Block, Clear, Rain, Relabel, SetAgentFeasibility, Updater
from planner import Planner, PlannerConfig
from planner.costbank import CostBank, bank_paths, block_moves_onto, costs_path
from planner.methods import query_with
from planner.prepare import prepare_cost_bank

PAIRS = (((30, 20), (340, 380)), ((100, 100), (110, 120)), ((300, 60), (60, 300)))


@pytest.fixture(scope="module")
def template(tmp_path_factory, gardiner_terrain, gardiner_hierarchy) -> Path:
    from agents.costmodel import MLPCostModel
    from agents.vehicles import load_catalog

    path = tmp_path_factory.mktemp("bank") / "gardiner.duckdb"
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
    """An area over cells rows r0..r1, cols c0..c1 (centres, inclusive), in the store CRS."""
    from shapely.geometry import box

    xs, ys = grid.cell_to_map(np.array([r0, r1]), np.array([c0, c1]))
    return Area(box(min(xs), min(ys), max(xs), max(ys)))


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.array_equal(a, b))  # inf == inf; no NaN in costs


def _cells_across_levels(p: Planner) -> int:
    """Brute force: the cells with an in-grid neighbour such that no weather level gives
    both cells their current friction (the moves no banked level holds)."""
    from planner.costbank import LEVEL_FRICTION, friction_class

    fclass = friction_class(p.snapshot)
    fits = [p.inputs.friction == LEVEL_FRICTION[i][fclass] for i in range(3)]
    h, w = fclass.shape
    n = 0
    for r in range(h):
        for c in range(w):
            mine = {i for i in range(3) if fits[i][r, c]}
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    if (dr or dc) and 0 <= rr < h and 0 <= cc < w and \
                            not mine & {i for i in range(3) if fits[i][rr, cc]}:
                        n += 1
                        break
                else:
                    continue
                break
    return n


def _moves_across_levels(p: Planner) -> int:
    """Brute force: the in-grid moves whose two cells no weather level gives both their
    current friction."""
    from planner.costbank import LEVEL_FRICTION, friction_class
    from hophy_store.grid import DIRS

    fclass = friction_class(p.snapshot)
    fits = np.stack([p.inputs.friction == LEVEL_FRICTION[i][fclass] for i in range(3)])
    h, w = fclass.shape
    pad = np.zeros((3, h + 2, w + 2), dtype=bool)
    pad[:, 1:-1, 1:-1] = fits
    inside = np.zeros((h + 2, w + 2), dtype=bool)
    inside[1:-1, 1:-1] = True
    n = 0
    for dr, dc in DIRS:
        there = pad[:, 1 + dr: 1 + dr + h, 1 + dc: 1 + dc + w]
        on_grid = inside[1 + dr: 1 + dr + h, 1 + dc: 1 + dc + w]
        n += int((on_grid & ~(fits & there).any(axis=0)).sum())
    return n


def _pair(store: Path, model, agent: str = "jackal") -> tuple[Planner, Planner]:
    banked = Planner(str(store), model, agent, landmarks=None)
    scored = Planner(str(store), model, agent, landmarks=None,
                     config=PlannerConfig(cost_bank=False))
    assert banked.costs.bank is not None and scored.costs.bank is None
    return banked, scored


def _exact(banked: Planner, scored: Planner, label: str) -> None:
    """The banked planner's answers on ``PAIRS`` equal the scoring one's octile oracle."""
    for s, g in PAIRS:
        got = banked.query(s, g)
        want = query_with(scored, "astar", s, g, heuristic="octile")
        assert got.status == want.status, label
        if np.isfinite(want.cost):
            assert got.cost == pytest.approx(want.cost, rel=1e-9), label


def test_a_planner_starts_ready_on_exactly_the_scored_dry_costs(store, model) -> None:
    banked, scored = _pair(store, model)
    assert banked.costs.ready.all() and banked.costs.tiles_computed == 0
    live = memmap_of(banked.costs.search_costs())
    assert live is not None and Path(live.filename) == costs_path(store, "jackal", "dry"), \
        "the live costs are the dry level's file pages, copy-on-write"
    scored.costs.ensure_all()
    assert _same(banked.costs.costs, scored.costs.costs)
    assert _same(banked.costs.search_costs(), scored.costs.search_costs())
    assert np.isfinite(banked.costs.costs).mean() > 0.3
    meta, keys = bank_paths(store, "jackal")
    assert meta.is_file() and all(p.is_file() for p in keys.values())
    for level in ("dry", "light", "medium"):
        assert costs_path(store, "jackal", level).is_file()
    # the bank keeps the moves out of each cell only (96 bytes per cell for three levels)
    assert not list(meta.parent.glob("jackal.costs.*.in_cm.npy"))


@pytest.mark.parametrize("min_pages", [8, 1])
def test_every_context_holds_the_cost_models_costs_and_exact_answers(store, model, monkeypatch,
                                                                     min_pages) -> None:
    """Every context's costs and search layouts equal a planner's that scores every tile,
    cell for cell, and so do the answers; with ``min_pages`` 1 even this small map's runs of
    level tiles are mapped from the bank's files instead of copied."""
    import hophy_store.mapped as mapped

    monkeypatch.setattr(mapped, "MIN_MAP_PAGES", min_pages)
    banked, scored = _pair(store, model)
    grid = banked.grid
    west = _box(grid, 0, 0, grid.height - 1, grid.width // 2)
    script = [("light rain", Rain("light")), ("clear", Clear("rain")),
              ("medium rain", Rain("medium")), ("clear", Clear("rain")),
              ("blockage", Block(_box(grid, 150, 40, 160, 360))),
              ("clear", Clear("block")),
              ("closure", SetAgentFeasibility("jackal", False,
                                              area=_box(grid, 200, 100, 230, 140))),
              ("reopen", SetAgentFeasibility("jackal", True,
                                             area=_box(grid, 200, 100, 230, 140)))]
    # the west half twice: composed the first time, brought back from what was remembered
    # (recomposed over the dry level it holds) the second
    script[4:4] = 2 * [("rain west half", Rain("medium", area=west)), ("clear", Clear("rain"))]
    with open_store(store, write=True) as st:
        up = Updater(st)
        rained = False  # the last change was rain (over the whole map or its west half)
        for label, op in script:
            cs = up.apply(op)
            swaps = banked.costs.layouts_banked
            banked.apply(cs)
            if label in ("light rain", "medium rain") or (label == "clear" and rained):
                # most dropped tiles are one level as is: the planner switched to the level's
                # files instead of copying the level into each of them
                assert banked.costs.layouts_banked == swaps + 1, label
            elif label == "blockage" or (label == "clear" and not rained):
                assert banked.costs.layouts_banked == swaps, label  # a few tiles: copies
            rained = "rain" in label
            # the surface (friction, land cover) is one level's over the whole map, blockage
            # and closures aside
            want_level = {"light rain": "light", "medium rain": "medium",
                          "rain west half": None}.get(label, "dry")
            assert banked.costs.whole_map_level() == want_level, label
            for ty in range(banked.costs.nty):  # the keys taken from the bank are the digests
                for tx in range(banked.costs.ntx):
                    assert banked.costs._keys[ty][tx] == banked.costs._inputs_key(ty, tx), label
            scored.apply(cs)
            # apply brought every dropped tile back from the bank (the edge of an area of rain
            # composed from two levels): whole-grid queries at once
            assert banked.costs.ready.all(), label
            if label == "rain west half":
                assert banked.costs.tiles_composed > 0 and banked.costs.tiles_computed == 0
                # only the cells with a move across the edge of the rain are scored
                # (counted once: the second time they come back from what was remembered)
                assert banked.costs.cells_scored == _cells_across_levels(banked) > 0
                assert banked.costs.moves_scored == _moves_across_levels(banked) > \
                    banked.costs.cells_scored  # the moves across the edge only
            computed = banked.costs.tiles_computed
            swaps = banked.costs.layouts_banked
            banked.costs.ensure_all()
            scored.costs.ensure_all()
            assert _same(banked.costs.costs, scored.costs.costs), label
            # what the bidirectional search reads, and reading it switches nothing
            assert _same(banked.costs.search_costs(), scored.costs.search_costs()), label
            assert banked.costs.layouts_banked == swaps, label
            if label in ("light rain", "medium rain", "clear", "blockage", "closure", "reopen"):
                # whole-map levels and overlays come from the bank: nothing is scored
                assert banked.costs.tiles_computed == computed, label
            _exact(banked, scored, label)


def test_relabelled_tiles_are_scored_and_still_exact(store, model) -> None:
    banked, scored = _pair(store, model)
    grid = banked.grid
    with open_store(store, write=True) as st:
        cs = Updater(st).apply(Relabel("barren", area=_box(grid, 100, 100, 140, 160)))
    before = banked.costs.cells_scored + banked.costs.tiles_computed * 128 * 128
    banked.apply(cs)
    scored.apply(cs)
    banked.costs.ensure_all()
    scored.costs.ensure_all()
    # no level has the new land cover: its cells (at least) are scored
    assert banked.costs.cells_scored + banked.costs.tiles_computed * 128 * 128 >= before + 41 * 61
    assert _same(banked.costs.costs, scored.costs.costs)
    assert _same(banked.costs.search_costs(), scored.costs.search_costs())


def test_a_bank_for_another_build_or_model_is_not_used(store, model, gardiner_terrain,
                                                       gardiner_hierarchy) -> None:
    p = Planner(str(store), model, "jackal", landmarks=None)
    stamp = p._stamp()
    assert CostBank.open(store, "jackal", stamp, p.grid.shape, 128) is not None
    assert CostBank.open(store, "jackal", {**stamp, "built_at": "other"}, p.grid.shape,
                         128) is None
    assert CostBank.open(store, "jackal", {**stamp, "cost_model": "retrained"}, p.grid.shape,
                         128) is None
    assert CostBank.open(store, "warthog-x", stamp, p.grid.shape, 128) is None
    # the store rebuilt in place: the old bank beside it no longer matches
    from agents.vehicles import load_catalog

    create_store(store, gardiner_terrain, gardiner_hierarchy, list(load_catalog().values()),
                 map_name="gardiner", overwrite=True)
    q = Planner(str(store), model, "jackal", landmarks=None)
    assert q.costs.bank is None


def test_blocking_moves_onto_cells_matches_the_cost_model(store, model) -> None:
    from dataclasses import replace

    p = Planner(str(store), model, "warthog", landmarks=None, config=PlannerConfig(cost_bank=False))
    rng = np.random.default_rng(3)
    blocked = rng.random(p.grid.shape) < 0.05
    base = model.directed_costs(replace(p.inputs, blocked=np.zeros_like(blocked)), p.agent,
                                (60, 70, 190, 200))
    want = model.directed_costs(replace(p.inputs, blocked=blocked), p.agent, (60, 70, 190, 200))
    got = base.copy()
    assert block_moves_onto(got, blocked, 60, 70) > 0
    assert _same(got, want)


def test_a_planner_started_after_changes_holds_the_scored_costs(store, model) -> None:
    """Started on a store with a blockage, a closure and rain over an area: the dry tiles come
    from the bank with the blocked and closed cells written in, the rest from other levels or
    scored."""
    with open_store(store, write=True) as st:
        up = Updater(st)
        grid = st.grid
        up.apply(Block(_box(grid, 150, 40, 160, 360)))
        up.apply(SetAgentFeasibility("jackal", False, area=_box(grid, 200, 100, 230, 140)))
        up.apply(Rain("light", area=_box(grid, 0, 0, 120, 397)))
    banked, scored = _pair(store, model)
    assert 0 < banked.costs.tiles_banked < banked.costs.ready.size
    banked.costs.ensure_all()
    scored.costs.ensure_all()
    assert _same(banked.costs.costs, scored.costs.costs)
    assert _same(banked.costs.search_costs(), scored.costs.search_costs())
    got = banked.query(*PAIRS[0])
    want = query_with(scored, "astar", *PAIRS[0], heuristic="octile")
    assert got.status == want.status and got.cost == pytest.approx(want.cost, rel=1e-9)


def test_an_agent_process_beside_the_service_uses_its_bank_and_tables(store, model) -> None:
    """A real service and a real `hophy agent` process on this host, started with no
    --tables: the agent finds the store's cost bank and landmark tables itself and answers
    exactly after rain; with --no-tables it uses neither and still answers the same."""
    import json
    import subprocess
    import sys

    from agents.process import AgentClient
    from hophy_store.bus_config import BusConfig, free_tcp_endpoint
    from hophy_store.service import StoreService
    from planner.prepare import prepare_landmarks

    prepare_landmarks(store, model, ["jackal"], 4)
    want = Planner(str(store), model, "jackal", config=PlannerConfig(cost_bank=False))
    ep = free_tcp_endpoint()
    root = Path(__file__).resolve().parents[1]
    with StoreService(store, BusConfig(mode="router", listen=(ep,)), heartbeat_s=0.5) as svc:
        procs = {flag: subprocess.Popen(
            [sys.executable, "-m", "hophy.cli", "agent", "--connect", ep, "--map", svc.map_name,
             "--agent", "jackal", "--name", name, "--json", *([flag] if flag else [])],
            cwd=root, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            for flag, name in ((None, "near"), ("--no-tables", "bare"))}
        try:
            ready = {flag: json.loads(p.stdout.readline()) for flag, p in procs.items()}
            assert ready[None]["landmarks"] and ready[None]["cost_bank"]
            assert not ready["--no-tables"]["landmarks"] and not ready["--no-tables"]["cost_bank"]
            # the agent beside the store maps its layer cache: its snapshot left the layers out
            assert ready[None]["layers_mapped"] and not ready["--no-tables"]["layers_mapped"]
            assert 4 * ready[None]["snapshot_bytes"] < ready["--no-tables"]["snapshot_bytes"]
            want.apply(svc.apply(Rain("light")))
            with AgentClient(BusConfig(mode="client", connect=(ep,)), svc.map_name,
                             timeout_s=60) as c:
                for name in ("near", "bare"):
                    for s, g in PAIRS:
                        got = c.query(name, s, g, with_path=False, wait_s=60, min_seq=1)["path"]
                        ref = query_with(want, "astar", s, g, heuristic="octile")
                        assert got["status"] == ref.status
                        assert got["cost"] == pytest.approx(ref.cost, rel=1e-9)
        finally:
            for p in procs.values():
                p.terminate()
                p.wait(timeout=20)
                p.stdout.close()


def test_a_bank_of_another_format_or_torn_is_not_used(store, model, caplog) -> None:
    """An older format version, a missing level file or metadata that is not JSON: the
    planner runs without the bank (and stays exact) instead of reading it; an older format
    is named, with the command that writes the bank again."""
    import json
    import logging

    p = Planner(str(store), model, "jackal", landmarks=None)
    stamp, shape = p._stamp(), p.grid.shape
    meta_path, _ = bank_paths(store, "jackal")
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "version": meta["version"] - 1}))
    with caplog.at_level(logging.WARNING, logger="planner.costbank"):
        assert CostBank.open(store, "jackal", stamp, shape, 128) is None
    assert f"format {meta['version'] - 1}, this HOPHY reads {meta['version']}" in caplog.text
    assert "hophy prepare" in caplog.text
    meta_path.write_text("{not json")
    assert CostBank.open(store, "jackal", stamp, shape, 128) is None
    meta_path.write_text(json.dumps(meta))
    assert CostBank.open(store, "jackal", stamp, shape, 128) is not None
    costs_path(store, "jackal", "medium").unlink()
    assert CostBank.open(store, "jackal", stamp, shape, 128) is None
    q = Planner(str(store), model, "jackal", landmarks=None)
    assert q.costs.bank is None
    got = q.query(*PAIRS[0])
    want = query_with(q, "astar", *PAIRS[0], heuristic="octile")
    assert got.cost == pytest.approx(want.cost, rel=1e-9)


def test_a_level_that_fails_to_reach_the_disk_leaves_no_bank(store, model, monkeypatch) -> None:
    """The levels go to disk on threads of their own while the next is scored: when one
    fails (here its fsync), the error reaches the caller, no metadata is written, and a
    planner runs without the bank; written again, the bank holds the same costs."""
    import os

    import planner.costbank as cb

    meta_path, _ = bank_paths(store, "jackal")
    before = np.array(np.load(costs_path(store, "jackal", "light"), mmap_mode="r"))
    p = Planner(str(store), model, "jackal", landmarks=None)
    real_fsync = os.fsync
    calls = []

    def failing_fsync(fd):
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(cb.os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="No space left"):
        p.build_cost_bank()
    assert not meta_path.exists()
    assert Planner(str(store), model, "jackal", landmarks=None).costs.bank is None
    monkeypatch.setattr(cb.os, "fsync", real_fsync)
    p.build_cost_bank()
    assert meta_path.is_file()
    assert _same(np.asarray(np.load(costs_path(store, "jackal", "light"), mmap_mode="r")), before)
    assert Planner(str(store), model, "jackal", landmarks=None).costs.bank is not None


def test_the_node_tiles_index_kept_with_the_bank_is_the_computed_one(store, model,
                                                                     monkeypatch) -> None:
    """The bank keeps the node -> tiles index a planner's first node-wide change needs; it
    equals the one computed from the store's GSNodes, a planner uses it, and a missing or
    mismatched file is not read (the planner computes the index instead)."""
    from planner.costbank import node_tile_index, node_tiles_path

    p = Planner(str(store), model, "jackal", landmarks=None)
    node2d = p.snapshot.hierarchy.node_of_cell
    n = int(node2d.max()) + 1
    want = node_tile_index(node2d, p.costs.tile)
    got = p.costs.bank.node_tiles(n)
    assert got is not None
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    import planner.costcache as costcache

    def not_built(*_args):
        raise AssertionError("the planner built the index the bank keeps")

    with monkeypatch.context() as m:  # the planner reads the bank's index, builds nothing
        m.setattr(costcache, "node_tile_index", not_built)
        assert p.costs.invalidate_nodes(node2d, np.arange(n)) == p.costs.ready.size
    assert np.array_equal(p.costs._node_tiles[1], want[1])
    assert p.costs.bank.node_tiles(n - 1) is None  # a node out of range: another hierarchy
    path = node_tiles_path(store, "jackal")
    pairs = np.load(path)
    np.save(path, pairs[::-1].copy())  # tiles where nodes belong: not sorted by node
    assert p.costs.bank.node_tiles(n) is None
    path.unlink()
    q = Planner(str(store), model, "jackal", landmarks=None)
    assert q.costs.bank is not None and q.costs.bank.node_tiles(n) is None
    q.costs.invalidate_nodes(node2d, np.arange(3))
    assert np.array_equal(q.costs._node_tiles[1], want[1])


def test_a_planner_started_on_rain_over_an_area_takes_each_levels_tiles(store, model
                                                                       ) -> None:
    """Rain over a corner, on 32-cell tiles, before the planner starts: most tiles are the
    dry or the medium level as is and come from the bank, only those at the edge of the
    rain are composed, a few scored whole: the costs equal the scored ones cell for cell."""
    from planner.costbank import build_cost_bank
    from planner.costcache import TiledCosts

    with open_store(store, write=True) as st:
        grid = st.grid
        Updater(st).apply(Rain("medium", area=_box(grid, 0, 0, 90, 110)))
    p = Planner(str(store), model, "jackal", landmarks=None, config=PlannerConfig(cost_bank=False))
    dry = Planner(str(store), model, "jackal", landmarks=None,
                  config=PlannerConfig(cost_bank=False))
    dry_inputs = dry._dry_inputs()
    build_cost_bank(store, p.snapshot, dry_inputs, model, p.agent, 32, p._stamp())
    bank = CostBank.open(store, "jackal", p._stamp(), p.grid.shape, 32)
    assert bank is not None
    banked = TiledCosts(p.inputs, model, p.agent, tile=32, bank=bank)
    scored = TiledCosts(p.inputs, model, p.agent, tile=32)
    assert banked.tiles_composed > 0 and banked.tiles_computed == 0
    got = banked.search_costs()  # a tile mostly at the edge is scored whole
    assert banked.tiles_computed < 0.1 * banked.ready.size
    assert banked.layouts_banked == 0
    assert (banked._source == 0).sum() > 0 and (banked._source == 2).sum() > 0, \
        "some tiles are the dry level as is, some the medium level"
    assert _same(got, scored.search_costs())
    assert _same(banked.costs, scored.costs)


def test_a_composed_tile_is_remembered_by_its_scored_cells(store, model) -> None:
    """Rain over the west half, cleared, then again: the tiles at its edge come back from
    what was remembered of them, their scored cells only (the levels give the rest), and
    hold the cost model's costs cell for cell; the remembered bytes are a small share of
    the tiles' own."""
    from planner.costcache import ScoredCells

    banked, scored = _pair(store, model)
    grid = banked.grid
    west = _box(grid, 0, 0, grid.height - 1, grid.width // 2)
    with open_store(store, write=True) as st:
        up = Updater(st)
        for op in (Rain("medium", area=west), Clear("rain")):
            cs = up.apply(op)
            banked.apply(cs)
            scored.apply(cs)
        composed = banked.costs.tiles_composed
        kept = [v for v in banked.costs._stash.values() if isinstance(v, ScoredCells)]
        assert composed > 0 and len(kept) == composed
        tile_bytes = 8 * banked.costs.tile ** 2 * 4
        assert banked.costs._stash_nbytes < 0.2 * tile_bytes * composed
        cs = up.apply(Rain("medium", area=west))
        reused = banked.costs.tiles_reused
        banked.apply(cs)
        scored.apply(cs)
    assert banked.costs.tiles_reused - reused >= composed  # none composed and scored again
    assert banked.costs.tiles_composed == composed
    scored.costs.ensure_all()
    assert _same(banked.costs.costs, scored.costs.costs)
    _exact(banked, scored, "the same area rain again")


def test_a_whole_map_rain_writes_no_friction_and_later_readers_see_it(store, model) -> None:
    """After a whole-map rain or its clearing a planner with a bank writes no cell's friction
    (the level is decided from the GSNodes' factors); what reads the layer later (a tile
    composed or scored after a local change, the abstract graph's rates, ``Planner.inputs``)
    sees every cell's current factor, and costs and answers equal a scoring planner's."""
    from planner.planner import cell_inputs

    banked, scored = _pair(store, model)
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


def test_a_bank_written_dry_first_then_its_rain_levels_is_the_bank_written_whole(
        store, model) -> None:
    """``hophy build`` writes the dry level before the store is query-ready and the rain
    levels after: the bank then holds the same bytes as one written whole, its metadata
    names the levels it holds at each step, and adding levels to no bank is refused."""
    import json

    from hophy_store.errors import InputError

    whole = {lv: np.load(costs_path(store, "jackal", lv)) for lv in ("dry", "light", "medium")}
    meta_path, keys = bank_paths(store, "jackal")
    whole_keys = {lv: np.load(keys[lv]) for lv in keys}
    prepare_cost_bank(store, model, ["jackal"], levels=("dry",))
    assert json.loads(meta_path.read_text())["levels"] == ["dry"]
    p = Planner(str(store), model, "jackal", landmarks=None)
    assert p.costs.bank is not None and p.costs.bank.levels == ("dry",)
    prepare_cost_bank(store, model, ["jackal"], levels=("medium", "light"))
    assert json.loads(meta_path.read_text())["levels"] == ["dry", "light", "medium"]
    for lv, want in whole.items():
        assert _same(np.load(costs_path(store, "jackal", lv)), want), lv
        assert np.array_equal(np.load(keys[lv]), whole_keys[lv]), lv
    meta_path.unlink()
    with pytest.raises(InputError, match="no cost bank of jackal"):
        prepare_cost_bank(store, model, ["jackal"], levels=("light",))
    with pytest.raises(InputError, match="some of the levels"):
        prepare_cost_bank(store, model, ["jackal"], levels=("drizzle",))


def test_a_planner_on_the_dry_level_alone_takes_the_rain_levels_at_its_next_change(
        store, model) -> None:
    """A planner that opened the bank before its rain levels were written scores a rain's
    tiles (and stays exact); once the levels are written it copies tiles out of them from
    its next change on, and holds the cost model's costs in every context."""
    prepare_cost_bank(store, model, ["jackal"], levels=("dry",))
    banked, scored = _pair(store, model)
    assert banked.costs.bank.levels == ("dry",) and banked.costs.whole_map_level() == "dry"
    for step, op in enumerate((Rain("light"), Clear("rain"), Rain("medium"),
                               Clear("rain"), Rain("light"))):
        if step == 2:  # written while the planners run
            prepare_cost_bank(store, model, ["jackal"], levels=("light", "medium"))
        with open_store(store, write=True) as st:
            cs = Updater(st).apply(op)
        computed, swaps = banked.costs.tiles_computed, banked.costs.layouts_banked
        banked.apply(cs)
        scored.apply(cs)
        banked.costs.ensure_all()
        scored.costs.ensure_all()
        if step == 0:  # no light level yet: every tile scored, nothing switched
            assert banked.costs.tiles_computed > computed
            assert banked.costs.layouts_banked == swaps
        if step >= 2:  # the levels were taken at this change
            assert banked.costs.bank.complete
            assert banked.costs.layouts_banked == swaps + 1, step  # the level's files
            assert banked.costs.tiles_computed == computed, step
        assert _same(banked.costs.search_costs(), scored.costs.search_costs()), step
        _exact(banked, scored, f"step {step}")
