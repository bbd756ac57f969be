"""`hophy bench contexts` end to end on gardiner: every moment measured and checked exact, and
the settled figures after the background table rebuild (--refresh) or context landmarks
(--context-landmarks, with the agent process too: its memory once it searches with them)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.parametrize("background", [["--refresh"], ["--context-landmarks", "2", "--timeline", "0.05"],
                                        ["--context-landmarks", "2", "--no-context-tables"]],
                         ids=["refresh", "default", "no-context-tables"])
def test_bench_contexts_measures_every_moment_and_the_settled_contexts(tmp_path,
                                                                       background) -> None:
    out = tmp_path / "contexts.json"
    proc = subprocess.run(
        [sys.executable, "-m", "hophy.cli", "bench", "contexts", "--map", "gardiner",
         "--pairs", "3", *(["--no-agent"] if background[0] == "--refresh" else []), *background,
         "--cache", str(tmp_path / "stores"),
         "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["cold"]["status"] == "EXACT" and res["cli_query"]["status"] == "EXACT"
    ctx = {c["context"]: c for c in res["contexts"]}
    assert all(c["exact"] for c in res["contexts"])
    assert {"dry, from start", "light rain", "blockage wall", "warm dry"} <= set(ctx)
    # rain and a blockage raise costs: tables were rebuilt on them (or landmarks computed on
    # them) and then searched with
    # the as-built tables each context starts with: a whole-map rain's own rain tables
    level = {"light rain": "light", "medium rain": "medium", "blockage wall": "dry"}
    settled = {"--refresh": r"context\d+", "--no-context-tables": r"{level}\+2"}.get(
        background[0] if background[0] == "--refresh" else background[-1], r"context\d+\+2")
    if "--timeline" in background:  # the pairs asked while the work ran, and its stages
        for name in ("light rain", "medium rain", "blockage wall"):
            phases = ctx[name]["timeline"]
            assert phases and ctx[name]["timeline_exact"], name
            assert [ph["from_s"] for ph in phases] == sorted(ph["from_s"] for ph in phases)
            assert all(re.fullmatch(rf"{level[name]}|{level[name]}\+2|context\d+\+2",
                                    ph["tables"]) for ph in phases), phases
            stages = ctx[name]["stages"]  # 2 context landmarks, then tables in two halves
            assert [(kind, n) for kind, n, _ in stages[:1]] == [("landmarks", 2)]
            assert [kind for kind, _, _ in stages[1:]] == ["tables", "tables"]
            (_, n1, t1), (_, n2, t2) = stages[1:]
            assert n1 < n2 and stages[0][2] <= t1 <= t2 <= ctx[name]["settle_s"], name
        assert "while background work ran" in proc.stdout
    for name in ("light rain", "medium rain", "blockage wall"):
        assert ctx[name]["settle_s"] > 0, name
        assert re.fullmatch(settled.format(level=level[name]),
                            ctx[name]["settled_landmarks"]), name
        assert ctx[name]["settled_ms"]["n"] == 3, name
        assert ctx[name]["settled_exact"], name
    # a clear may lower costs: nothing is rebuilt, the as-built tables bound it exactly
    assert "settle_s" not in ctx["clear (light)"]
    assert "settled (background bounds)" in proc.stdout
    if background[0] != "--refresh":  # the agent reported the bounds in use, then answered
        agent = res["agent_process"]
        assert agent["after_queries"]["queries"] == 100
        if "--no-context-tables" in background:
            assert agent["settled"]["context_landmarks"] == 2
        else:  # the context tables replaced the landmarks
            assert agent["settled"]["landmark_level"] == "context"
            # its status said what came into use: 2 context landmarks, then the tables
            assert [kind for kind, _, _ in agent["settled"]["stages"]][:2] == [
                "landmarks", "tables"]
        assert agent["settled"]["ms"]["n"] == 20 and agent["settled"]["rss_mb"] > 0  # its pairs
