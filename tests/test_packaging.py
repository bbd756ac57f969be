"""Packaging: the data folder found through importlib.resources, the shipped agent catalog in
hophy_store, the package list of pyproject.toml against the folders on disk, and the files of
a wheel built from this checkout (tests/test_wheel.py installs and runs one)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

import hophy_store
from hophy_store import data as hdata
from hophy_store.agentspec import shipped_agents
from hophy_store.errors import InputError
from hophy_store.maps import data_dir as maps_data_dir
from hophy_store.maps import list_maps

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
#: Files under a package folder that are never shipped.
_JUNK = ("__pycache__", "*.pyc", "*.pyo", "*.egg-info", ".DS_Store")


# --------------------------------------------------------------------------- helpers


def copy_source(dest: Path) -> Path:
    """Copy what a wheel is built from (pyproject, readme, package folders) to ``dest``, so that
    builds never write ``build/`` or ``*.egg-info`` into the shared checkout and stale files
    there never leak into the wheel."""
    dest.mkdir(parents=True)
    for name in ("pyproject.toml", PYPROJECT["project"]["readme"]):
        shutil.copy2(ROOT / name, dest / name)
    folders = {p.split(".")[0] for p in SETUPTOOLS["packages"]} | set(SETUPTOOLS["package-dir"].values())
    for folder in sorted(folders):
        shutil.copytree(ROOT / folder, dest / folder, ignore=shutil.ignore_patterns(*_JUNK))
    return dest


def build_wheel(out: Path, *, isolated: bool, timeout: float = 600) -> tuple[Path, str]:
    """Build the wheel of a copy of this checkout into ``out``; returns (wheel, build log).

    ``isolated`` False builds with this environment's setuptools (the test extra pins it), so
    no download is needed; True is what ``pip wheel .`` does for a user."""
    src = copy_source(out.parent / f"src-{out.name}")
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-v", "-w", str(out), str(src)]
    if not isolated:
        cmd.insert(4, "--no-build-isolation")
    proc = subprocess.run(cmd, cwd=out.parent, capture_output=True, text=True, timeout=timeout)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    (wheel,) = out.glob("hophy-*.whl")
    return wheel, log


def _setuptools_builds_here() -> bool:
    """True when this environment's setuptools satisfies [build-system] requires."""
    from importlib.metadata import PackageNotFoundError, version

    want = re.fullmatch(r"setuptools>=(\d+)", PYPROJECT["build-system"]["requires"][0])
    assert want, PYPROJECT["build-system"]["requires"]
    try:
        have = version("setuptools")
    except PackageNotFoundError:
        return False
    return int(have.split(".")[0]) >= int(want.group(1))


def _shipped_files(folder: Path) -> list[str]:
    """Files under ``folder`` (relative, sorted) less caches and the package's __init__.py."""
    out = []
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder)
        if p.is_file() and "__pycache__" not in rel.parts and p.suffix != ".pyc" \
                and rel != Path("__init__.py"):
            out.append(rel.as_posix())
    return out


@pytest.fixture
def no_env(monkeypatch):
    monkeypatch.delenv(hdata.ENV_VAR, raising=False)


# --------------------------------------------------------------------------- the data lookup


def test_one_lookup_finds_the_package_data(no_env) -> None:
    from agents import costmodel

    root = resources.files("hophy_store.data")
    assert isinstance(root, Path)
    assert hdata.data_dir() == hdata.shipped_dir() == root
    assert maps_data_dir() == root
    assert costmodel.data_dir is hdata.data_dir  # one lookup, not a copy
    assert costmodel.weights_dir() == root / "cost_model"
    # tests run against this checkout (editable install): the package data is its data/
    assert root.resolve() == (ROOT / "data").resolve()
    assert hdata.in_source_checkout()


def test_every_map_of_maps_toml_is_found(no_env) -> None:
    root = resources.files("hophy_store.data")
    table = tomllib.loads(root.joinpath("maps.toml").read_text(encoding="utf-8"))["maps"]
    specs = {s.name: s for s in list_maps()}
    assert list(specs) == list(table) and len(table) >= 4
    for name, entry in table.items():
        spec = specs[name]
        for key, path in (("dem", spec.dem_path), ("landcover", spec.landcover_path)):
            if key in entry:
                res = root.joinpath(entry[key])
                assert res.is_file(), (name, key)
                assert path == Path(res).resolve()
                assert path.is_relative_to(root.resolve())


def test_every_weights_file_is_found(no_env) -> None:
    from agents.costmodel import MLPCostModel, find_weights, load_weights

    folder = resources.files("hophy_store.data").joinpath("cost_model")
    files = sorted(p.name for p in folder.iterdir())
    report = json.loads(folder.joinpath("report.json").read_text(encoding="utf-8"))
    npz = {f.removesuffix(".npz") for f in files if f.endswith(".npz")}
    assert npz == set(report["models"]) == set(shipped_agents())
    for agent in shipped_agents().values():
        path = find_weights(agent)
        assert path == folder / f"{agent.name}.npz"
        assert all(np.isfinite(a).all() for a in load_weights(path).values())
    assert MLPCostModel().weights_path == folder


def test_hophy_data_overrides_both_readers(tmp_path, monkeypatch) -> None:
    from agents.costmodel import data_dir, weights_dir

    monkeypatch.setenv(hdata.ENV_VAR, str(tmp_path))
    assert hdata.data_dir() == data_dir() == tmp_path
    assert weights_dir() == tmp_path / "cost_model"
    with pytest.raises(InputError, match="holds no maps.toml"):
        maps_data_dir()
    assert hdata.weights_out_dir() == tmp_path / "cost_model"


def test_training_never_writes_into_an_installed_package(tmp_path, monkeypatch, no_env) -> None:
    assert hdata.weights_out_dir(tmp_path / "w") == tmp_path / "w"
    assert hdata.weights_out_dir() == hdata.shipped_dir() / "cost_model"  # a source checkout
    installed = tmp_path / "lib" / "python3.11" / "site-packages" / "hophy_store" / "data"
    installed.mkdir(parents=True)
    monkeypatch.setattr(hdata, "shipped_dir", lambda: installed)
    assert not hdata.in_source_checkout()
    with pytest.raises(InputError, match=r"--out DIR") as exc:
        hdata.weights_out_dir()
    assert str(installed / "cost_model") in str(exc.value)
    assert hdata.weights_out_dir(tmp_path / "w") == tmp_path / "w"
    monkeypatch.setenv(hdata.ENV_VAR, str(tmp_path))
    assert hdata.weights_out_dir() == tmp_path / "cost_model"


# --------------------------------------------------------------------------- the agent catalog


def test_the_catalog_ships_with_hophy_store() -> None:
    from agents.vehicles import load_catalog

    shipped = shipped_agents()
    assert list(shipped) == ["jackal", "warthog"]
    catalog = load_catalog()
    assert list(catalog) == list(shipped) and catalog == shipped
    assert resources.files("hophy_store.catalog").joinpath("agents.toml").is_file()


def test_build_puts_the_shipped_agents_in_the_store(tmp_path) -> None:
    from hophy_store.grid import Grid
    from hophy_store.terrain import CLASS_CODE, Terrain

    h, w = 24, 30
    rng = np.random.default_rng(3)
    lc = np.full((h, w), CLASS_CODE["herbaceous"], np.uint8)
    lc[:, 15:] = CLASS_CODE["forest"]
    grade = np.where(np.arange(w) < 20, 5.0, 25.0)[None, :].repeat(h, 0).astype(np.float32)
    terrain = Terrain(Grid(h, w, (10.0, 0.0, 5000.0, 0.0, -10.0, 9000.0), "EPSG:32612", 10.0),
                      rng.uniform(1000, 1010, (h, w)).astype(np.float32), lc, grade,
                      np.zeros((h, w), np.float32), np.ones((h, w), bool))
    hophy_store.build(tmp_path / "a.duckdb", terrain=terrain)
    hophy_store.build(tmp_path / "none.duckdb", terrain=terrain, agents=())
    with hophy_store.open(tmp_path / "a.duckdb") as store:
        assert {a.name: a for a in store.agents()} == shipped_agents()
    with hophy_store.open(tmp_path / "none.duckdb") as store:
        assert store.agents() == []


def test_hophy_store_imports_no_other_hophy_package() -> None:
    code = ("import sys, hophy_store, hophy_store.data, hophy_store.maps\n"
            "hophy_store.shipped_agents(); hophy_store.maps.list_maps()\n"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'agents', 'planner', 'hophy'}))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


# --------------------------------------------------------------------------- the package list


def _package_folder(pkg: str) -> Path:
    """The folder a package is built from, honouring [tool.setuptools.package-dir]."""
    mapped = SETUPTOOLS.get("package-dir", {})
    parts = pkg.split(".")
    for i in range(len(parts), 0, -1):
        head = ".".join(parts[:i])
        if head in mapped:
            return ROOT / mapped[head] / Path(*parts[i:])
    return ROOT / Path(*parts)


def test_every_package_folder_is_in_the_package_list() -> None:
    listed = set(SETUPTOOLS["packages"])
    on_disk: set[str] = set()
    roots = {p: _package_folder(p) for p in listed if "." not in p}
    roots.update({p: ROOT / d for p, d in SETUPTOOLS.get("package-dir", {}).items()})
    for pkg, folder in roots.items():
        for py in folder.rglob("*.py"):
            rel = py.parent.relative_to(folder)
            if "__pycache__" in rel.parts or any(part.startswith(".") for part in rel.parts):
                continue
            name = ".".join((pkg, *rel.parts))
            assert (py.parent / "__init__.py").is_file(), \
                f"{py.parent} holds Python modules but no __init__.py: make it a package"
            on_disk.add(name)
    missing = sorted(on_disk - listed)
    assert not missing, f"add {missing} to [tool.setuptools] packages in pyproject.toml"
    gone = sorted(p for p in listed if not (_package_folder(p) / "__init__.py").is_file())
    assert not gone, f"{gone} are listed in pyproject.toml but have no folder with __init__.py"
    for pkg in SETUPTOOLS["package-data"]:
        assert pkg in listed, f"package-data for {pkg}, which is not in the package list"


# --------------------------------------------------------------------------- the built wheel


@pytest.fixture(scope="module")
def built_wheel(tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("wheel") / "dist"
    return build_wheel(out, isolated=not _setuptools_builds_here())


def test_wheel_holds_every_package_and_the_shipped_data(built_wheel) -> None:
    wheel, _ = built_wheel
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    for pkg in SETUPTOOLS["packages"]:
        assert f"{pkg.replace('.', '/')}/__init__.py" in names, pkg
    want = {f"hophy_store/data/{f}" for f in _shipped_files(ROOT / "data")}
    assert {"hophy_store/data/maps.toml", "hophy_store/data/SOURCES.md",
            "hophy_store/data/cost_model/jackal.npz", "hophy_store/data/cost_model/report.json",
            "hophy_store/data/raw/gardiner/Gardiner_DEM.tif"} <= want
    assert sum(f.endswith(".tif") for f in want) >= 6
    assert not want - names, sorted(want - names)
    for folder, pkg in (("schema", "hophy_store/schema"), ("hophy_store/legends", "hophy_store/legends"),
                        ("hophy_store/catalog", "hophy_store/catalog")):
        files = {f"{pkg}/{f}" for f in _shipped_files(ROOT / folder)}
        assert files and not files - names, (folder, sorted(files - names))
    tops = {n.split("/")[0] for n in names}
    assert tops == {"hophy_store", "planner", "agents", "hophy", "hophy-0.1.0.dist-info"}
    assert not any("__pycache__" in n or n.endswith(".pyc") for n in names)


def test_wheel_metadata_and_a_clean_build(built_wheel) -> None:
    wheel, log = built_wheel
    with zipfile.ZipFile(wheel) as z:
        meta = z.read("hophy-0.1.0.dist-info/METADATA").decode()
        entry = z.read("hophy-0.1.0.dist-info/entry_points.txt").decode()
    assert "License-Expression: Apache-2.0" in meta.splitlines()
    assert not any(line.startswith("License:") for line in meta.splitlines())
    assert re.search(r"^hophy = hophy\.cli:main$", entry, flags=re.M)
    for dep in PYPROJECT["project"]["dependencies"]:
        assert f"Requires-Dist: {dep}" in meta
    runtime = [line for line in meta.splitlines()
               if line.startswith("Requires-Dist:") and "extra ==" not in line]
    assert runtime and not [line for line in runtime if "torch" in line]  # queries need no torch
    # setuptools' own warnings (deprecated license table, data folders taken for packages, ...)
    warnings = [line.strip() for line in log.splitlines()
                if re.search(r"(Setuptools\w*Warning|_Warning|Deprecat)", line)]
    assert not warnings, warnings
