"""Shared fixtures: real shipped maps, built once per test session into real DuckDB files."""

from __future__ import annotations

from pathlib import Path

import pytest

from hophy_store.agentspec import AgentSpec

#: Agents used by store-level tests (plain specs: the store needs no vehicle code).
TEST_AGENTS = (
    AgentSpec("jackal", max_grade_pct=35.0, target_speed_mps=1.0),
    AgentSpec("husky", vehicle_class="tracked", max_grade_pct=45.0, target_speed_mps=1.5,
              allowed_classes=("forest", "shrub", "herbaceous", "wetland", "cropland", "barren",
                               "developed", "water_snow")),
)


@pytest.fixture(scope="session")
def gardiner_terrain():
    from hophy_store.maps import load_map

    return load_map("gardiner")


@pytest.fixture(scope="session")
def gardiner_hierarchy(gardiner_terrain):
    from hophy_store.construct import build_hierarchy
    from hophy_store.hierarchy import BuildParams

    return build_hierarchy(gardiner_terrain, BuildParams.from_preset("wharton"))


@pytest.fixture(scope="session")
def gardiner_store_path(tmp_path_factory, gardiner_terrain, gardiner_hierarchy) -> Path:
    """A gardiner store built once; tests must open it read-only (copy it to write)."""
    from hophy_store.store import create_store

    path = tmp_path_factory.mktemp("stores") / "gardiner.duckdb"
    create_store(path, gardiner_terrain, gardiner_hierarchy, TEST_AGENTS, map_name="gardiner")
    return path


@pytest.fixture(scope="session")
def test_agents():
    return TEST_AGENTS


@pytest.fixture(scope="module")
def catalog_store(tmp_path_factory, gardiner_terrain, gardiner_hierarchy) -> Path:
    """gardiner with the shipped agent catalog (the cost model knows those agents), built
    once per test module; open it read-only, or write to a copy (``store_path``)."""
    from agents.vehicles import load_catalog
    from hophy_store.store import create_store

    path = tmp_path_factory.mktemp("catalog") / "gardiner.duckdb"
    create_store(path, gardiner_terrain, gardiner_hierarchy, list(load_catalog().values()),
                 map_name="gardiner")
    return path


@pytest.fixture()
def store_path(catalog_store, tmp_path) -> Path:
    """A fresh writable copy of ``catalog_store`` for one test."""
    import shutil

    dst = tmp_path / "gardiner.duckdb"
    shutil.copy(catalog_store, dst)
    return dst


@pytest.fixture(scope="module")
def model():
    """The shipped MLP cost model, loaded once per test module."""
    from agents.costmodel import MLPCostModel

    return MLPCostModel()
