"""hophy_store.arrays against plain-Python references: CSR grouping, concatenated ranges and
sorted distinct ids."""

from __future__ import annotations

import numpy as np
import pytest

from hophy_store.arrays import (csr, csr_gather, csr_ptr, distinct_count, drop_repeats,
                                lengths_ptr, ranges, sorted_distinct)
from hophy_store.runs import expand_runs


# -- CSR ------------------------------------------------------------------------------------------

def _groups(keys, n, minor=None):
    """Reference grouping: per key, the row indices in row order (or by minor, then row)."""
    rows = [[] for _ in range(n)]
    for i, k in enumerate(keys):
        rows[int(k)].append(i)
    if minor is not None:
        rows = [sorted(r, key=lambda i: (minor[i], i)) for r in rows]
    return rows


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_csr_groups_rows_by_key_stably(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 12))
    keys = rng.integers(0, n, size=int(rng.integers(0, 40))).astype(np.int32)
    ptr, order = csr(keys, n)
    assert ptr.dtype == np.int64 and order.dtype == np.int64 and ptr.shape == (n + 1,)
    for k, want in enumerate(_groups(keys.tolist(), n)):
        assert order[ptr[k]:ptr[k + 1]].tolist() == want


def test_csr_orders_by_minor_within_a_key():
    src = np.array([2, 0, 2, 1, 0, 2])
    dst = np.array([5, 9, 1, 4, 3, 1])
    ptr, order = csr(src, 4, minor=dst)
    assert ptr.tolist() == [0, 2, 3, 6, 6]
    for k, want in enumerate(_groups(src.tolist(), 4, dst.tolist())):
        assert order[ptr[k]:ptr[k + 1]].tolist() == want


def test_csr_ptr_counts_keys_below_each_row():
    keys = np.array([0, 0, 2, 2, 2, 4])
    assert csr_ptr(keys, 6).tolist() == [sum(k < i for k in keys) for i in range(7)]
    assert csr_ptr(np.zeros(0, np.int64), 3).tolist() == [0, 0, 0, 0]


def test_lengths_ptr_is_the_running_total():
    lens = [3, 0, 2, 5]
    assert lengths_ptr(np.array(lens)).tolist() == [0, 3, 3, 5, 10]
    assert lengths_ptr(np.zeros(0, np.int64)).tolist() == [0]
    assert lengths_ptr(np.array(lens)).dtype == np.int64


# -- ranges ---------------------------------------------------------------------------------------

def test_ranges_concatenate_half_open_ranges():
    lo = np.array([5, 0, 7, 3])
    hi = np.array([8, 0, 9, 4])
    want = [i for a, b in zip(lo, hi) for i in range(a, b)]
    got = ranges(lo, hi)
    assert got.tolist() == want and got.dtype == np.int64
    assert ranges(np.array([4]), np.array([4])).tolist() == []
    assert ranges(np.zeros(0, np.int64), np.zeros(0, np.int64)).dtype == np.int64


def test_csr_gather_reads_rows_in_the_order_asked():
    ptr = np.array([0, 2, 2, 5])
    values = np.array([10, 11, 20, 21, 22])
    assert csr_gather(ptr, values, np.array([2, 0, 1, 2])).tolist() == [20, 21, 22, 10, 11,
                                                                          20, 21, 22]
    assert csr_gather(ptr, values, np.zeros(0, np.int64)).size == 0


def test_expand_runs_matches_a_loop():
    lo = np.array([10, 2, 30])
    hi = np.array([13, 3, 32])
    ids, run = expand_runs(lo, hi)
    assert ids.tolist() == [10, 11, 12, 2, 30, 31]
    assert run.tolist() == [0, 0, 0, 1, 2, 2]


# -- distinct ids ---------------------------------------------------------------------------------

@pytest.mark.parametrize("span", [5, 10**5, 10**9])  # a mark over the span, then sorts
def test_sorted_distinct_equals_a_set(span):
    rng = np.random.default_rng(span)
    for dtype in (np.int32, np.int64):
        ids = (rng.integers(0, min(span, 2**31 - 1), size=200) - 3).astype(dtype)
        got = sorted_distinct(ids)
        assert got.tolist() == sorted(set(ids.tolist()))
        assert got.dtype == dtype
        assert distinct_count(ids) == len(set(ids.tolist()))
    assert sorted_distinct(np.zeros(0, np.int32)).dtype == np.int32
    assert distinct_count(np.zeros(0, np.int64)) == 0


def test_drop_repeats_keeps_one_of_each_run():
    assert drop_repeats(np.array([1, 1, 2, 5, 5, 5, 9])).tolist() == [1, 2, 5, 9]
    assert drop_repeats(np.zeros(0, np.int64)).size == 0
