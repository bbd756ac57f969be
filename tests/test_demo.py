"""The main job, end to end, as a user runs it (real store, real service and agent processes)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from PIL import Image


def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "agents.cli", "demo", "--out", str(out),
                           "--pairs", "6", "--json"], capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary == json.loads((out / "summary.json").read_text())
    assert summary["queries"]["dry"]["with_path"] == 6
    assert summary["queries"]["dry"]["max_dcost_pct"] == 0.0
    assert summary["queries"]["rain_and_block"]["max_dcost_pct"] == 0.0
    assert summary["replan"] == {"avoids_block": True, "agent_equals_fresh_planner": True}
    for step in ("light rain", "blockage"):
        assert summary["service"][step]["change_set"]["nodes"] > 0
    rain = summary["service"]["light rain"]["cost"]
    dry = summary["service"]["dry"]["cost"]
    assert all(rain[a] >= dry[a] for a in dry), "rain never lowers a cost"
    assert summary["mission"]["makespan_s"] > 0
    for png in summary["pictures"]:
        img = np.asarray(Image.open(png).convert("RGB"))
        assert img.shape[0] > 400 and img.std() > 10
    routes = json.loads((out / "routes.geojson").read_text())
    assert routes["features"] and routes["features"][0]["geometry"]["type"] == "LineString"
    # every child process was stopped: nothing holds the store for writing any more
    from hophy_store.store import open_store

    with open_store(out / "gardiner.duckdb", write=True) as st:
        assert st.seq() == 2
