"""The learned traversal cost as a :class:`planner.costs.CostModel`, run by compiled kernels.

``MLPCostModel`` loads each agent's MLP weights from ``<data>/cost_model/<agent>.npz`` (see
:func:`hophy_store.data.data_dir`), packs them with the agent's constants and calls
``planner.kernels.cost``.  No torch here: training lives in ``agents.train``.

Objective per directed move (paper weights)::

    w = 8 cost + 4 risk + 0.02 time_s + 1 step

Feasibility is rule-based, never learned: a move is +inf when it leaves the map, either cell
is invalid, the destination is blocked or of a class the agent may not enter, the signed grade
exceeds ``agent.max_grade_pct``, or the teacher's traction rule fails.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hophy_store.agentspec import AgentSpec
from hophy_store.data import data_dir
from hophy_store.errors import InputError, NotFoundError
from hophy_store.grid import DIR_LEN
from planner.costs import CellInputs, MoveTerms, Window
from planner.kernels import cost as K

from . import teacher
from .vehicles import base_friction_table, physics_signature

__all__ = [
    "OBJECTIVE_WEIGHTS",
    "data_dir",
    "weights_dir",
    "find_weights",
    "load_weights",
    "MLPCostModel",
]

#: (cost, risk, time_s, step) weights of the objective (the paper's).
OBJECTIVE_WEIGHTS: tuple[float, float, float, float] = (8.0, 4.0, 0.02, 1.0)
_WEIGHT_KEYS = ("w1", "b1", "w2", "b2", "w3", "b3", "x_lo", "x_hi", "y_mean", "y_std")


def weights_dir() -> Path:
    """Where cost-model weights live: ``<data_dir>/cost_model`` (``data_dir`` is
    :func:`hophy_store.data.data_dir`: ``$HOPHY_DATA`` if set, else the shipped data)."""
    return data_dir() / "cost_model"


def find_weights(agent: AgentSpec, directory: str | Path | None = None) -> Path:
    """The weights file for ``agent``: ``<agent>.npz`` if its physics match the agent's, else
    any file trained for the same physics.  NotFoundError says what exists and how to fix it."""
    d = Path(directory) if directory is not None else weights_dir()
    want = physics_signature(agent)
    own = d / f"{agent.name}.npz"
    files = sorted(d.glob("*.npz")) if d.is_dir() else []
    ordered = ([own] if own in files else []) + [f for f in files if f != own]
    mismatched = []
    for f in ordered:
        meta = json.loads(str(np.load(f, allow_pickle=False)["meta"]))
        if meta["physics"] == want:
            return f
        mismatched.append(f.name)
    if not files:
        raise NotFoundError(
            f"no cost-model weights in {d} (missing file {own.name}); run `hophy train-cost` "
            "or point HOPHY_DATA at a data directory that has cost_model/*.npz"
        )
    raise NotFoundError(
        f"no cost-model weights in {d} for agent {agent.name!r} with physics {want} "
        f"(files there: {mismatched}); train one with agents.train.train_cost_model(agents=[agent])"
    )


def load_weights(path: str | Path) -> dict[str, np.ndarray]:
    """Arrays of one weights file (float32 layers, float64 normalisation)."""
    p = Path(path)
    if not p.is_file():
        raise NotFoundError(f"cost-model weights file {p} is missing; run `hophy train-cost`")
    with np.load(p, allow_pickle=False) as z:
        missing = [k for k in _WEIGHT_KEYS if k not in z]
        if missing:
            raise InputError(f"weights file {p} lacks arrays {missing}; retrain with `hophy train-cost`")
        return {k: np.asarray(z[k]) for k in _WEIGHT_KEYS}


@dataclass(frozen=True, eq=False)
class _Packed:
    """Kernel arguments for one (agent, cell size)."""

    phys: np.ndarray
    base_mu: np.ndarray
    allowed: np.ndarray
    w1: np.ndarray
    pre1: np.ndarray
    w2t: np.ndarray
    b2: np.ndarray
    w3: np.ndarray
    b3: np.ndarray
    xn: np.ndarray
    yn: np.ndarray

    def args(self) -> tuple[np.ndarray, ...]:
        return (self.phys, self.base_mu, self.allowed, self.w1, self.pre1, self.w2t,
                self.b2, self.w3, self.b3, self.xn, self.yn)


_LAYER_DTYPES = (("elevation_m", np.float32), ("landcover", np.uint8), ("roughness", np.float32),
                 ("valid", np.bool_), ("friction", np.float32), ("blocked", np.bool_))


def _typed_full_layers(inputs: CellInputs) -> tuple[np.ndarray, ...] | None:
    """Flat read-only views of the whole-grid layers when they already have the kernel's
    dtypes and are C-contiguous (None otherwise), unchecked."""
    shape = inputs.grid.shape
    arrs = []
    for name, dtype in _LAYER_DTYPES:
        arr = getattr(inputs, name)
        if not (isinstance(arr, np.ndarray) and arr.shape == shape and arr.dtype == dtype
                and arr.flags.c_contiguous):
            return None
        arrs.append(_read_only(arr.reshape(-1)))
    return tuple(arrs)


def _full_layers(inputs: CellInputs, rows: np.ndarray, cols: np.ndarray, dirs: np.ndarray
                 ) -> tuple[np.ndarray, ...] | None:
    """:func:`_typed_full_layers`, after checking the layers on the moves' end cells only."""
    arrs = _typed_full_layers(inputs)
    if arrs is None:
        return None
    _raise_layer_faults(K.move_faults(rows, cols, dirs, inputs.grid.shape[1], *arrs[:5]))
    return tuple(arrs)


def _cells_window(inputs: CellInputs, cells: np.ndarray
                  ) -> tuple[np.ndarray, int, tuple[np.ndarray, ...]]:
    """``(local, width, layers)``: the flat ``cells`` (int64, on the grid) as indices into
    the window around them with a one-cell halo, its width, and its layers copied and
    checked (:func:`_prepare_layers`)."""
    H, W = inputs.grid.shape
    rows, cols = np.divmod(cells, W)
    hr0, hc0 = max(int(rows.min()) - 1, 0), max(int(cols.min()) - 1, 0)
    hr1, hc1 = min(int(rows.max()) + 2, H), min(int(cols.max()) + 2, W)
    layers = _prepare_layers(inputs, hr0, hr1, hc0, hc1)
    return (rows - hr0) * (hc1 - hc0) + (cols - hc0), hc1 - hc0, layers


def _fault_counts(lc: np.ndarray, elev: np.ndarray, rough: np.ndarray, fric: np.ndarray
                  ) -> np.ndarray:
    """The counts :func:`planner.kernels.cost.layer_faults` gives, of the values of valid
    cells given."""
    return np.array([int(((lc < 1) | (lc > 8)).sum()), int((~np.isfinite(elev)).sum()),
                     int((~((rough >= 0.0) & np.isfinite(rough))).sum()),
                     int((~((fric >= 0.0) & np.isfinite(fric))).sum())])


def _raise_layer_faults(bad: np.ndarray) -> None:
    """InputError naming the first kind of fault :func:`planner.kernels.cost.layer_faults`
    counted, if any."""
    if bad[0]:
        raise InputError(f"{int(bad[0])} valid cells have land-cover codes outside 1..8; "
                         "mark them invalid")
    for count, name, need in ((bad[1], "elevation_m", "finite"),
                              (bad[2], "roughness", "finite and >= 0.0"),
                              (bad[3], "friction", "finite and >= 0.0")):
        if count:
            raise InputError(f"CellInputs.{name} must be {need} on valid cells; "
                             f"{int(count)} are not")


def _prepare_layers(inputs: CellInputs, r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, ...]:
    """Flat, typed copies/views of the layers on rows r0..r1-1, cols c0..c1-1, validated."""
    sl = (slice(r0, r1), slice(c0, c1))
    shape = inputs.grid.shape
    for name in ("elevation_m", "landcover", "roughness", "valid", "friction", "blocked"):
        arr = getattr(inputs, name)
        if getattr(arr, "shape", None) != shape:
            raise InputError(f"CellInputs.{name} must have the grid's shape {shape}, got {getattr(arr, 'shape', None)}")
    elev = np.ascontiguousarray(inputs.elevation_m[sl], dtype=np.float32)
    lc = np.ascontiguousarray(inputs.landcover[sl], dtype=np.uint8)
    rough = np.ascontiguousarray(inputs.roughness[sl], dtype=np.float32)
    valid = np.ascontiguousarray(inputs.valid[sl], dtype=np.bool_)
    fric = np.ascontiguousarray(inputs.friction[sl], dtype=np.float32)
    blocked = np.ascontiguousarray(inputs.blocked[sl], dtype=np.bool_)
    _raise_layer_faults(_fault_counts(lc[valid], elev[valid], rough[valid], fric[valid]))
    return tuple(_read_only(a.ravel()) for a in (elev, lc, rough, valid, fric, blocked))


def _read_only(a: np.ndarray) -> np.ndarray:
    """A read-only view of ``a``.  The kernels only read the layers, and numba compiles one
    version per writable or read-only argument: planners whose layers come from a snapshot
    over the bus (read-only Arrow buffers) and from the store's layer cache (writable maps)
    then share one compiled version, the one ``hophy prepare`` warms."""
    v = a.view()
    v.flags.writeable = False
    return v


class MLPCostModel:
    """The paper's traversal-cost MLP, evaluated by numba kernels (implements ``CostModel``).

    ``weights``: a directory of ``<agent>.npz`` files (default :func:`weights_dir`).
    """

    def __init__(self, weights: str | Path | None = None) -> None:
        self.weights_path = Path(weights) if weights is not None else weights_dir()
        self._weights: dict[str, dict[str, np.ndarray]] = {}
        self._packs: dict[tuple[AgentSpec, float], _Packed] = {}

    # -- weights and constants ------------------------------------------------------------
    def weights_for(self, agent: AgentSpec) -> dict[str, np.ndarray]:
        """The agent's weight arrays (cached); NotFoundError if none match its physics."""
        if agent.name not in self._weights:
            w = load_weights(find_weights(agent, self.weights_path))
            s_lo, s_hi = float(w["x_lo"][3]), float(w["x_hi"][3])
            if not (s_lo <= agent.target_speed_mps <= s_hi):
                raise InputError(
                    f"agent {agent.name!r}: target speed {agent.target_speed_mps} m/s is outside the "
                    f"cost model's trained range [{s_lo}, {s_hi}] m/s; retrain for it"
                )
            self._weights[agent.name] = w
        return self._weights[agent.name]

    def fingerprint(self, agent: AgentSpec) -> str:
        """Identity of this agent's cost function: a digest of its weights and spec.  Derived
        data (landmark tables) made under another fingerprint must not be reused."""
        import hashlib
        import json as _json

        w = self.weights_for(agent)
        h = hashlib.sha256(_json.dumps(agent.to_row(), sort_keys=True).encode())
        for key in sorted(w):
            h.update(key.encode())
            h.update(np.ascontiguousarray(w[key]).tobytes())
        return h.hexdigest()[:16]

    def _pack(self, agent: AgentSpec, cell_size_m: float) -> _Packed:
        """The kernels' arguments for ``agent`` at ``cell_size_m``, made once per pair (each
        query's path figures ask for them)."""
        key = (agent, float(cell_size_m))  # a frozen spec, its classes a tuple: hashable
        packed = self._packs.get(key)
        if packed is None:
            packed = self._packs[key] = self._make_pack(agent, cell_size_m)
        return packed

    def _make_pack(self, agent: AgentSpec, cell_size_m: float) -> _Packed:
        w = self.weights_for(agent)
        lo, hi = w["x_lo"], w["x_hi"]
        if not (lo[4] <= cell_size_m and cell_size_m * np.sqrt(2.0) <= hi[4]):
            raise InputError(
                f"cell size {cell_size_m} m: moves of {cell_size_m:.3g}..{cell_size_m * np.sqrt(2):.3g} m "
                f"fall outside the cost model's trained distance range [{lo[4]}, {hi[4]}] m"
            )

        def norm(x: float, j: int) -> float:
            return 2.0 * (min(max(x, lo[j]), hi[j]) - lo[j]) / (hi[j] - lo[j]) - 1.0

        w1 = w["w1"].astype(np.float32)
        vn = norm(agent.target_speed_mps, 3)
        pre1 = np.stack([
            w["b1"].astype(np.float64) + w1[:, 3] * vn + w1[:, 4] * norm(cell_size_m * L, 4)
            for L in (1.0, float(np.sqrt(2.0)))
        ]).astype(np.float32)
        rp = teacher.rule_params(agent)
        phys = np.zeros(K.N_PHYS, dtype=np.float64)
        phys[K.P_MAX_GRADE] = agent.max_grade_pct
        phys[K.P_CELL] = cell_size_m
        phys[K.P_ROLL] = rp["rolling_factor"]
        phys[K.P_TRACT] = rp["traction_factor"]
        phys[K.P_ROUGH_REF] = rp["rough_ref_m"]
        phys[K.P_CRR_MIN] = rp["crr_min"]
        phys[K.P_CRR_SOFT] = rp["crr_soft"]
        phys[K.P_MU_FIRM] = rp["mu_firm"]
        phys[K.P_CRR_ROUGH] = rp["crr_rough"]
        phys[K.P_SPEED] = agent.target_speed_mps
        phys[K.P_W_COST], phys[K.P_W_RISK], phys[K.P_W_TIME], phys[K.P_W_STEP] = OBJECTIVE_WEIGHTS
        phys[K.P_L0] = teacher.L0_M
        allowed = np.zeros(9, dtype=np.uint8)
        allowed[list(agent.allowed_codes)] = 1
        return _Packed(
            phys=phys, base_mu=base_friction_table(), allowed=allowed, w1=w1, pre1=pre1,
            w2t=np.ascontiguousarray(w["w2"].T, dtype=np.float32), b2=w["b2"].astype(np.float32),
            w3=np.ascontiguousarray(w["w3"], dtype=np.float32), b3=w["b3"].astype(np.float32),
            xn=np.stack([lo[:3], hi[:3]]).astype(np.float64),
            yn=np.stack([w["y_mean"], w["y_std"]]).astype(np.float64),
        )

    # -- CostModel protocol -----------------------------------------------------------------
    def directed_costs(
        self, inputs: CellInputs, agent: AgentSpec, window: Window | None = None
    ) -> np.ndarray:
        """Costs ``(8, h, w)`` float32 of leaving each cell of ``window`` (whole grid if None),
        +inf where infeasible or off-map.  Only the window and a one-cell halo are read."""
        H, W = inputs.grid.shape
        r0, c0, r1, c1 = (0, 0, H, W) if window is None else (int(v) for v in window)
        if not (0 <= r0 < r1 <= H and 0 <= c0 < c1 <= W):
            raise InputError(f"window {window} must satisfy 0 <= r0 < r1 <= {H}, 0 <= c0 < c1 <= {W}")
        packed = self._pack(agent, inputs.grid.cell_size_m)
        hr0, hc0, hr1, hc1 = max(r0 - 1, 0), max(c0 - 1, 0), min(r1 + 1, H), min(c1 + 1, W)
        layers = _prepare_layers(inputs, hr0, hr1, hc0, hc1)
        # A halo clipped only at the map border, so leaving the sub-grid = leaving the map.
        return K.window_costs(r0 - hr0, r1 - hr0, c0 - hc0, c1 - hc0, hc1 - hc0, *layers, *packed.args())

    def cell_costs(self, inputs: CellInputs, agent: AgentSpec, cells: np.ndarray) -> np.ndarray:
        """Costs ``(8, n)`` float32 of leaving each cell of ``cells`` (flat indices
        ``row * width + col``), e.g. a corridor or the cells of changed GSNodes."""
        H, W = inputs.grid.shape
        cells = np.asarray(cells)
        if cells.ndim != 1 or (cells.size and not np.issubdtype(cells.dtype, np.integer)):
            raise InputError("cells must be a 1-D array of integer flat indices row * width + col")
        cells = cells.astype(np.int64)
        if cells.size == 0:
            return np.empty((8, 0), dtype=np.float32)
        if cells.min() < 0 or cells.max() >= H * W:
            raise InputError(f"cell indices must lie in [0, {H * W}), got {cells.min()}..{cells.max()}")
        packed = self._pack(agent, inputs.grid.cell_size_m)
        # the whole grid's layers as they are, checked on the cells and their neighbours
        # only: scattered cells (the edge of an area of rain) span most of the grid, whose
        # window copied and checked took 0.3 s on zion-fine
        full = _typed_full_layers(inputs)
        if full is not None:
            _raise_layer_faults(K.layer_faults(cells, W, *full[:5]))
            return K.cell_costs(cells, W, *full, *packed.args())
        local, width, layers = _cells_window(inputs, cells)
        return K.cell_costs(local, width, *layers, *packed.args())

    def move_costs(self, inputs: CellInputs, agent: AgentSpec, cells: np.ndarray,
                   dirs: np.ndarray) -> np.ndarray:
        """Costs ``(n,)`` float32 of the move from each cell ``cells[i]`` (flat index
        ``row * width + col``) in direction ``dirs[i]``: what :meth:`cell_costs` gives those
        moves, without scoring the cells' other moves."""
        H, W = inputs.grid.shape
        cells = np.asarray(cells)
        dirs = np.asarray(dirs)
        if cells.ndim != 1 or dirs.shape != cells.shape:
            raise InputError(f"cells and dirs must be 1-D arrays of one entry per move, got "
                             f"shapes {cells.shape} and {dirs.shape}")
        if cells.size == 0:
            return np.empty(0, dtype=np.float32)
        if not (np.issubdtype(cells.dtype, np.integer) and np.issubdtype(dirs.dtype, np.integer)):
            raise InputError("cells (flat indices row * width + col) and dirs must be integers")
        cells = cells.astype(np.int64)
        dirs = dirs.astype(np.int64)
        if cells.min() < 0 or cells.max() >= H * W:
            raise InputError(f"cell indices must lie in [0, {H * W}), got {cells.min()}..{cells.max()}")
        if dirs.min() < 0 or dirs.max() > 7:
            raise InputError("dirs must be direction numbers 0..7 (N, NE, E, SE, S, SW, W, NW)")
        packed = self._pack(agent, inputs.grid.cell_size_m)
        full = _typed_full_layers(inputs)
        if full is not None:  # the moves' two cells checked as the kernel reads them
            out, bad = K.move_costs(cells, dirs, W, *full, *packed.args())
            _raise_layer_faults(bad)
            return out
        local, width, layers = _cells_window(inputs, cells)
        return K.move_costs(local, dirs, width, *layers, *packed.args())[0]

    def move_terms(
        self,
        inputs: CellInputs,
        agent: AgentSpec,
        rows: np.ndarray,
        cols: np.ndarray,
        dirs: np.ndarray,
    ) -> MoveTerms:
        """Terms of the moves from ``(rows[i], cols[i])`` in direction ``dirs[i]``; energy in J
        (teacher units: cost x m g 100 m).  Infeasible moves get +inf terms."""
        rows = np.asarray(rows, dtype=np.int64).ravel()
        cols = np.asarray(cols, dtype=np.int64).ravel()
        dirs = np.asarray(dirs, dtype=np.int64).ravel()
        if not (rows.shape == cols.shape == dirs.shape):
            raise InputError(f"rows, cols, dirs need one entry per move, got {rows.shape}, {cols.shape}, {dirs.shape}")
        if dirs.size and (dirs.min() < 0 or dirs.max() > 7):
            raise InputError("dirs must be direction numbers 0..7 (N, NE, E, SE, S, SW, W, NW)")
        packed = self._pack(agent, inputs.grid.cell_size_m)
        H, W = inputs.grid.shape
        if rows.size == 0:
            e = np.empty(0)
            return MoveTerms(cost=e, energy=e.copy(), time_s=e.copy(), risk=e.copy(), length_m=e.copy())
        layers = _full_layers(inputs, rows, cols, dirs)
        if layers is not None:  # typed full-grid arrays: no copy, only the moves' cells checked
            out = K.move_terms(rows, cols, dirs, W, *layers, *packed.args())
        else:
            hr0 = min(max(int(rows.min()) - 1, 0), H - 1)
            hc0 = min(max(int(cols.min()) - 1, 0), W - 1)
            hr1 = max(min(int(rows.max()) + 2, H), hr0 + 1)
            hc1 = max(min(int(cols.max()) + 2, W), hc0 + 1)
            layers = _prepare_layers(inputs, hr0, hr1, hc0, hc1)
            out = K.move_terms(rows - hr0, cols - hc0, dirs, hc1 - hc0, *layers, *packed.args())
        # moves whose source lies outside the map come out +inf from the local bounds check
        off = ~inputs.grid.contains(rows, cols)
        out[:4, off] = np.inf
        m_g_l0 = agent.mass_kg * teacher.G_MPS2 * teacher.L0_M
        return MoveTerms(
            cost=out[0], energy=out[1] * m_g_l0, time_s=out[3], risk=out[2],
            length_m=DIR_LEN[dirs] * inputs.grid.cell_size_m,
        )

    def lower_bound(self, agent: AgentSpec) -> tuple[float, float]:
        """``(per_move, per_m) = (1, 0.02 / target_speed)``: provable, because the kernels'
        cost and risk heads are exponentials (> 0), the achieved speed is clamped to at most
        the target speed and the slope length is at least the horizontal length."""
        _, _, w_time, w_step = OBJECTIVE_WEIGHTS
        return (w_step, w_time / agent.target_speed_mps)
