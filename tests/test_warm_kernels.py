"""`hophy build`'s kernel warm-up (:func:`planner.prepare.warm_kernels`, and
:func:`planner.prepare.warm_compose` once the cost bank's rain levels are written) compiles
what the first changes after an install run: a process that starts on an empty numba cache warmed by
it applies a whole-map rain, a blockage and rain over half the map, and answers a query,
without compiling a kernel (numba's cache debug output names every one it saves)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CHANGES = r"""
import sys
sys.path.insert(0, sys.argv[2])
from agents.costmodel import MLPCostModel
from harness import area_lonlat
from hophy_store.service import parse_update_request
from hophy_store.store import open_store
from hophy_store.updates import Updater
from planner import Planner

store = sys.argv[1]
p = Planner(store, MLPCostModel(), "jackal")
with open_store(store, write=True) as st:
    up = Updater(st)
    for req in ({"op": "rain", "level": "light"},
                {"op": "block", "area": area_lonlat(p.grid, (0.45, 0.45, 0.5, 0.5))},
                {"op": "rain", "level": "medium", "area": area_lonlat(p.grid, (0.0, 0.0, 0.5, 1.0))}):
        p.apply(up.apply(parse_update_request(req)), restore_tiles=False)
        p.restore_tiles()
print(p.query((30, 20), (340, 380)).status)
"""


@pytest.mark.slow
def test_the_first_changes_after_an_install_compile_nothing(store_path, tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    # what `hophy build` runs after the store, in its order (the bank's rain levels after
    # the warm-up of the query-ready store, then the kernels that compose from them)
    warm = subprocess.run(
        [sys.executable, "-c", "import sys\nfrom agents.costmodel import MLPCostModel\n"
         "from planner.prepare import prepare_store\n"
         "prepare_store(sys.argv[1], MLPCostModel(), ['jackal'], landmarks=4, rain_tables=0)",
         str(store_path)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert warm.returncode == 0, warm.stderr[-2000:]
    run = subprocess.run([sys.executable, "-c", CHANGES, str(store_path),
                          str(ROOT / "benchmarks")],
                         cwd=ROOT, env={**env, "NUMBA_DEBUG_CACHE": "1"}, capture_output=True,
                         text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "EXACT" in run.stdout
    compiled = [line for line in (run.stdout + run.stderr).splitlines()
                if "data saved" in line]
    assert not compiled, "compiled after the warm-up:\n" + "\n".join(compiled)
