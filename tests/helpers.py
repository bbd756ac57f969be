"""Helpers shared by test modules (``from helpers import ...``): GeoJSON areas and child
processes read line by line."""

from __future__ import annotations

import json
import selectors
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


def area_lonlat(grid: Any, f0: float, f1: float, g0: float, g1: float) -> dict:
    """A GeoJSON polygon (lon/lat) over the fractions [f0, f1] x [g0, g1] of the map bounds."""
    from rasterio.warp import transform

    x0, y0, x1, y1 = grid.bounds()
    xs = [x0 + f0 * (x1 - x0), x0 + f1 * (x1 - x0)]
    ys = [y0 + g0 * (y1 - y0), y0 + g1 * (y1 - y0)]
    lon, lat = transform(grid.crs, "EPSG:4326", [xs[0], xs[1], xs[1], xs[0]],
                         [ys[0], ys[0], ys[1], ys[1]])
    ring = [[float(a), float(b)] for a, b in zip(lon, lat)]
    return {"type": "Polygon", "coordinates": [ring + [ring[0]]]}


def read_line(proc: subprocess.Popen, timeout_s: float) -> str:
    """The next line ``proc`` writes on stdout; AssertionError (with its stderr) if it exits
    first or writes nothing within ``timeout_s``."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if sel.select(timeout=0.2):
                line = proc.stdout.readline()
                if line:
                    return line
            if proc.poll() is not None:
                raise AssertionError(f"child exited {proc.returncode}: {proc.stderr.read()}")
    finally:
        sel.close()
    raise AssertionError(f"no line from the child within {timeout_s} s")


def read_json_line(proc: subprocess.Popen, timeout_s: float) -> dict:
    """:func:`read_line`, decoded as JSON (a ``--json`` command's ready line)."""
    return json.loads(read_line(proc, timeout_s))


def stop_process(proc: subprocess.Popen, *, kill: bool = False) -> int:
    """Terminate (or kill) ``proc`` if it still runs, wait for it (killing it after 20 s),
    close its pipes; its exit code."""
    if proc.poll() is None:
        if kill:
            proc.kill()
        else:
            proc.terminate()
    try:
        rc = proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        rc = proc.wait(timeout=10)
    for f in (proc.stdout, proc.stderr):
        if f is not None:
            f.close()
    return rc


def update_script(grid: Any, n: int) -> list[dict]:
    """``n`` small update requests cycling rain, blockage and clears over 8 areas."""
    areas = [area_lonlat(grid, a, a + 0.08, b, b + 0.08)
             for a, b in ((0.1, 0.1), (0.5, 0.2), (0.3, 0.6), (0.7, 0.7), (0.2, 0.4),
                          (0.6, 0.45), (0.4, 0.85), (0.85, 0.1))]
    cycle: list[dict] = []
    for i, area in enumerate(areas):
        cycle.append({"op": "rain", "level": ("light", "medium")[i % 2], "area": area})
        cycle.append({"op": "block", "area": areas[(i + 3) % len(areas)]})
        cycle.append({"op": "clear", "what": ("rain", "block", "all")[i % 3], "area": area})
    return [cycle[i % len(cycle)] for i in range(n)]


def query_pairs(shape: tuple[int, int]) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Two long queries across the map (cells, row/col)."""
    h, w = shape
    return [((8, 8), (h - 9, w - 9)), ((h // 2, 6), (h // 2 + 20, w - 8))]


def planner_answers(planner: Any, pairs: Any) -> list[tuple[str, float | None]]:
    """(status, cost or None) of each pair on ``planner``."""
    return [(r.status, r.cost if r.feasible else None)
            for r in (planner.query(s, g) for s, g in pairs)]


def fresh_answers(store: Any, agent: str, model: Any, pairs: Any) -> list[tuple[str, float | None]]:
    """:func:`planner_answers` of a planner built fresh from the store file (no landmarks)."""
    from planner import Planner

    return planner_answers(Planner(str(store), model, agent, landmarks=None), pairs)


def same_answers(got: Any, want: Any) -> None:
    """Equal statuses and costs equal to 1e-9 relative."""
    assert [s for s, _ in got] == [s for s, _ in want]
    for (_, a), (_, b) in zip(got, want):
        assert (a is None) == (b is None) and (b is None or abs(a - b) <= 1e-9 * abs(b)), (a, b)


def run_benchmark(script: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``benchmarks/<script>`` with ``args`` in a new process from the repository root,
    its output captured."""
    root = Path(__file__).resolve().parents[1]
    return subprocess.run([sys.executable, str(root / "benchmarks" / script), *args], cwd=root,
                          capture_output=True, text=True, timeout=timeout)
