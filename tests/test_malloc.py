"""``tune_malloc`` (what ``hophy serve`` and ``hophy agent`` set up): freed arrays of a few MB
go back to the system instead of staying inside the C heap.

Each case runs in a fresh process: it frees a 20 MB block (which raises glibc's dynamic mmap
threshold to 20 MB), then allocates forty 4 MB arrays, each followed by a small one kept
alive, and frees the large ones.  Untuned, the 4 MB arrays came from the heap and the small
ones pin it, so their pages stay resident; tuned, each was mapped on its own and is gone."""

from __future__ import annotations

import subprocess
import sys

import pytest

from hophy_store.malloc import _libc

SCRIPT = r"""
import sys
import numpy as np
from hophy_store.malloc import tune_malloc
if sys.argv[1] == "tuned":
    assert tune_malloc()
def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20
big = np.ones(20 << 17)   # 20 MB, mapped, freed: the threshold follows it up
del big
before = rss_mb()
keep, held = [], []
for _ in range(40):
    a = np.empty(4 << 20, dtype=np.uint8)
    a[:] = 1
    held.append(a)
    keep.append(np.ones(1000))
del held
print(rss_mb() - before)
"""


def _left_mb(mode: str) -> float:
    out = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True,
                         timeout=120, check=True)
    return float(out.stdout.strip())


@pytest.mark.skipif(_libc() is None, reason="glibc only")
def test_freed_arrays_leave_the_process_once_tuned() -> None:
    untuned, tuned = _left_mb("default"), _left_mb("tuned")
    assert untuned > 100, f"untuned the freed 160 MB stay resident (left {untuned:.0f} MB)"
    assert tuned < 20, f"tuned they go back to the system (left {tuned:.0f} MB)"

