"""Weather levels and how rain scales friction per land-cover class (the paper's table).

Rain lowers the friction (traction) available on each class by a fraction; the store keeps
the resulting multiplier per GSNode as ``gsnodes.friction_factor = 1 - reduction`` (1.0 dry).
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .terrain import CLASS_CODE, HOPHY_CLASSES

#: Weather levels in code order; change sets carry the code (0 dry, 1 light, 2 medium).
WEATHER_LEVELS: tuple[str, ...] = ("dry", "light", "medium")
WEATHER_CODE: dict[str, int] = {name: i for i, name in enumerate(WEATHER_LEVELS)}

#: Fraction of friction lost under (light, medium) rain, by HOPHY class name.
RAIN_FRICTION_REDUCTION: dict[str, tuple[float, float]] = {
    "forest": (0.08, 0.15),
    "shrub": (0.10, 0.20),
    "herbaceous": (0.15, 0.25),
    "wetland": (0.20, 0.30),
    "cropland": (0.12, 0.22),
    "barren": (0.05, 0.10),
    "developed": (0.03, 0.06),
    "water_snow": (0.0, 0.0),
}


def check_level(level: str, *, allow_dry: bool = False) -> str:
    """Return ``level`` if it names a weather level; raise ``InputError`` naming the choices."""
    choices = WEATHER_LEVELS if allow_dry else WEATHER_LEVELS[1:]
    if not isinstance(level, str) or level not in choices:
        hint = "" if allow_dry else "; to go back to dry use Clear('rain')"
        raise InputError(f"weather level {level!r} is not one of {list(choices)}{hint}")
    return level


def friction_table() -> np.ndarray:
    """float64 (3, 9): friction factor by weather code and class code (column 0: invalid, 1.0)."""
    table = np.ones((len(WEATHER_LEVELS), len(HOPHY_CLASSES) + 1), dtype=np.float64)
    for name, (light, medium) in RAIN_FRICTION_REDUCTION.items():
        code = CLASS_CODE[name]
        table[WEATHER_CODE["light"], code] = 1.0 - light
        table[WEATHER_CODE["medium"], code] = 1.0 - medium
    return table


_TABLE = friction_table()


def friction_factor(landcover: np.ndarray, weather_code: np.ndarray | int) -> np.ndarray:
    """Friction multiplier (float64) for class codes ``landcover`` under ``weather_code``.

    Both broadcast; codes outside 0..8 / 0..2 raise ``InputError``.
    """
    lc = np.asarray(landcover, dtype=np.int64)
    wc = np.asarray(weather_code, dtype=np.int64)
    if lc.size and (lc.min() < 0 or lc.max() > len(HOPHY_CLASSES)):
        raise InputError(f"land-cover codes must be 0..{len(HOPHY_CLASSES)}, got {lc.min()}..{lc.max()}")
    if wc.size and (wc.min() < 0 or wc.max() >= len(WEATHER_LEVELS)):
        raise InputError(f"weather codes must be 0..{len(WEATHER_LEVELS) - 1}, got {wc}")
    return _TABLE[wc, lc]
