"""The teacher: a first-principles ground-vehicle model that generates the MLP's training set.

It stands in for the vehicle simulator the paper drew its 18,090 Jackal traversals from (we
have no simulator).  Every assumption is stated here and in ``docs/cost_model.md``.

One transition (a straight move between two cell centres) is described by five features:

- ``grade_pct``: signed grade along the move, 100 * rise / horizontal run (uphill > 0)
- ``roughness_m``: DEM roughness of the ground crossed (mean of the two cells)
- ``friction``: effective friction coefficient = base friction of the land-cover class x the
  context multiplier (rain lowers it), mean of the two cells
- ``target_speed_mps``: the speed the vehicle's controller aims for
- ``distance_m``: horizontal length of the move

Model (per move; ``tan = grade/100``, ``cos = 1/sqrt(1 + tan^2)``, ``g = 9.81``):

1. Roughness ratio ``rho = roughness / (roughness_per_clearance * clearance_m)``.
2. Rolling resistance ``crr = rolling_factor * (CRR_MIN + CRR_SOFT * max(0, MU_FIRM - mu)^2)
   + CRR_ROUGH * rho / (1 + rho)``: softer, slipperier ground rolls harder; rough ground adds
   obstacle-climbing losses.
3. Required traction coefficient ``tau = tan + crr`` (the tractive force along the slope over
   the normal force; negative = braking downhill).  Available traction
   ``mu_avail = mu * traction_factor``.  Traction ratio ``r = |tau| / mu_avail``; the move is
   **infeasible when r > 1** (the wheels/tracks cannot hold or climb).  Slip
   ``i = SLIP_MAX * r^4``.
4. Speed: the controller slows with roughness ``f_r = 1/(1 + rho^2)`` and slope
   ``f_s = 1/(1 + (tan/tan_slow)^2)``; drive power caps the wheel speed at
   ``efficiency * (power_w - hotel_power_w) / (m g cos tau)`` when climbing; ground speed is
   ``v = min(v_target f_r f_s, v_power) (1 - i)``.  Time ``t = d / (cos v)``.
5. Energy ``E = max(0, tau) m g d / (efficiency (1 - i)) + hotel_power_w t`` (no regeneration
   downhill; brakes dissipate).  Cost = ``E / (m g L0)`` with ``L0 = 100 m``: dimensionless,
   about 1 for lifting the vehicle 100 m.
6. Risk (hazard index accumulated per ``L0`` of slope distance):
   ``W_SLIP r^2 + W_TIP (tan/tan_tip)^2 + W_VIB (rho v / v_target)^2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hophy_store.agentspec import AgentSpec
from hophy_store.errors import InputError

from .vehicles import VehicleParams, vehicle_params

__all__ = [
    "G_MPS2", "L0_M", "CRR_MIN", "CRR_SOFT", "MU_FIRM", "CRR_ROUGH", "SLIP_MAX",
    "W_SLIP", "W_TIP", "W_VIB", "N_SAMPLES", "FEATURES",
    "TeacherOut", "FeatureBox", "feature_box", "rule_params", "traction_ratio", "evaluate",
    "sample_inputs", "training_set",
]

G_MPS2 = 9.81
L0_M = 100.0
CRR_MIN = 0.02
CRR_SOFT = 0.40
MU_FIRM = 0.90
CRR_ROUGH = 0.05
SLIP_MAX = 0.5
W_SLIP, W_TIP, W_VIB = 0.5, 0.5, 1.0
#: The paper's training-set size.
N_SAMPLES = 18_090
FEATURES: tuple[str, ...] = ("grade_pct", "roughness_m", "friction", "target_speed_mps", "distance_m")


@dataclass(frozen=True, eq=False)
class TeacherOut:
    """Teacher outputs per move (float64 arrays); NaN outputs where ``feasible`` is False."""

    feasible: np.ndarray
    cost: np.ndarray  # E / (m g L0)
    energy_j: np.ndarray
    risk: np.ndarray
    speed_mps: np.ndarray
    time_s: np.ndarray


@dataclass(frozen=True)
class FeatureBox:
    """Per-feature training range ``[lo, hi]``; the model clips inputs to it."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]

    def as_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.lo, dtype=np.float64), np.asarray(self.hi, dtype=np.float64)


def feature_box(agent: AgentSpec) -> FeatureBox:
    """The input ranges an agent's model is trained on (grade, roughness, friction, speed, distance)."""
    vp = vehicle_params(agent.vehicle_class)
    return FeatureBox(
        lo=(-100.0, 0.0, 0.10, vp.speed_range_mps[0], 1.0),
        hi=(100.0, 6.0, 1.00, vp.speed_range_mps[1], 50.0),
    )


def rule_params(agent: AgentSpec) -> dict[str, float]:
    """The constants of the traction feasibility rule for ``agent`` (shared with the kernels)."""
    vp = vehicle_params(agent.vehicle_class)
    return {
        "rolling_factor": agent.rolling_factor,
        "traction_factor": agent.traction_factor,
        "rough_ref_m": vp.roughness_per_clearance * agent.clearance_m,
        "crr_min": CRR_MIN,
        "crr_soft": CRR_SOFT,
        "mu_firm": MU_FIRM,
        "crr_rough": CRR_ROUGH,
    }


def _crr_tau_ratio(
    grade_pct: np.ndarray, roughness_m: np.ndarray, friction: np.ndarray, rp: dict[str, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    tan = np.asarray(grade_pct, dtype=np.float64) / 100.0
    rho = np.asarray(roughness_m, dtype=np.float64) / rp["rough_ref_m"]
    mu = np.asarray(friction, dtype=np.float64)
    soft = np.maximum(0.0, rp["mu_firm"] - mu)
    crr = rp["rolling_factor"] * (rp["crr_min"] + rp["crr_soft"] * soft * soft)
    crr = crr + rp["crr_rough"] * rho / (1.0 + rho)
    tau = tan + crr
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.abs(tau) / (mu * rp["traction_factor"])
    ratio = np.where(mu > 0, ratio, np.inf)
    return rho, crr, tau, ratio


def traction_ratio(
    grade_pct: np.ndarray, roughness_m: np.ndarray, friction: np.ndarray, agent: AgentSpec
) -> np.ndarray:
    """Required over available traction; a move is feasible by traction iff this is <= 1."""
    return _crr_tau_ratio(grade_pct, roughness_m, friction, rule_params(agent))[3]


def evaluate(
    agent: AgentSpec,
    grade_pct: np.ndarray,
    roughness_m: np.ndarray,
    friction: np.ndarray,
    target_speed_mps: np.ndarray | float,
    distance_m: np.ndarray | float,
) -> TeacherOut:
    """Teacher outputs for moves (broadcast arrays).  Raises InputError on non-physical input."""
    v_t = np.asarray(target_speed_mps, dtype=np.float64)
    d = np.asarray(distance_m, dtype=np.float64)
    r_in = np.asarray(roughness_m, dtype=np.float64)
    if np.any(~(v_t > 0)):
        raise InputError("target_speed_mps must be positive (m/s)")
    if np.any(~(d > 0)):
        raise InputError("distance_m must be positive (m)")
    if np.any(~(r_in >= 0)):
        raise InputError("roughness_m must be >= 0 (m)")
    vp: VehicleParams = vehicle_params(agent.vehicle_class)
    rp = rule_params(agent)
    rho, crr, tau, ratio = _crr_tau_ratio(grade_pct, r_in, friction, rp)
    tan = np.asarray(grade_pct, dtype=np.float64) / 100.0
    cos = 1.0 / np.sqrt(1.0 + tan * tan)
    feasible = ratio <= 1.0
    r = np.where(feasible, ratio, 1.0)
    slip = SLIP_MAX * r**4
    m_g = agent.mass_kg * G_MPS2
    f_r = 1.0 / (1.0 + rho * rho)
    f_s = 1.0 / (1.0 + (tan / vp.tan_slow) ** 2)
    drive = vp.efficiency * (agent.power_w - vp.hotel_power_w)
    with np.errstate(divide="ignore"):
        v_power = np.where(tau > 0, drive / (m_g * cos * np.maximum(tau, 1e-300)), np.inf)
    v = np.minimum(v_t * f_r * f_s, v_power) * (1.0 - slip)
    slope_len = d / cos
    t = slope_len / v
    energy = np.maximum(0.0, tau) * m_g * d / (vp.efficiency * (1.0 - slip)) + vp.hotel_power_w * t
    rate = W_SLIP * r * r + W_TIP * (tan / vp.tan_tip) ** 2 + W_VIB * (rho * v / v_t) ** 2
    risk = rate * slope_len / L0_M
    nan = np.nan
    return TeacherOut(
        feasible=np.broadcast_to(feasible, np.broadcast(feasible, v).shape).copy(),
        cost=np.where(feasible, energy / (m_g * L0_M), nan),
        energy_j=np.where(feasible, energy, nan),
        risk=np.where(feasible, risk, nan),
        speed_mps=np.where(feasible, v, nan),
        time_s=np.where(feasible, t, nan),
    )


def sample_inputs(agent: AgentSpec, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` traction-feasible feature rows ``(n, 5)`` drawn over the agent's feature box.

    Grades mix uniform and N(0, 20 %); roughness mixes exponential (mean 0.8 m) and uniform;
    half the target speeds lie within 10 % of the agent's own.
    """
    lo, hi = feature_box(agent).as_arrays()
    rows: list[np.ndarray] = []
    have = 0
    while have < n:
        m = 2 * (n - have) + 64
        grade = np.where(rng.random(m) < 0.5, rng.uniform(lo[0], hi[0], m), rng.normal(0.0, 20.0, m))
        rough = np.where(rng.random(m) < 0.6, rng.exponential(0.8, m), rng.uniform(lo[1], hi[1], m))
        mu = rng.uniform(lo[2], hi[2], m)
        near = agent.target_speed_mps * rng.uniform(0.9, 1.1, m)
        speed = np.where(rng.random(m) < 0.5, rng.uniform(lo[3], hi[3], m), near)
        dist = rng.uniform(lo[4], hi[4], m)
        x = np.stack([grade, rough, mu, speed, dist], axis=1)
        x = np.clip(x, lo, hi)
        ok = traction_ratio(x[:, 0], x[:, 1], x[:, 2], agent) <= 1.0
        rows.append(x[ok])
        have += int(ok.sum())
    return np.concatenate(rows)[:n]


def targets(agent: AgentSpec, x: np.ndarray) -> np.ndarray:
    """Training targets ``(n, 3)``: cost and risk per ``L0`` of horizontal distance, and the
    achieved-over-target speed ratio (the MLP's three heads)."""
    out = evaluate(agent, x[:, 0], x[:, 1], x[:, 2], x[:, 3], x[:, 4])
    if not out.feasible.all():
        raise InputError("targets() needs traction-feasible inputs; use sample_inputs()")
    per = L0_M / x[:, 4]
    return np.stack([out.cost * per, out.risk * per, out.speed_mps / x[:, 3]], axis=1)


def training_set(
    agent: AgentSpec, n: int = N_SAMPLES, seed: int = 0, noise: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """``(features (n,5), targets (n,3))``, seeded.  With ``noise`` the features carry sensor
    noise (grade +-0.5 %, roughness x lognormal 5 %, friction +-0.01) and targets a 2 %
    lognormal spread, both around the clean teacher value (augmentation)."""
    rng = np.random.default_rng(seed)
    x = sample_inputs(agent, n, rng)
    y = targets(agent, x)
    if noise:
        lo, hi = feature_box(agent).as_arrays()
        x = x.copy()
        x[:, 0] += rng.normal(0.0, 0.5, n)
        x[:, 1] *= rng.lognormal(0.0, 0.05, n)
        x[:, 2] += rng.normal(0.0, 0.01, n)
        x = np.clip(x, lo, hi)
        y = y * rng.lognormal(0.0, 0.02, (n, 3))
        y[:, 2] = np.minimum(y[:, 2], 1.0)
    return x, y
