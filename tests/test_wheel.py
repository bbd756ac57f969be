"""The wheel works anywhere: build it as a user would, install it with its dependencies in a
fresh virtual environment, and run the command line from a folder outside the checkout with
no HOPHY_DATA, so that the maps and weights can only come from the installed package."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from test_packaging import ROOT, build_wheel

START, GOAL = "20,30", "380,340"  # column,row on gardiner


def _run(cmd: list, cwd: Path, env: dict[str, str], timeout: float = 900) -> str:
    proc = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, f"{cmd}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


@pytest.mark.slow
def test_wheel_in_a_fresh_venv_builds_and_answers_exactly(tmp_path) -> None:
    t0 = time.perf_counter()
    wheel, _ = build_wheel(tmp_path / "dist", isolated=True)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    bindir = venv / "bin"
    env = {k: v for k, v in os.environ.items()
           if k not in ("HOPHY_DATA", "PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PATH"] = f"{bindir}{os.pathsep}{env.get('PATH', '')}"
    work = tmp_path / "elsewhere"  # the working directory: outside the source checkout
    work.mkdir()
    # The wheel with its runtime dependencies (no torch), at the versions tested here.
    _run([bindir / "python", "-m", "pip", "install", "-q", "-c", ROOT / "constraints.txt", wheel],
         work, env, timeout=1800)
    t_install = time.perf_counter() - t0

    # The installed package, not this checkout, and its data inside site-packages.
    where = json.loads(_run([bindir / "python", "-c", (
        "import json, hophy, hophy_store.data as d\n"
        "from hophy_store.errors import InputError\n"
        "try:\n    d.weights_out_dir(); refused = ''\n"
        "except InputError as e:\n    refused = str(e)\n"
        "print(json.dumps({'hophy': hophy.__file__, 'data': str(d.data_dir()),\n"
        "                  'checkout': d.in_source_checkout(), 'refused': refused}))\n")],
        work, env))
    site = (venv / "lib").resolve()
    assert Path(where["hophy"]).resolve().is_relative_to(site)
    assert Path(where["data"]).resolve().is_relative_to(site)
    assert not where["checkout"] and "--out" in where["refused"]

    maps = json.loads(_run([bindir / "hophy", "maps", "--json"], work, env))
    assert [m["name"] for m in maps["maps"]] == ["gardiner", "zion", "zion-fine", "zion-xl",
                                                   "rainier"]

    store = work / "g.duckdb"
    built = json.loads(_run([bindir / "hophy", "build", "--map", "gardiner", "--store", store,
                             "--landmarks", "4", "--json"], work, env))
    assert built["map"] == "gardiner" and built["gsnodes"] > 1000
    assert set(built["landmarks"]) == {"jackal", "warthog"}

    def query(*extra: str) -> dict:
        return json.loads(_run([bindir / "hophy", "query", store, "--start", START, "--goal",
                                GOAL, "--json", *extra], work, env))

    hophy = query()
    assert hophy["status"] == "EXACT" and hophy["feasible"] and hophy["agent"] == "jackal"
    assert hophy["path_cells"][0] == [30, 20] and hophy["path_cells"][-1] == [340, 380]
    assert 500 < hophy["cost"] < 1000 and hophy["length_m"] > 4000
    # Exact: the full-grid A* oracle finds the same optimum on the same installed data ...
    oracle = query("--method", "astar")
    assert oracle["status"] == "EXACT"
    assert hophy["cost"] == pytest.approx(oracle["cost"], rel=1e-9)
    # ... and this checkout's code and weights give the same answer on the same store.
    checkout_env = {**env, "PATH": os.environ.get("PATH", "")}
    here = json.loads(_run([sys.executable, "-m", "hophy.cli", "query", store, "--start", START,
                            "--goal", GOAL, "--json"], work, checkout_env))
    assert here["cost"] == pytest.approx(hophy["cost"], rel=1e-9)
    print(f"wheel {wheel.stat().st_size / 1e6:.1f} MB; build + venv + install {t_install:.0f} s; "
          f"total {time.perf_counter() - t0:.0f} s")
