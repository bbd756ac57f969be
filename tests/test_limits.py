"""The grid-size limit derived from measured bytes per cell (hophy_store.limits), checked where
ingest plans the target grid: refusals name the memory and a cell size that fits."""

from __future__ import annotations

import re

import pytest

from hophy_store import limits
from hophy_store.errors import InputError
from hophy_store.ingest import _plan_grid, _read_raster, load_terrain
from hophy_store.maps import map_spec

GB = 1 << 30


def plan_map(name: str, cell_size_m: float | None = None):
    """The target grid of a shipped map as ingest plans it (rasters read, nothing warped)."""
    spec = map_spec(name)
    dem = _read_raster(spec.dem_path, "DEM")
    lc = _read_raster(spec.landcover_path, "land-cover raster")
    return _plan_grid(dem, lc, crs=spec.crs, grid_from=spec.grid_from, bbox_lonlat=None,
                      cell_size_m=spec.cell_size_m if cell_size_m is None else cell_size_m)


@pytest.fixture
def budget_gb(monkeypatch):
    """Set this machine's memory for the limit (the variable a user sets)."""
    def set_gb(gb: float) -> int:
        monkeypatch.setenv(limits.ENV_MEMORY_GB, str(gb))
        return limits.max_grid_cells()
    monkeypatch.delenv(limits.ENV_MEMORY_GB, raising=False)
    return set_gb


def test_limit_is_where_build_or_serving_stops_fitting(budget_gb):
    budget_gb(24)
    n = limits.max_grid_cells()
    budget = limits.memory_budget_bytes()
    assert budget == int(24 * GB * limits.USABLE_FRACTION)
    at, over = limits.grid_memory(n), limits.grid_memory(n + 1)
    assert at["build"] <= budget and at["serve"] <= budget
    assert max(over["build"], over["serve"]) > budget
    # the serving figure is a service and two agents of one type (sharing the mapped pages)
    assert at["serve"] == pytest.approx(at["service"] + limits.SERVED_AGENTS * at["planner_anon"]
                                        + at["planner_mapped"])
    # twice the memory holds more than twice the cells (the fixed part is paid once)
    assert limits.max_grid_cells(2 * budget) > 2 * n


def test_zion_xl_plans_under_the_limit_of_the_reference_machine(budget_gb):
    assert limits.memory_budget_bytes() == int(limits.MACHINE_BYTES * limits.USABLE_FRACTION)
    plan = plan_map("zion-xl")
    assert (plan.height, plan.width) == (6592, 5206)
    assert plan.height * plan.width <= limits.max_grid_cells()
    limits.check_grid(plan.height, plan.width, plan.cell_size_m)  # accepted: no error


def test_a_grid_just_over_the_limit_is_refused_with_memory_and_a_cell_size(budget_gb):
    limit = budget_gb(24)
    with pytest.raises(InputError) as exc:
        limits.check_grid(1, limit + 1, 10.0)
    msg = str(exc.value)
    assert f"{limit + 1:,} cells" in msg and f"limit of {limit:,} cells" in msg
    assert re.search(r"about \d+\.\d GiB to build and \d+\.\d GiB to serve", msg)
    assert "a store service and 2 agents" in msg and limits.ENV_MEMORY_GB in msg
    cs = float(re.search(r"cell size of at least ([\d.]+) m", msg).group(1))
    assert cs > 10.0
    limits.check_grid(1, limit, 10.0)  # just under (at) the limit: accepted


def test_refused_map_names_a_cell_size_that_then_plans_under_the_limit(budget_gb):
    """On a machine with half the memory zion-xl is refused; the cell size the message names
    plans (from the same real rasters) a grid the limit accepts, and a slightly smaller one
    does not."""
    limit = budget_gb(12)
    plan = plan_map("zion-xl")
    assert plan.height * plan.width > limit
    spec = map_spec("zion-xl")
    with pytest.raises(InputError, match=r"over the limit .* GiB to build") as exc:
        load_terrain(spec.dem_path, spec.landcover_path, legend=spec.legend, crs=spec.crs,
                     grid_from=spec.grid_from, cell_size_m=spec.cell_size_m)
    cs = float(re.search(r"cell size of at least ([\d.]+) m", str(exc.value)).group(1))
    fits = plan_map("zion-xl", cs)
    assert fits.height * fits.width <= limit
    limits.check_grid(fits.height, fits.width, fits.cell_size_m)
    tight = plan_map("zion-xl", round(cs - 0.3, 1))
    assert tight.height * tight.width > limit


def test_fitting_cell_size_is_the_smallest_on_a_tenth_of_a_metre():
    for h, w, cs, limit in ((6592, 5206, 6.5, 20_000_000), (100, 30_000, 1.0, 1_000_000),
                            (5000, 5000, 2.0, 5_000_000)):
        got = limits.fitting_cell_size(h, w, cs, limit)
        cells = lambda c: (-(-w * cs // c) + 1) * (-(-h * cs // c) + 1)  # noqa: E731
        assert cells(got) <= limit
        assert cells(round(got - 0.1, 1)) > limit


def test_a_bad_memory_setting_says_what_to_set(budget_gb, monkeypatch):
    monkeypatch.setenv(limits.ENV_MEMORY_GB, "lots")
    with pytest.raises(InputError, match=r"HOPHY_MEMORY_GIB='lots' must be the machine's memory"):
        limits.max_grid_cells()



def test_the_bus_carries_the_snapshot_of_the_largest_accepted_grid(catalog_store):
    """The default frame ceiling (set at import, from the default budget) carries a snapshot
    of the largest grid that budget accepts; gardiner's real snapshot payload is within a
    tenth of the size model the ceiling comes from."""
    import os

    from hophy_store import bus
    from hophy_store.snapshot import from_store
    from hophy_store.store import open_store

    saved = os.environ.pop(limits.ENV_MEMORY_GB, None)
    try:
        largest = limits.max_grid_cells()
    finally:
        if saved is not None:
            os.environ[limits.ENV_MEMORY_GB] = saved
    assert bus.DEFAULT_MAX_PAYLOAD_BYTES >= max(512 << 20, limits.SNAPSHOT_PAYLOAD.bytes(largest))
    with open_store(catalog_store) as st:
        cells = st.grid.n_cells
        payload = from_store(st).to_bytes()
    assert abs(len(payload) / limits.SNAPSHOT_PAYLOAD.bytes(cells) - 1) < 0.1


def test_the_cli_refuses_in_one_line_and_writes_nothing(tmp_path):
    import os
    import subprocess
    import sys

    store = tmp_path / "xl.duckdb"
    env = {**os.environ, limits.ENV_MEMORY_GB: "12"}
    r = subprocess.run([sys.executable, "-m", "hophy.cli", "build", "--map", "zion-xl",
                        "--store", str(store), "--quiet"], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 2
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.stderr
    assert "GiB to build" in errors[0] and "cell size of at least" in errors[0]
    assert "HOPHY_MEMORY_GIB=12 GiB" in errors[0]
    assert not store.exists()
