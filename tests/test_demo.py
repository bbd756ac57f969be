"""The main job, end to end, as a user runs it (real store, real service and agent processes)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from PIL import Image


def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "hophy.cli", "demo", "--out", str(out),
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


def test_ctrl_c_stops_the_service_and_agents(tmp_path):
    import os
    import signal
    import time

    out = tmp_path / "demo"
    # Ctrl-C as at a terminal: a test run started in the background inherits SIGINT ignored,
    # and a Python started that way keeps ignoring it
    proc = subprocess.Popen([sys.executable, "-m", "hophy.cli", "demo", "--out", str(out),
                             "--pairs", "4"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    children: list[int] = []
    try:
        deadline = time.monotonic() + 300
        for line in proc.stdout:
            if "store service on" in line:
                break
            assert time.monotonic() < deadline, "the demo never started its service"
        # wait until the service and both agents are up, then interrupt the demo alone
        while time.monotonic() < deadline and len(children) < 3:
            time.sleep(0.2)
            ps = subprocess.run(["ps", "-o", "pid=", "--ppid", str(proc.pid)],
                                capture_output=True, text=True)
            children = [int(p) for p in ps.stdout.split()]
        assert len(children) >= 3, children
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    assert proc.returncode != 0
    time.sleep(0.5)
    alive = []
    for pid in children:
        try:
            os.kill(pid, 0)
            alive.append(pid)
        except ProcessLookupError:
            pass
    info = subprocess.run(["ps", "-o", "pid=,stat=,args=", "-p", ",".join(map(str, alive))],
                          capture_output=True, text=True).stdout if alive else ""
    assert alive == [], f"child processes left running after Ctrl-C: {info}"
