"""Agent catalog: shipped agents, user TOML files, and clear errors on bad input."""

from __future__ import annotations

import pytest

from hophy_store.agentspec import AgentSpec
from hophy_store.errors import InputError, NotFoundError

from agents.vehicles import (
    RAIN_FRICTION_REDUCTION,
    agent_names,
    get_agent,
    load_agent_file,
    rain_friction_factor,
    vehicle_params,
)


def test_shipped_agents_are_heterogeneous() -> None:
    jackal, warthog = get_agent("jackal"), get_agent("warthog")
    assert isinstance(jackal, AgentSpec)
    assert (jackal.vehicle_class, jackal.target_speed_mps, jackal.max_grade_pct) == ("wheeled", 1.0, 35.0)
    assert "water_snow" not in jackal.allowed_classes
    assert warthog.vehicle_class == "tracked"
    assert warthog.target_speed_mps != jackal.target_speed_mps
    assert warthog.max_grade_pct > jackal.max_grade_pct
    assert warthog.mass_kg > 10 * jackal.mass_kg
    assert warthog.traction_factor > jackal.traction_factor
    assert {"jackal", "warthog"} <= set(agent_names())


def test_unknown_agent_lists_known_names() -> None:
    with pytest.raises(NotFoundError, match="jackal") as exc:
        get_agent("nosuchbot")
    assert isinstance(exc.value, KeyError)
    assert "nosuchbot" in str(exc.value)


def _write(tmp_path, text: str):
    p = tmp_path / "agents.toml"
    p.write_text(text)
    return p


def test_user_agent_from_toml(tmp_path) -> None:
    p = _write(tmp_path, '[scout]\nvehicle_class = "wheeled"\nmax_grade_pct = 25.0\ntarget_speed_mps = 0.8\n')
    spec = get_agent("scout", extra_files=[p])
    assert spec.max_grade_pct == 25.0 and spec.target_speed_mps == 0.8
    assert "scout" in agent_names([p])
    assert set(load_agent_file(p)) == {"scout"}


@pytest.mark.parametrize(
    "body, match",
    [
        ("target_speed_mps = -1.0", "target_speed_mps must be positive"),
        ("max_grade_pct = 0.0", r"max_grade_pct must be in \(0, 100\]"),
        ("max_grade_pct = 120.0", r"max_grade_pct must be in \(0, 100\]"),
        ('vehicle_class = "hover"', "no vehicle model for vehicle_class 'hover'"),
        ('allowed_classes = ["lava"]', "unknown land-cover classes"),
        ("wheel_count = 4", "unknown agent fields"),
    ],
)
def test_bad_agent_file_is_a_clear_error(tmp_path, body: str, match: str) -> None:
    p = _write(tmp_path, f"[bad]\n{body}\n")
    with pytest.raises((InputError, NotFoundError), match=match):
        get_agent("bad", extra_files=[p])


def test_duplicate_and_unreadable_files(tmp_path) -> None:
    p = _write(tmp_path, "[jackal]\nmax_grade_pct = 30.0\n")
    with pytest.raises(InputError, match="already defined"):
        get_agent("jackal", extra_files=[p])
    with pytest.raises(InputError, match="cannot read agent file"):
        get_agent("jackal", extra_files=[tmp_path / "missing.toml"])
    broken = tmp_path / "broken.toml"
    broken.write_text("[x\n")
    with pytest.raises(InputError, match="not valid TOML"):
        get_agent("x", extra_files=[broken])


def test_rain_friction_table_matches_the_paper() -> None:
    import numpy as np

    assert RAIN_FRICTION_REDUCTION["wetland"] == (0.20, 0.30)
    lc = np.arange(0, 9, dtype=np.uint8)
    light, medium = rain_friction_factor(lc, "light"), rain_friction_factor(lc, "medium")
    assert np.all(rain_friction_factor(lc, "dry") == 1.0)
    assert np.all(medium <= light) and np.all(light <= 1.0)
    np.testing.assert_allclose(light[1], 0.92, rtol=1e-6)  # forest
    np.testing.assert_allclose(medium[3], 0.75, rtol=1e-6)  # herbaceous
    assert light[8] == medium[8] == 1.0  # water/snow unchanged
    with pytest.raises(InputError, match="weather level .hail. is not one of"):
        rain_friction_factor(lc, "hail")
    with pytest.raises(NotFoundError):
        vehicle_params("hover")
