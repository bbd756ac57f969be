"""Reading GeoJSON files (lon/lat), with errors that name the file and what it should hold."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from .errors import InputError

__all__ = ["read_geojson_file"]


def read_geojson_file(path: str | os.PathLike, what: str, expected: str) -> Any:
    """The parsed JSON of the GeoJSON file ``path``; ``InputError`` naming ``what`` (e.g.
    "area file") and the ``expected`` content (e.g. "a GeoJSON file in lon/lat") when the
    file is missing or is not JSON."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} {path} does not exist; give {expected}")
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{what} {path} is not GeoJSON: {exc}") from None
