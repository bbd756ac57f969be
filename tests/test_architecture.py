"""The import graph, read from the source: no cycles, and imports point one way.

hophy (the entry point and the CLI) -> agents -> planner -> hophy_store.  No library module
imports the CLI, and the search kernels import none of duckdb, zenoh or torch.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hophy_store", "planner", "agents", "hophy")
#: Each package may import only the packages after it here.
LAYERS = ("hophy", "agents", "planner", "hophy_store")
KERNELS = ("planner.kernels",)
KERNEL_FORBIDDEN = ("duckdb", "zenoh", "torch")


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            out[_module_name(path)] = path
    return out


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """Modules of the project and third-party top-level names that ``name`` imports anywhere
    in its source (function-level imports included)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                head = base[: len(base) - (node.level - 1)]
                mod = ".".join(head + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # "from pkg import sub" imports the submodule when there is one
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod
                       for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known and "." in t:
                t = t.rsplit(".", 1)[0]
            out.add(t)
    out.discard(name)
    return out


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {name: _imports(name, path, known) for name, path in mods.items()}


def _layer(mod: str) -> str | None:
    top = mod.split(".")[0]
    return top if top in LAYERS else None


def test_no_import_cycles(graph):
    project = {m: {t for t in ts if t in graph} for m, ts in graph.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(project[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            # a package and its own submodules importing each other through __init__ re-exports
            # is how re-exports work, not a cycle between concepts
            if len(comp) > 1 and not _package_reexport(comp):
                cycles.append(sorted(comp))

    for v in sorted(project):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def _package_reexport(comp: list[str]) -> bool:
    """True for a package __init__ with only its own submodules (re-exports)."""
    pkgs = [m for m in comp if all(o == m or o.startswith(m + ".") for o in comp)]
    return bool(pkgs)


def test_imports_point_one_way(graph):
    bad = []
    for mod, targets in graph.items():
        me = _layer(mod)
        allowed = set(LAYERS[LAYERS.index(me):])
        for t in targets:
            layer = _layer(t)
            if layer is not None and layer not in allowed:
                bad.append(f"{mod} -> {t}")
    assert not bad, "imports against the direction hophy -> agents -> planner -> hophy_store: " \
        + ", ".join(sorted(bad))


def test_no_library_module_imports_the_cli(graph):
    bad = [f"{m} -> {t}" for m, ts in graph.items() for t in ts
           if (t == "hophy.cli" or t.startswith("hophy.cli.")) and not m.startswith("hophy.cli")]
    assert not bad, bad


def test_search_kernels_import_no_database_bus_or_torch(graph):
    bad = [f"{m} -> {t}" for m, ts in graph.items() if m.startswith(KERNELS) for t in ts
           if t.split(".")[0] in KERNEL_FORBIDDEN]
    assert not bad, bad
    assert any(m.startswith(KERNELS) for m in graph), "no kernel modules found: the test is stale"


def test_the_graph_sees_real_imports(graph):
    """The parser must see both kinds of edge, or the checks above prove nothing."""
    assert "hophy_store.store" in graph["planner.planner"] or any(
        t.startswith("hophy_store") for t in graph["planner.planner"])
    assert "planner.kernels.search" in graph["planner.search"]
