"""Agent catalog and vehicle parameters.

An agent is an :class:`~hophy_store.agentspec.AgentSpec` (plain data).  The shipped catalog is
``hophy_store/catalog/agents.toml``, read by :func:`hophy_store.agentspec.shipped_agents`; users
add agents from their own TOML files of the same form (one table per agent, keys =
``AgentSpec`` field names)::

    [mybot]
    vehicle_class = "wheeled"
    max_grade_pct = 30.0
    target_speed_mps = 0.8

Vehicle parameters that are not part of the spec (drivetrain efficiency, tip-over geometry, ...)
are kept here keyed by ``vehicle_class``; surface tables (base friction per land-cover class,
rain friction reductions) are kept here too, as data.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from hophy_store.agentspec import AgentSpec, read_agent_file, shipped_agents
from hophy_store.errors import InputError, NotFoundError
from hophy_store.terrain import CLASS_CODE, HOPHY_CLASSES
from hophy_store.weather import RAIN_FRICTION_REDUCTION, WEATHER_CODE, check_level, friction_factor

__all__ = [
    "BASE_FRICTION",
    "RAIN_FRICTION_REDUCTION",
    "VehicleParams",
    "VEHICLE_PARAMS",
    "base_friction_table",
    "rain_friction_factor",
    "vehicle_params",
    "physics_signature",
    "load_catalog",
    "load_agent_file",
    "get_agent",
    "agent_names",
]

#: Effective dry friction coefficient (tyre/track on ground) per HOPHY land-cover class.
#: Assumed values from tyre-terramechanics tables: leaf litter/roots, brush, grass, mud, tilled
#: soil, rock and gravel, pavement, snow.  Rain multiplies them by ``1 - reduction``.
BASE_FRICTION: dict[str, float] = {
    "forest": 0.55,
    "shrub": 0.60,
    "herbaceous": 0.50,
    "wetland": 0.35,
    "cropland": 0.55,
    "barren": 0.65,
    "developed": 0.80,
    "water_snow": 0.25,
}

def base_friction_table() -> np.ndarray:
    """Base friction indexed by class code (float64, length 9; index 0 = invalid -> 0)."""
    table = np.zeros(len(HOPHY_CLASSES) + 1, dtype=np.float64)
    for name, mu in BASE_FRICTION.items():
        table[CLASS_CODE[name]] = mu
    return table


def rain_friction_factor(landcover: np.ndarray, level: str) -> np.ndarray:
    """Context friction multiplier per cell (float32) for ``level`` in dry | light | medium:
    :func:`hophy_store.weather.friction_factor` of the level's code."""
    code = WEATHER_CODE[check_level(level, allow_dry=True)]
    return friction_factor(landcover, code).astype(np.float32)


@dataclass(frozen=True)
class VehicleParams:
    """Vehicle-class parameters of the teacher model that ``AgentSpec`` does not carry.

    - ``efficiency``: drivetrain efficiency, battery to ground (0..1]
    - ``hotel_power_w``: electronics/idle power drawn whatever the motion
    - ``tan_tip``: tangent of the static pitch tip-over angle (half wheelbase / CoG height)
    - ``tan_slow``: slope tangent at which the controller's speed falls to 1/2 of target
    - ``roughness_per_clearance``: the DEM roughness (m) that halves speed, per metre of
      ground clearance (DEM roughness is a cell-scale proxy for sub-cell obstacles)
    - ``speed_range_mps``: target speeds the learned model is trained for
    """

    efficiency: float
    hotel_power_w: float
    tan_tip: float
    tan_slow: float
    roughness_per_clearance: float
    speed_range_mps: tuple[float, float]


VEHICLE_PARAMS: dict[str, VehicleParams] = {
    "wheeled": VehicleParams(
        efficiency=0.70, hotel_power_w=20.0, tan_tip=1.0, tan_slow=0.6,
        roughness_per_clearance=8.0, speed_range_mps=(0.2, 2.0),
    ),
    "tracked": VehicleParams(
        efficiency=0.60, hotel_power_w=150.0, tan_tip=1.2, tan_slow=0.7,
        roughness_per_clearance=8.0, speed_range_mps=(0.3, 5.0),
    ),
}


def vehicle_params(vehicle_class: str) -> VehicleParams:
    """Teacher parameters of a vehicle class; NotFoundError lists the known classes."""
    try:
        return VEHICLE_PARAMS[vehicle_class]
    except KeyError:
        raise NotFoundError(
            f"no vehicle model for vehicle_class {vehicle_class!r}; known: {sorted(VEHICLE_PARAMS)}"
        ) from None


def physics_signature(agent: AgentSpec) -> dict[str, object]:
    """The spec fields that change the teacher's physics; a trained model serves every agent
    with the same signature (its own speed, grade limit and classes apply)."""
    return {
        k: getattr(agent, k)
        for k in ("vehicle_class", "mass_kg", "rolling_factor", "traction_factor", "clearance_m", "power_w")
    }


def _check_vehicle(spec: AgentSpec) -> None:
    """Unknown vehicle classes fail when an agent is loaded, not at query time."""
    vehicle_params(spec.vehicle_class)


def load_agent_file(path: str | Path) -> dict[str, AgentSpec]:
    """Agents defined in a user TOML file (one table per agent)."""
    return read_agent_file(path, check=_check_vehicle)


def _shipped() -> dict[str, AgentSpec]:
    return shipped_agents(check=_check_vehicle)


def load_catalog(extra_files: Iterable[str | Path] = ()) -> dict[str, AgentSpec]:
    """The shipped agents plus those of ``extra_files``; a name defined twice is an error."""
    catalog = _shipped()
    for f in extra_files:
        for name, spec in load_agent_file(f).items():
            if name in catalog:
                raise InputError(
                    f"agent {name!r} in {f} is already defined (shipped or in an earlier file); "
                    "give it another name"
                )
            catalog[name] = spec
    return catalog


def agent_names(extra_files: Iterable[str | Path] = ()) -> list[str]:
    """Names of all known agents, sorted."""
    return sorted(load_catalog(extra_files))


def get_agent(name: str, extra_files: Iterable[str | Path] = ()) -> AgentSpec:
    """The agent called ``name``; NotFoundError lists the known names."""
    catalog = load_catalog(extra_files)
    try:
        return catalog[name]
    except KeyError:
        raise NotFoundError(f"unknown agent {name!r}; known agents: {sorted(catalog)}") from None
