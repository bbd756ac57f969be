"""The teacher, the learned traversal cost and its compiled inference, on real terrain."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hophy_store.errors import InputError, NotFoundError
from hophy_store.grid import DIR_LEN, DIRS
from hophy_store.maps import load_map
from hophy_store.terrain import CLASS_CODE
from planner.costs import CellInputs, CostModel
from planner.kernels import cost as K

from agents import teacher
from agents.costmodel import MLPCostModel, data_dir, find_weights, load_weights, weights_dir
from agents.export import export_costs, read_costs
from agents.vehicles import get_agent, rain_friction_factor

JACKAL = get_agent("jackal")
WARTHOG = get_agent("warthog")


@pytest.fixture(scope="module")
def terrain():
    return load_map("gardiner")


def _inputs(t, weather: str = "dry", blocked=None) -> CellInputs:
    return CellInputs(
        grid=t.grid,
        elevation_m=t.elevation_m,
        landcover=t.landcover,
        roughness=np.nan_to_num(t.roughness),
        valid=t.valid,
        friction=rain_friction_factor(t.landcover, weather),
        blocked=np.zeros(t.grid.shape, bool) if blocked is None else blocked,
    )


@pytest.fixture(scope="module")
def model() -> MLPCostModel:
    return MLPCostModel()


@pytest.fixture(scope="module")
def dry(terrain, model):
    inp = _inputs(terrain)
    return inp, {a.name: model.directed_costs(inp, a) for a in (JACKAL, WARTHOG)}


def _typed_and_copied(inp: CellInputs) -> tuple[CellInputs, CellInputs]:
    """``inp`` with every layer in the kernels' dtypes (read in place), and the same with
    one layer in another dtype (read through a window copy)."""
    from dataclasses import replace

    typed = replace(inp, elevation_m=inp.elevation_m.astype(np.float32),
                    roughness=inp.roughness.astype(np.float32),
                    friction=inp.friction.astype(np.float32))
    return typed, replace(typed, elevation_m=typed.elevation_m.astype(np.float64))


def _grade_along(inp: CellInputs, k: int) -> np.ndarray:
    """Signed grade (%) of the move in direction k from every cell (NaN off-map)."""
    dr, dc = DIRS[k]
    z = np.pad(inp.elevation_m.astype(np.float64), 1, constant_values=np.nan)
    h, w = inp.grid.shape
    dst = z[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
    return 100.0 * (dst - z[1:-1, 1:-1]) / (inp.grid.cell_size_m * DIR_LEN[k])


# -- teacher ---------------------------------------------------------------------------------


def test_teacher_physics() -> None:
    g = np.array([-30.0, 30.0])
    out = teacher.evaluate(JACKAL, g, 0.2, 0.55, 1.0, 10.0)
    assert out.feasible.all()
    assert out.cost[1] > 2 * out.cost[0]  # climbing lifts the vehicle
    mu = np.linspace(0.3, 0.9, 8)
    flat = teacher.evaluate(JACKAL, 5.0, 0.2, mu, 1.0, 10.0)
    assert np.all(np.diff(flat.cost) < 0) and np.all(np.diff(flat.risk) < 0)
    assert np.all(np.diff(flat.time_s) <= 0)
    rough = teacher.evaluate(JACKAL, 0.0, np.array([0.0, 0.5, 2.0]), 0.6, 1.0, 10.0)
    assert np.all(np.diff(rough.speed_mps) < 0) and np.all(np.diff(rough.risk) > 0)
    # traction limit: wet wetland cannot be climbed at 20 %
    wet = teacher.evaluate(JACKAL, 20.0, 0.1, 0.35 * 0.7, 1.0, 10.0)
    assert not wet.feasible.any()
    assert teacher.traction_ratio(20.0, 0.1, 0.35 * 0.7, JACKAL) > 1.0
    assert teacher.traction_ratio(20.0, 0.1, 0.35 * 0.7, WARTHOG) < teacher.traction_ratio(20.0, 0.1, 0.35 * 0.7, JACKAL)
    with pytest.raises(InputError, match="target_speed_mps must be positive"):
        teacher.evaluate(JACKAL, 0.0, 0.1, 0.5, -1.0, 10.0)


def test_training_set_is_seeded_and_feasible() -> None:
    x1, y1 = teacher.training_set(JACKAL, n=500, seed=3)
    x2, y2 = teacher.training_set(JACKAL, n=500, seed=3)
    assert np.array_equal(x1, x2) and np.array_equal(y1, y2)
    assert not np.array_equal(x1, teacher.training_set(JACKAL, n=500, seed=4)[0])
    assert teacher.training_set(JACKAL)[0].shape == (teacher.N_SAMPLES, 5) == (18_090, 5)
    assert np.all(y1 > 0) and np.all(y1[:, 2] <= 1.0)


# -- compiled kernels --------------------------------------------------------------------------


def test_rational_tanh_and_exp_are_accurate() -> None:
    x = np.linspace(-12, 12, 200_001)
    err = np.abs(K.tanh_rational_array(x.astype(np.float32)).astype(np.float64) - np.tanh(x))
    assert err.max() < 1e-6  # 5e-7 approximation + float32 rounding

    @__import__("numba").njit
    def exps(v):
        out = np.empty_like(v)
        for i in range(v.size):
            out[i] = K.exp_poly(v[i])
        return out

    v = np.linspace(-40, 40, 100_001)
    np.testing.assert_allclose(exps(v), np.exp(v), rtol=1e-12)


def test_compiled_equals_torch(terrain, model, dry) -> None:
    from agents.train import torch_directed_costs

    for weather in ("dry", "medium"):
        inp = _inputs(terrain, weather)
        for agent in (JACKAL, WARTHOG):
            got = dry[1][agent.name] if weather == "dry" else model.directed_costs(inp, agent)
            ref = torch_directed_costs(inp, agent, load_weights(find_weights(agent)))
            assert np.array_equal(np.isfinite(got), np.isfinite(ref))
            f = np.isfinite(ref)
            assert f.mean() > 0.5
            rel = np.abs(got[f].astype(np.float64) - ref[f]) / ref[f]
            assert rel.max() <= 1e-5, (weather, agent.name, rel.max())


def test_model_implements_protocol_and_bound(dry, model) -> None:
    assert isinstance(model, CostModel)
    inp, costs = dry
    for agent in (JACKAL, WARTHOG):
        per_move, per_m = model.lower_bound(agent)
        c = costs[agent.name]
        for k in range(8):
            f = np.isfinite(c[k])
            bound = per_move + per_m * DIR_LEN[k] * inp.grid.cell_size_m
            assert c[k][f].min() >= bound
        # the bound is the minimum achievable part (time at target speed + step), not loose
        assert c[0][np.isfinite(c[0])].min() < 1.6 * (per_move + per_m * inp.grid.cell_size_m)


def test_window_and_cells_match_the_full_grid(dry, model) -> None:
    inp, costs = dry
    full = costs["jackal"]
    h, w = inp.grid.shape
    for win in [(0, 0, h, w), (10, 20, 50, 97), (h - 7, w - 5, h, w), (0, 0, 1, 1)]:
        r0, c0, r1, c1 = win
        assert np.array_equal(model.directed_costs(inp, JACKAL, win), full[:, r0:r1, c0:c1])
    rng = np.random.default_rng(0)
    cells = rng.choice(h * w, 3000, replace=False)
    cells = np.concatenate([cells, [0, w - 1, h * w - 1, (h - 1) * w]])
    assert np.array_equal(model.cell_costs(inp, JACKAL, cells), full.reshape(8, -1)[:, cells])
    assert model.cell_costs(inp, JACKAL, np.array([], dtype=np.int64)).shape == (8, 0)
    with pytest.raises(InputError, match="window"):
        model.directed_costs(inp, JACKAL, (5, 5, 5, 9))
    with pytest.raises(InputError, match="cell indices"):
        model.cell_costs(inp, JACKAL, np.array([h * w]))


def test_move_terms_match_costs(dry, model) -> None:
    inp, costs = dry
    h, w = inp.grid.shape
    rng = np.random.default_rng(1)
    rows, cols, dirs = rng.integers(0, h, 5000), rng.integers(0, w, 5000), rng.integers(0, 8, 5000)
    rows[:3], cols[:3], dirs[:3] = (0, h - 1, -3), (0, 0, 4), (0, 4, 2)  # off-map moves
    t = model.move_terms(inp, WARTHOG, rows, cols, dirs)
    inside = (rows >= 0) & (rows < h)
    expect = np.full(rows.size, np.inf)
    expect[inside] = costs["warthog"][dirs[inside], rows[inside], cols[inside]]
    f = np.isfinite(expect)
    assert np.array_equal(np.isfinite(t.cost), f) and not f[:3].any()
    np.testing.assert_allclose(t.cost[f], expect[f], rtol=1e-6)
    np.testing.assert_allclose(t.length_m, DIR_LEN[dirs] * inp.grid.cell_size_m)
    recomposed = 8 * t.energy / (WARTHOG.mass_kg * teacher.G_MPS2 * teacher.L0_M) + 4 * t.risk + 0.02 * t.time_s + 1
    np.testing.assert_allclose(recomposed[f], t.cost[f], rtol=1e-9)
    assert np.all(t.time_s[f] >= t.length_m[f] / WARTHOG.target_speed_mps)


def test_move_terms_same_with_and_without_copies(dry, model) -> None:
    """Typed whole-grid layers are read in place; other layouts go through a window copy."""
    from dataclasses import replace

    inp, _ = dry
    h, w = inp.grid.shape
    rng = np.random.default_rng(2)
    rows, cols, dirs = rng.integers(0, h, 3000), rng.integers(0, w, 3000), rng.integers(0, 8, 3000)
    typed, other = _typed_and_copied(inp)
    a = model.move_terms(typed, JACKAL, rows, cols, dirs)
    b = model.move_terms(other, JACKAL, rows, cols, dirs)
    for name in ("cost", "energy", "time_s", "risk"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    bad = typed.elevation_m.copy()
    r, c = int(rows[0]), int(cols[0])
    bad[r, c] = np.nan
    valid = typed.valid.copy()
    valid[r, c] = True
    with pytest.raises(InputError, match="elevation_m must be finite"):
        model.move_terms(replace(typed, elevation_m=bad, valid=valid), JACKAL, rows[:1], cols[:1], dirs[:1])


def test_cell_costs_same_with_and_without_copies(dry, model) -> None:
    """Scattered cells over typed whole-grid layers are scored in place, checked on the cells
    they read only; other layouts go through a window copy: the same costs.  A bad layer
    value on a cell read raises, one elsewhere does not matter."""
    from dataclasses import replace

    inp, costs = dry
    h, w = inp.grid.shape
    typed, other = _typed_and_copied(inp)
    rng = np.random.default_rng(4)
    cells = np.concatenate([rng.choice(h * w, 2000, replace=False), [0, h * w - 1]])
    a = model.cell_costs(typed, JACKAL, cells)
    assert np.array_equal(a, model.cell_costs(other, JACKAL, cells))
    assert np.array_equal(a, costs["jackal"].reshape(8, -1)[:, cells])
    cell = int(cells[0])
    r, c = divmod(cell, w)
    valid = typed.valid.copy()
    valid[r, c] = True
    for name, value, match in (("elevation_m", np.nan, "elevation_m must be finite"),
                               ("roughness", -1.0, "roughness must be finite and >= 0"),
                               ("friction", np.inf, "friction must be finite and >= 0")):
        bad = getattr(typed, name).copy()
        bad[r, c] = value
        broken = replace(typed, **{name: bad}, valid=valid)
        with pytest.raises(InputError, match=match):
            model.cell_costs(broken, JACKAL, np.array([cell]))
        far = (r + h // 2) % h * w + (c + w // 2) % w  # a cell that reads no neighbour of it
        assert model.cell_costs(broken, JACKAL, np.array([far])).shape == (8, 1)
    lc = typed.landcover.copy()
    lc[r, c] = 0
    with pytest.raises(InputError, match="land-cover codes outside 1..8"):
        model.cell_costs(replace(typed, landcover=lc, valid=valid), JACKAL, np.array([cell]))


# -- the objective's properties on real terrain -----------------------------------------------


def test_uphill_costs_more_than_downhill_on_steep_slopes(dry) -> None:
    inp, costs = dry
    for agent in (JACKAL, WARTHOG):
        c = costs[agent.name]
        for k in (0, 1, 2, 3):  # pair each move with its reverse: u -> v in k, v -> u in k + 4
            dr, dc = DIRS[k]
            g = _grade_along(inp, k)
            h, w = inp.grid.shape
            rs = slice(max(0, -dr), h - max(0, dr))
            cs = slice(max(0, -dc), w - max(0, dc))
            fwd = c[k][rs, cs]
            back = c[k + 4][rs.start + dr : rs.stop + dr, cs.start + dc : cs.stop + dc]
            gg = g[rs, cs]
            both = np.isfinite(fwd) & np.isfinite(back) & (np.abs(gg) >= 15.0)
            assert both.sum() > 1000
            up_fwd = gg[both] > 0
            uphill = np.where(up_fwd, fwd[both], back[both])
            downhill = np.where(up_fwd, back[both], fwd[both])
            assert np.all(uphill > downhill), agent.name
            assert np.any(fwd[both] != back[both])  # w(u, v) != w(v, u)


def test_infeasible_above_grade_limit_and_on_water(dry) -> None:
    inp, costs = dry
    water = inp.landcover == CLASS_CODE["water_snow"]
    assert water.sum() > 100
    for agent in (JACKAL, WARTHOG):
        c = costs[agent.name]
        for k, (dr, dc) in enumerate(DIRS):
            g = _grade_along(inp, k)
            with np.errstate(invalid="ignore"):
                steep = np.abs(g) > agent.max_grade_pct
            assert steep.sum() > 100
            assert np.all(np.isinf(c[k][steep]))
            wpad = np.pad(water, 1)
            into_water = wpad[1 + dr : 1 + dr + water.shape[0], 1 + dc : 1 + dc + water.shape[1]]
            assert np.all(np.isinf(c[k][into_water]))
        # off-map moves are +inf: the top row cannot go north
        assert np.all(np.isinf(c[0][0])) and np.all(np.isinf(c[2][:, -1]))
        assert np.all(np.isinf(c[:, ~inp.valid]))


def test_blocked_cells_cannot_be_entered(terrain, model, dry) -> None:
    blocked = np.zeros(terrain.grid.shape, bool)
    blocked[100:120, 200:230] = True
    inp = _inputs(terrain, blocked=blocked)
    c = model.directed_costs(inp, JACKAL, (90, 190, 130, 240))
    base = dry[1]["jackal"][:, 90:130, 190:240]
    assert np.all(np.isinf(c[4][9, 10:40]))  # south into the block
    assert np.all(np.isinf(c[:, 11:29, 11:39]))  # inside: every neighbour is blocked
    outside = np.ones(c.shape[1:], bool)
    outside[9:31, 9:41] = False
    assert np.array_equal(c[:, outside], base[:, outside])


def test_rain_only_raises_costs(terrain, model, dry) -> None:
    """dry <= light <= medium on every move (the network is monotone in friction), and cost
    rises as friction falls; feasibility can only be lost."""
    costs = {w: model.directed_costs(_inputs(terrain, w), JACKAL) for w in ("light", "medium")}
    costs["dry"] = dry[1]["jackal"]
    for lo, hi in (("dry", "light"), ("light", "medium")):
        a, b = costs[lo], costs[hi]
        assert not np.any(np.isinf(a) & np.isfinite(b))
        f = np.isfinite(a) & np.isfinite(b)
        assert np.all(a[f] <= b[f] * (1 + 1e-6)), (lo, hi)
        assert np.mean(b[f] > a[f]) > 0.5
    # a lower friction multiplier everywhere: strictly costlier on nearly every feasible move
    inp = _inputs(terrain)
    slick = CellInputs(inp.grid, inp.elevation_m, inp.landcover, inp.roughness, inp.valid,
                       np.full(inp.grid.shape, 0.6, np.float32), inp.blocked)
    c = model.directed_costs(slick, WARTHOG)
    d = dry[1]["warthog"]
    f = np.isfinite(c)
    assert np.mean(c[f] > d[f]) > 0.99


def test_mlp_tracks_the_teacher(model) -> None:
    """Held-out error against the clean teacher at each agent's own speed."""
    from agents.train import _predict_terms

    for agent in (JACKAL, WARTHOG):
        rng = np.random.default_rng(123)
        x = teacher.sample_inputs(agent, 4000, rng)
        x[:, 3] = agent.target_speed_mps
        ref = teacher.evaluate(agent, *x.T)
        pred = _predict_terms(model.weights_for(agent), x)
        slope = np.sqrt(1 + (x[:, 0] / 100) ** 2)
        w_ref = 8 * ref.cost + 4 * ref.risk + 0.02 * ref.time_s + 1
        w_pred = 8 * pred[:, 0] + 4 * pred[:, 1] + 0.02 * x[:, 4] * slope / pred[:, 2] + 1
        rel = np.abs(w_pred - w_ref) / w_ref
        assert np.median(rel) < 0.02 and np.percentile(rel, 95) < 0.10, agent.name


# -- export ------------------------------------------------------------------------------------


def test_export_round_trips(tmp_path, dry, model) -> None:
    import rasterio

    inp, costs = dry
    p = export_costs(inp, JACKAL, model, tmp_path / "costs.tif")
    back = read_costs(p)
    assert back.dtype == np.float32 and back.shape == (8, *inp.grid.shape)
    assert np.array_equal(back, costs["jackal"])  # bitwise, inf included
    with rasterio.open(p) as src:
        assert src.descriptions == ("cost_N", "cost_NE", "cost_E", "cost_SE", "cost_S", "cost_SW", "cost_W", "cost_NW")
        assert tuple(src.transform)[:6] == tuple(inp.grid.transform)
        assert src.crs is not None
    # band order: band 3 (E) at (r, c) equals band 7 (W) scored from (r, c + 1) backwards only on flat ground
    assert np.all(np.isinf(back[2][:, -1])) and np.all(np.isinf(back[6][:, 0]))
    with pytest.raises(InputError, match="does not exist"):
        export_costs(inp, JACKAL, model, tmp_path / "nope" / "c.tif")


# -- bad input -----------------------------------------------------------------------------------


def test_missing_weights_file_is_a_clear_error(tmp_path, dry, monkeypatch) -> None:
    inp, _ = dry
    with pytest.raises(NotFoundError, match="hophy train-cost"):
        MLPCostModel(tmp_path).directed_costs(inp, JACKAL)
    monkeypatch.setenv("HOPHY_DATA", str(tmp_path))
    assert data_dir() == tmp_path and weights_dir() == tmp_path / "cost_model"
    with pytest.raises(NotFoundError, match="no cost-model weights"):
        MLPCostModel().directed_costs(inp, JACKAL)
    with pytest.raises(NotFoundError, match="missing"):
        load_weights(tmp_path / "jackal.npz")


def test_agent_without_matching_weights_or_range(dry, model) -> None:
    from dataclasses import replace

    inp, _ = dry
    heavy = replace(JACKAL, name="heavy_jackal", mass_kg=40.0)
    with pytest.raises(NotFoundError, match="physics"):
        model.directed_costs(inp, heavy)
    # same physics, own limits: served by the jackal's weights
    careful = replace(JACKAL, name="careful", max_grade_pct=20.0, target_speed_mps=0.5)
    c = model.directed_costs(inp, careful, (0, 0, 60, 60))
    assert np.isfinite(c).any()
    fast = replace(JACKAL, name="fast", target_speed_mps=3.0)
    with pytest.raises(InputError, match="trained range"):
        model.directed_costs(inp, fast)
    bad = CellInputs(inp.grid, inp.elevation_m, inp.landcover, -np.ones(inp.grid.shape, np.float32),
                     inp.valid, inp.friction, inp.blocked)
    with pytest.raises(InputError, match="roughness"):
        model.directed_costs(bad, JACKAL)


def test_shipped_report_describes_the_training() -> None:
    report = json.loads((weights_dir() / "report.json").read_text())
    assert report["seed"] == 0 and report["torch_version"].startswith("2.")
    for name in ("jackal", "warthog"):
        m = report["models"][name]
        assert m["n_samples"] == 18_090
        assert m["error_vs_teacher"]["objective_w"]["median"] < 0.02
        assert m["loss_curve"][-1]["holdout_mse"] < m["loss_curve"][0]["holdout_mse"]


@pytest.mark.slow
def test_retraining_reproduces_the_shipped_weights() -> None:
    """Retrain the jackal's model from seed 0: predictions within 1e-4 relative of the shipped
    weights (bitwise on the same torch build; the tolerance allows other CPU kernels)."""
    from agents.train import _predict_terms, train_agent_model

    weights, _ = train_agent_model(JACKAL, seed=0)
    shipped = load_weights(find_weights(JACKAL))
    x = teacher.sample_inputs(JACKAL, 2000, np.random.default_rng(7))
    a, b = _predict_terms(weights, x), _predict_terms(shipped, x)
    np.testing.assert_allclose(a, b, rtol=1e-4)


def test_queries_never_import_torch() -> None:
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from hophy_store.maps import load_map\n"
        "from planner.costs import CellInputs\n"
        "from agents.costmodel import MLPCostModel\n"
        "from agents.vehicles import get_agent\n"
        "t = load_map('gardiner')\n"
        "inp = CellInputs(t.grid, t.elevation_m, t.landcover, np.nan_to_num(t.roughness), t.valid,\n"
        "                 np.ones(t.grid.shape, np.float32), np.zeros(t.grid.shape, bool))\n"
        "c = MLPCostModel().directed_costs(inp, get_agent('jackal'), (0, 0, 40, 40))\n"
        "assert np.isfinite(c).any()\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_kernel_arguments_are_made_once_per_agent_spec_and_cell_size(dry, model) -> None:
    """Path figures ask for the packed weights at every query: they are kept per (spec, cell
    size), and a spec that differs (another speed under the same name) gets its own."""
    from dataclasses import replace

    inp, _ = dry
    size = inp.grid.cell_size_m
    first = model._pack(JACKAL, size)
    assert model._pack(JACKAL, size) is first
    slower = replace(JACKAL, target_speed_mps=JACKAL.target_speed_mps * 0.9)
    other = model._pack(slower, size)
    assert other is not first and not np.array_equal(other.pre1, first.pre1)
    rows, cols, dirs = np.array([5, 6]), np.array([5, 6]), np.array([2, 3])
    a = model.move_terms(inp, JACKAL, rows, cols, dirs)
    b = model.move_terms(inp, slower, rows, cols, dirs)
    assert np.all(b.time_s > a.time_s)  # a slower target speed takes longer on every move


def test_move_costs_are_the_cell_costs_of_those_moves(dry, model) -> None:
    """Scoring chosen moves gives, bit for bit, what scoring their cells gives those moves,
    in place on typed layers and through a window copy; a bad layer value on one of a move's
    two cells raises, one on a cell of the source's other moves does not; bad input is
    refused with what to pass."""
    from dataclasses import replace

    inp, costs = dry
    h, w = inp.grid.shape
    typed, other = _typed_and_copied(inp)
    rng = np.random.default_rng(5)
    cells = np.concatenate([rng.integers(0, h * w, 4000), [0, w - 1, h * w - 1, (h - 1) * w]])
    dirs = rng.integers(0, 8, cells.size)
    expect = costs["jackal"].reshape(8, -1)[dirs, cells]
    got = model.move_costs(typed, JACKAL, cells, dirs)
    assert got.dtype == np.float32 and np.array_equal(got, expect)
    assert np.isfinite(got).any() and np.isinf(got).any()  # off the grid and infeasible moves
    assert np.array_equal(model.move_costs(other, JACKAL, cells, dirs), expect)
    for k in range(8):  # every move of a few cells: their cell costs, row by row
        few = cells[:50]
        assert np.array_equal(model.move_costs(typed, JACKAL, few, np.full(few.size, k)),
                              model.cell_costs(typed, JACKAL, few)[k])
    assert model.move_costs(typed, JACKAL, np.array([], np.int64), np.array([], np.int64)).size == 0

    r, c = h // 2, w // 2
    cell = r * w + c
    valid = typed.valid.copy()
    valid[r, c - 1 : c + 2] = True
    bad = typed.elevation_m.copy()
    bad[r, c + 1] = np.nan  # the east neighbour (direction 2) only
    broken = replace(typed, elevation_m=bad, valid=valid)
    with pytest.raises(InputError, match="elevation_m must be finite"):
        model.move_costs(broken, JACKAL, np.array([cell]), np.array([2]))
    assert model.move_costs(broken, JACKAL, np.array([cell]), np.array([6])).shape == (1,)
    with pytest.raises(InputError, match="one entry per move"):
        model.move_costs(typed, JACKAL, np.array([cell, cell]), np.array([2]))
    with pytest.raises(InputError, match="direction numbers"):
        model.move_costs(typed, JACKAL, np.array([cell]), np.array([8]))
    with pytest.raises(InputError, match="cell indices"):
        model.move_costs(typed, JACKAL, np.array([h * w]), np.array([0]))
