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
