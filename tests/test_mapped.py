"""A file's pages mapped in place of a private map's (hophy_store.mapped.FilePages)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from hophy_store.mapped import FilePages, memmap_of

ROWS = 1 << 20  # 32 MB of (rows, 8) float32


def _anon_kb() -> int:
    for line in Path("/proc/self/smaps_rollup").read_text().splitlines():
        if line.startswith("Anonymous:"):
            return int(line.split()[1])
    raise AssertionError("no Anonymous line in smaps_rollup")


@pytest.fixture()
def files(tmp_path):
    rng = np.random.default_rng(0)
    live = rng.random((ROWS, 8), dtype=np.float32)
    level = rng.random((ROWS, 8), dtype=np.float32) + 2.0
    np.save(tmp_path / "live.npy", live)
    np.save(tmp_path / "level.npy", level)
    return tmp_path / "live.npy", tmp_path / "level.npy", live, level


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="maps pages with Linux mmap")
def test_fill_maps_whole_pages_and_copies_the_ends(files) -> None:
    live_p, level_p, live, level = files
    dst = np.asarray(np.load(live_p, mmap_mode="c"))
    src = np.load(level_p, mmap_mode="r")
    spans = [(5, 3), (1000, 1130), (70_001, 700_003), (900_000, ROWS)]
    with FilePages(src) as pages:
        mapped = [pages.fill(dst, lo, hi) for lo, hi in spans]
    assert mapped[0] == 0  # an empty range
    assert mapped[1] == 0  # 130 rows never hold a whole page of 128 rows aligned
    assert mapped[2] > 600_000 and mapped[3] > 140_000
    want = live.copy()
    for lo, hi in spans:
        want[lo:hi] = level[lo:hi]
    assert np.array_equal(dst, want)
    # writes stay private: neither file changes
    dst[80_000] = -1.0
    dst[100] = -1.0
    assert np.array_equal(np.load(level_p), level)
    assert np.array_equal(np.load(live_p), live)
    assert dst[80_000, 3] == -1.0 and dst[80_001, 3] == level[80_001, 3]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="maps pages with Linux mmap")
def test_mapped_pages_replace_private_ones(files) -> None:
    live_p, level_p, live, level = files
    dst = np.asarray(np.load(live_p, mmap_mode="c"))
    dst += 1.0  # every page written: private (anonymous) copies
    before = _anon_kb()
    with FilePages(np.load(level_p, mmap_mode="r")) as pages:
        rows = pages.fill(dst, 0, ROWS)
    freed_kb = before - _anon_kb()
    assert rows > ROWS - 256
    assert freed_kb > 0.9 * ROWS * 32 / 1024  # the range's private pages are gone
    assert np.array_equal(dst, level)


def test_plain_arrays_are_copied(files) -> None:
    _, level_p, live, level = files
    dst = live.copy()  # not a file map: nothing can be mapped over it
    src = np.load(level_p, mmap_mode="r")
    with FilePages(src) as pages:
        assert pages.fill(dst, 10, 500_000) == 0
    assert pages.rows_copied == 500_000 - 10
    assert np.array_equal(dst[10:500_000], level[10:500_000])
    assert np.array_equal(dst[:10], live[:10]) and np.array_equal(dst[500_000:], live[500_000:])
    # a source in memory is copied from, too
    with FilePages(level.copy()) as pages:
        assert pages.fill(np.asarray(np.load(files[0], mmap_mode="c")), 0, ROWS) == 0
    assert memmap_of(level) is None and memmap_of(src) is not None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="maps pages with Linux mmap")
def test_small_ranges_and_ranges_past_the_budget_are_copied(files) -> None:
    from hophy_store.mapped import MIN_MAP_PAGES

    live_p, level_p, live, level = files
    dst = np.asarray(np.load(live_p, mmap_mode="c"))
    few = (MIN_MAP_PAGES - 1) * 128  # rows: fewer whole pages than a mapping needs
    spans = [(0, few), (200_000, 300_000), (400_000, 500_000), (600_000, 700_000)]
    with FilePages(np.load(level_p, mmap_mode="r")) as pages:
        pages.fill_ranges(dst, spans, max_maps=2)
    assert pages.maps == 2 and 0 < pages.rows_mapped < 200_000
    assert pages.rows_copied == sum(hi - lo for lo, hi in spans) - pages.rows_mapped
    want = live.copy()
    for lo, hi in spans:
        want[lo:hi] = level[lo:hi]
    assert np.array_equal(dst, want)
