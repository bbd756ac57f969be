"""Agent specifications as plain data, and the agent catalog files they are read from.

The store keeps one row per agent (``agents`` table) and one agent-feasibility hyperedge per
agent; the vehicle model that turns a spec into costs lives in ``agents``.  Keeping the spec
here, as data, lets the store build memberships without importing any vehicle code.

A catalog is a TOML file with one table per agent, keys = ``AgentSpec`` field names::

    [mybot]
    vehicle_class = "wheeled"
    max_grade_pct = 30.0
    target_speed_mps = 0.8

The shipped one is ``hophy_store/catalog/agents.toml`` (:func:`shipped_agents`).
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Callable, Mapping

from .errors import InputError
from .terrain import HOPHY_CLASSES, CLASS_CODE

__all__ = ["AgentSpec", "SHIPPED_CATALOG", "parse_agents", "read_agent_file", "shipped_agents"]

#: Where the shipped catalog lives, as named in error messages.
SHIPPED_CATALOG = "hophy_store/catalog/agents.toml"


@dataclass(frozen=True)
class AgentSpec:
    """A ground vehicle's limits and nominal parameters.

    ``allowed_classes`` are HOPHY class names the vehicle may enter; grades above
    ``max_grade_pct`` (signed, along a move) are infeasible.
    """

    name: str
    vehicle_class: str = "wheeled"
    max_grade_pct: float = 35.0
    target_speed_mps: float = 1.0
    mass_kg: float = 17.0
    allowed_classes: tuple[str, ...] = tuple(c for c in HOPHY_CLASSES if c != "water_snow")
    #: Rolling-resistance multiplier relative to a small wheeled robot (tracks < 1 on soft ground).
    rolling_factor: float = 1.0
    #: Traction coefficient multiplier (tracks grip better than wheels).
    traction_factor: float = 1.0
    #: Ground clearance; roughness comparable to it raises risk and lowers speed.
    clearance_m: float = 0.13
    #: Continuous drive power available.
    power_w: float = 500.0
    description: str = ""

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").replace("-", "").isalnum():
            raise InputError(
                f"agent name {self.name!r} must be non-empty letters, digits, '-' or '_'"
            )
        if not (0.0 < self.max_grade_pct <= 100.0):
            raise InputError(
                f"agent {self.name!r}: max_grade_pct must be in (0, 100], got {self.max_grade_pct}"
            )
        if not (self.target_speed_mps > 0.0):
            raise InputError(
                f"agent {self.name!r}: target_speed_mps must be positive, got {self.target_speed_mps}"
            )
        for pos_field in ("mass_kg", "rolling_factor", "traction_factor", "clearance_m", "power_w"):
            if not (getattr(self, pos_field) > 0.0):
                raise InputError(
                    f"agent {self.name!r}: {pos_field} must be positive, got {getattr(self, pos_field)}"
                )
        unknown = [c for c in self.allowed_classes if c not in CLASS_CODE]
        if unknown:
            raise InputError(
                f"agent {self.name!r}: unknown land-cover classes {unknown}; "
                f"use names from {list(HOPHY_CLASSES)}"
            )
        object.__setattr__(self, "allowed_classes", tuple(self.allowed_classes))

    @property
    def allowed_codes(self) -> tuple[int, ...]:
        return tuple(CLASS_CODE[c] for c in self.allowed_classes)

    def to_row(self) -> dict[str, object]:
        row = {f.name: getattr(self, f.name) for f in fields(self)}
        row["allowed_classes"] = list(self.allowed_classes)
        return row

    @classmethod
    def from_row(cls, row: dict[str, object]) -> "AgentSpec":
        known = {f.name for f in fields(cls)}
        extra = sorted(set(row) - known)
        if extra:
            raise InputError(f"unknown agent fields {extra}; known: {sorted(known)}")
        kw = dict(row)
        if "allowed_classes" in kw:
            kw["allowed_classes"] = tuple(kw["allowed_classes"])  # type: ignore[arg-type]
        return cls(**kw)  # type: ignore[arg-type]


#: A check run on each parsed spec (e.g. that its vehicle class has a vehicle model); it
#: raises to reject the spec.
SpecCheck = Callable[[AgentSpec], None]


def parse_agents(doc: Mapping[str, object], origin: str,
                 check: SpecCheck | None = None) -> dict[str, AgentSpec]:
    """The agents of a parsed catalog document (one table per agent), in file order.

    ``origin`` names the file in error messages; ``check`` runs on each spec as it is read.
    """
    out: dict[str, AgentSpec] = {}
    for name, table in doc.items():
        if not isinstance(table, dict):
            raise InputError(
                f"{origin}: top-level key {name!r} must be a table [{name}] of agent fields"
            )
        if "name" in table and table["name"] != name:
            raise InputError(f"{origin}: table [{name}] has name = {table['name']!r}; drop it")
        row = dict(table, name=name)
        try:
            spec = AgentSpec.from_row(row)
        except InputError as exc:
            raise InputError(f"{origin}: {exc}") from None
        except TypeError as exc:  # wrong value types reach the dataclass comparisons
            raise InputError(f"{origin}: agent {name!r} has a field of the wrong type: {exc}") from None
        if check is not None:
            check(spec)
        out[name] = spec
    return out


def read_agent_file(path: str | os.PathLike[str],
                    check: SpecCheck | None = None) -> dict[str, AgentSpec]:
    """The agents of a catalog file; InputError if it cannot be read or is not valid TOML."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read agent file {p}: {exc.strerror or exc}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"agent file {p} is not valid TOML: {exc}") from None
    return parse_agents(doc, str(p), check)


def shipped_agents(check: SpecCheck | None = None) -> dict[str, AgentSpec]:
    """The shipped agent catalog (package data ``hophy_store.catalog/agents.toml``), by name."""
    text = resources.files("hophy_store.catalog").joinpath("agents.toml").read_text(encoding="utf-8")
    return parse_agents(tomllib.loads(text), SHIPPED_CATALOG, check)
