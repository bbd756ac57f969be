"""Shared helpers of hophy_store.grid and hophy_store.weather against independent references:
the direction tables and step -> direction lookup, the lon/lat transforms, and the one
rain-friction rule that agents.vehicles calls."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hophy_store.errors import InputError
from hophy_store.grid import (DIR_DC, DIR_DR, DIR_OF_STEP, DIRS, LONLAT, from_lonlat, step_dirs,
                              to_lonlat)


# -- directions -----------------------------------------------------------------------------------

def test_direction_tables_agree_with_dirs():
    assert DIR_DR.tolist() == [d[0] for d in DIRS.tolist()]
    assert DIR_DC.tolist() == [d[1] for d in DIRS.tolist()]
    assert DIR_DR.flags.c_contiguous and DIR_DC.flags.c_contiguous
    # N, NE, E, SE, S, SW, W, NW by compass: north is row - 1, east is col + 1
    names = {(-1, 0): 0, (-1, 1): 1, (0, 1): 2, (1, 1): 3, (1, 0): 4, (1, -1): 5, (0, -1): 6,
             (-1, -1): 7}
    steps = np.array(list(names) + [(0, 0)])
    assert step_dirs(steps).tolist() == list(names.values()) + [-1]
    assert DIR_OF_STEP.tolist() == [names.get((dr, dc), -1) for dr in (-1, 0, 1)
                                    for dc in (-1, 0, 1)]


def test_step_dirs_of_a_path():
    cells = np.array([[5, 5], [4, 5], [4, 6], [5, 7], [5, 6]])
    assert step_dirs(np.diff(cells, axis=0)).tolist() == [0, 2, 3, 6]


# -- lon/lat --------------------------------------------------------------------------------------

def test_lonlat_round_trip_in_utm():
    # UTM zone 12N: the central meridian -111 deg maps to easting 500 000 m exactly
    xy = to_lonlat("EPSG:32612", np.array([[500000.0, 0.0]]))
    assert xy.shape == (1, 2) and xy[0, 0] == pytest.approx(-111.0)
    assert xy[0, 1] == pytest.approx(0.0, abs=1e-9)
    pts = np.array([[-110.7, 45.03], [-110.65, 45.1]])
    back = to_lonlat("EPSG:32612", from_lonlat("EPSG:32612", pts))
    np.testing.assert_allclose(back, pts, atol=1e-9)
    # one degree of latitude near 45 N is about 111.1 km
    a, b = from_lonlat("EPSG:32612", np.array([[-111.0, 45.0], [-111.0, 46.0]]))
    assert math.isclose(b[1] - a[1], 111_100, rel_tol=5e-3)
    assert to_lonlat(LONLAT, np.zeros((0, 2))).shape == (0, 2)
    assert from_lonlat(LONLAT, np.zeros((0, 2))).shape == (0, 2)


# -- rain friction --------------------------------------------------------------------------------

def test_rain_friction_by_level_is_the_store_rule():
    from agents.vehicles import rain_friction_factor
    from hophy_store.weather import RAIN_FRICTION_REDUCTION, WEATHER_CODE, friction_factor
    from hophy_store.terrain import CLASS_CODE

    lc = np.arange(0, 9, dtype=np.uint8).reshape(3, 3)
    for level in ("dry", "light", "medium"):
        got = rain_friction_factor(lc, level)
        assert got.dtype == np.float32 and got.shape == lc.shape
        want = friction_factor(lc, WEATHER_CODE[level]).astype(np.float32)
        np.testing.assert_array_equal(got, want)
    wet = rain_friction_factor(lc, "medium").reshape(-1)
    for name, (_, medium) in RAIN_FRICTION_REDUCTION.items():
        assert wet[CLASS_CODE[name]] == np.float32(1.0 - medium)
    with pytest.raises(InputError, match="weather level"):
        rain_friction_factor(lc, "hail")
    with pytest.raises(InputError, match="land-cover codes"):
        rain_friction_factor(np.array([9]), "light")
