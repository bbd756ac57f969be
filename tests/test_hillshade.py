"""The one hillshade (agents.render.hillshade) on a real DEM crop, and the mission picture
drawing with it."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

import agents.render as R


def test_hillshade_of_a_real_dem_crop(gardiner_terrain):
    t = gardiner_terrain
    z = np.where(t.valid, t.elevation_m, np.nan)[:120, :160].astype(np.float64)
    cell = t.grid.cell_size_m
    hs = R.hillshade(z, cell)
    ok = np.isfinite(z)
    assert hs.shape == z.shape and hs.dtype == np.float32
    assert np.isnan(hs[~ok]).all() and np.isfinite(hs[ok]).all()
    assert hs[ok].min() >= 0.0 and hs[ok].max() <= 1.0
    # independent check of the sign: slopes whose downhill side faces the sun (north-west,
    # row - 1 and col - 1) are lit brighter than slopes facing south-east
    dr, dc = np.gradient(np.nan_to_num(z, nan=float(np.nanmean(z))), cell)
    up_to_se = dr + dc  # the rise towards +row +col (south-east)
    steep = np.abs(up_to_se) > np.nanpercentile(np.abs(up_to_se[ok]), 75)
    facing = ok & steep & (up_to_se > 0)
    away = ok & steep & (up_to_se < 0)
    assert facing.sum() > 50 and away.sum() > 50
    assert hs[facing].mean() > math.sin(math.radians(R.SUN_ALTITUDE_DEG)) > hs[away].mean()


def test_mission_picture_uses_the_render_hillshade(tmp_path, monkeypatch):
    from agents.mission.export import render_plan

    calls = []
    real = R.hillshade

    def spy(elev, cell_m, **kw):
        calls.append((elev.shape, cell_m))
        return real(elev, cell_m, **kw)

    monkeypatch.setattr(R, "hillshade", spy)
    r, c = np.mgrid[0:40, 0:50].astype(np.float64)
    inputs = SimpleNamespace(elevation_m=(r * 3.0 + np.sin(c / 5.0) * 10.0).astype(np.float32),
                             grid=SimpleNamespace(cell_size_m=10.0))
    agent = SimpleNamespace(name="a0", agent_type="jackal", depot_rc=(5, 5))
    plan = SimpleNamespace(agents=[agent], paths=[np.array([[5, 5], [6, 6], [7, 7]])],
                           routes=[np.array([0])], tasks_rc=np.array([[7, 7]]),
                           agent_time_s=np.array([12.0]), makespan_s=12.0)
    out = tmp_path / "plan.png"
    render_plan(plan, inputs, out)
    assert calls == [((40, 50), 10.0)]
    assert out.stat().st_size > 1000
