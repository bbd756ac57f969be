"""The README's Python section runs as written, and its answers are the oracle's."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


def _python_section() -> str:
    text = README.read_text()
    section = text[text.index("### Python"):]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "README.md: no ```python block under '### Python'"
    return match.group(1)


def test_the_readme_python_block_runs_and_matches_the_oracle(tmp_path: Path) -> None:
    code = _python_section()
    check = (
        "\nfrom planner.methods import query_with\n"
        "oracle = query_with(planner, 'astar', start, goal, heuristic='octile')\n"
        "wet = planner.query(start, goal)\n"
        "assert wet.status == hophy.Status.EXACT and oracle.status == 'EXACT'\n"
        "assert abs(wet.cost - oracle.cost) <= 1e-6 * oracle.cost, (wet.cost, oracle.cost)\n"
        "assert wet.cost > path.cost, 'light rain raises the cost of this route'\n"
        "assert change.seq == 1 and feature['geometry']['type'] == 'LineString'\n"
        "print('CHECKED')\n"
    )
    run = subprocess.run([sys.executable, "-c", code + check], cwd=tmp_path,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    out = run.stdout.splitlines()
    assert out[0].startswith("EXACT "), out
    assert out[-1] == "CHECKED"
    assert (tmp_path / "g.duckdb").is_file()


def test_update_needs_an_operator(tmp_path: Path) -> None:
    import hophy

    with pytest.raises(hophy.InputError, match="at least one operator"):
        hophy.update(tmp_path / "none.duckdb")


def test_unknown_names_are_attribute_errors() -> None:
    import hophy

    with pytest.raises(AttributeError, match="no attribute 'Planer'"):
        hophy.Planer  # noqa: B018
