"""Landmarks computed in a forked child (planner.forked): the child reads the costs as they
were at the fork, its tables equal the in-process build entry for entry, and a child that
fails, hangs or loses its process leaves no tables and no process behind."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

import planner.forked as forked
from hophy_store.errors import InputError
from planner.search import Landmarks

pytestmark = pytest.mark.skipif(not forked.FORK_AVAILABLE, reason="needs Linux fork")


def _layouts(seed: int, shape=(60, 90)) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    nc = shape[0] * shape[1]
    out = rng.uniform(1.0, 4.0, (nc, 8)).astype(np.float32)
    out[rng.random((nc, 8)) < 0.05] = np.inf  # some impassable moves
    return out, rng.uniform(1.0, 4.0, (nc, 8)).astype(np.float32)


def _gone(pid: int) -> bool:
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return False


def test_the_child_reads_the_costs_as_at_the_fork(monkeypatch):
    """The parent overwrites the costs right after the fork; the child's tables are those
    of the costs before (equal to Landmarks.from_layouts on a copy of them), and they keep
    the meta the caller gave."""
    monkeypatch.setattr(forked, "yield_to_queries", lambda: time.sleep(0.3))
    shape = (60, 90)
    out, inn = _layouts(1, shape)
    before = (out.copy(), inn.copy())
    child = forked.ForkedLandmarks((out, inn), shape, 3, meta={"context": "x"})
    out *= 5.0  # after the fork: the child does not see this
    inn[:] = np.inf
    got = child.result(timeout_s=60)
    assert got is not None, child.error
    want = Landmarks.from_layouts(before, shape, n=3, placement="border", progress=False)
    for name in ("cells", "fwd_cells", "rev_cells", "quant"):
        assert np.array_equal(getattr(got, name), getattr(want, name)), name
    assert got.meta == {**want.meta, "context": "x"}
    assert _gone(child.pid)
    with pytest.raises(InputError, match="taken already"):  # it keeps no reference to them
        child.result()
    cells = want.cells[::-1].copy()  # given cells: those, in that order
    child = forked.ForkedLandmarks(before, shape, 99, cells=cells)
    got = child.result(timeout_s=60)
    want = Landmarks.from_layouts(before, shape, cells=cells, progress=False)
    assert got.n_landmarks == 3 and np.array_equal(got.cells, cells)
    for name in ("fwd_cells", "rev_cells", "quant"):
        assert np.array_equal(getattr(got, name), getattr(want, name)), name


def test_a_child_that_fails_reports_why_and_leaves_nothing(monkeypatch):
    def boom() -> None:
        raise RuntimeError("no cores today")

    monkeypatch.setattr(forked, "yield_to_queries", boom)
    shape = (60, 90)
    child = forked.ForkedLandmarks(_layouts(2, shape), shape, 2)
    assert child.result(timeout_s=60) is None
    assert "RuntimeError: no cores today" in child.error
    assert _gone(child.pid)


def test_a_child_past_its_time_or_cancelled_is_killed(monkeypatch):
    monkeypatch.setattr(forked, "yield_to_queries", lambda: time.sleep(30))
    shape = (60, 90)
    child = forked.ForkedLandmarks(_layouts(3, shape), shape, 2)
    t0 = time.monotonic()
    assert child.result(timeout_s=0.2) is None
    assert time.monotonic() - t0 < 5 and "no tables after" in child.error
    assert _gone(child.pid)
    cancel = threading.Event()
    child = forked.ForkedLandmarks(_layouts(3, shape), shape, 2)
    threading.Timer(0.2, cancel.set).start()
    assert child.result(cancel=cancel) is None and child.error == "cancelled"
    assert _gone(child.pid)


def _running(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie (a grandchild is not ours to collect)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_the_child_dies_with_its_process(tmp_path):
    """A real process starts a child that would compute for 30 s, then exits at once: the
    child is killed with it, not left computing for nobody."""
    import subprocess
    import sys

    script = (
        "import os, time\n"
        "import numpy as np\n"
        "import planner.forked as forked\n"
        "forked.yield_to_queries = lambda: time.sleep(30)\n"
        "lay = np.ones((60 * 90, 8), dtype=np.float32)\n"
        "child = forked.ForkedLandmarks((lay, lay.copy()), (60, 90), 2)\n"
        "print(child.pid, flush=True)\n"
        "time.sleep(0.5)\n"
        "os._exit(0)\n")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "-c", script], cwd=root, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    pid = int(out.stdout.split()[0])
    deadline = time.monotonic() + 10
    while _running(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    if _running(pid):
        os.kill(pid, signal.SIGKILL)
        pytest.fail("the child outlived its process")


def test_bad_input_is_refused():
    with pytest.raises(InputError, match="at least one landmark"):
        forked.ForkedLandmarks(_layouts(5), (60, 90), 0)


def test_tables_that_extend_a_head_equal_tables_built_at_once():
    """Tables built in two parts, the second starting from the first's columns (in this
    process and in a child), equal the tables built at once at the same cells in the same
    order, bit for bit, with the larger of the two parts' margins."""
    shape = (60, 90)
    lay = _layouts(7, shape)
    whole = Landmarks.from_layouts(lay, shape, n=6, placement="mixed", progress=False)
    first = Landmarks.from_layouts(lay, shape, cells=whole.cells[:2], progress=False)
    here = Landmarks.from_layouts(lay, shape, cells=whole.cells[2:], head=first, progress=False)
    got = forked.ForkedLandmarks(lay, shape, 0, cells=whole.cells[2:], head=first
                                 ).result(timeout_s=60)
    assert got is not None
    for tabs in (here, got):
        assert tabs.n_landmarks == 6
        for name in ("cells", "fwd_cells", "rev_cells", "quant"):
            assert np.array_equal(getattr(tabs, name), getattr(whole, name)), name
        for key in ("finite_max", "quantum_max"):
            assert float(tabs.meta[key]) == float(whole.meta[key]), key
    # placed, not given: n landmarks in all, the head's among them (border placement puts
    # the same first ones whatever n is)
    border = Landmarks.from_layouts(lay, shape, n=5, placement="border", progress=False)
    corners = Landmarks.from_layouts(lay, shape, n=2, placement="border", progress=False)
    assert np.array_equal(corners.cells, border.cells[:2])
    for tabs in (Landmarks.from_layouts(lay, shape, n=5, placement="border", head=corners,
                                        progress=False),
                 forked.ForkedLandmarks(lay, shape, 5, placement="border", head=corners
                                        ).result(timeout_s=60)):
        for name in ("cells", "fwd_cells", "rev_cells", "quant"):
            assert np.array_equal(getattr(tabs, name), getattr(border, name)), name
    with pytest.raises(InputError, match="add none"):
        forked.ForkedLandmarks(lay, shape, 2, head=first)
    with pytest.raises(InputError, match="add none"):
        Landmarks.from_layouts(lay, shape, n=2, placement="border", head=corners,
                               progress=False)
    other = Landmarks.from_layouts(_layouts(7, (30, 90)), (30, 90), n=1, progress=False)
    with pytest.raises(InputError, match="on this grid"):
        Landmarks.from_layouts(lay, shape, cells=whole.cells[2:], head=other, progress=False)
    with pytest.raises(InputError, match="on this grid"):
        forked.ForkedLandmarks(lay, shape, 0, cells=whole.cells[2:], head=other)


def _vm_flags(addr: int) -> set[str]:
    """The ``VmFlags`` of the mapping holding ``addr`` (``/proc/self/smaps``)."""
    inside = False
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split()[0]
            if "-" in head and not head.endswith(":"):
                lo, hi = (int(x, 16) for x in head.split("-"))
                inside = lo <= addr < hi
            elif inside and head == "VmFlags:":
                return set(line.split()[1:])
    return set()


@pytest.mark.skipif(not os.path.exists("/proc/self/smaps"), reason="needs Linux's smaps")
def test_unforked_arrays_are_not_inherited_and_ask_for_huge_pages():
    a = forked.unforked_empty(1 << 22, np.float64)
    flags = _vm_flags(a.ctypes.data)
    assert "dc" in flags  # MADV_DONTFORK: a forked child does not inherit it
    if os.path.exists("/sys/kernel/mm/transparent_hugepage/enabled"):
        assert "hg" in flags  # MADV_HUGEPAGE (refused by a kernel without huge pages)
    b = forked.unforked_empty(1 << 22, np.float64, huge=False)
    assert "hg" not in _vm_flags(b.ctypes.data) and "dc" in _vm_flags(b.ctypes.data)
    small = forked.unforked_empty(8, np.int8)  # under a page: a plain array
    assert small.shape == (8,) and small.dtype == np.int8
