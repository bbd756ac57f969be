"""Output helpers shared by the ``hophy`` command modules."""

from __future__ import annotations

import json
import sys
from typing import Any, Callable

import click


def json_default(o: Any) -> Any:
    """JSON for numpy scalars and bytes; ``str`` for anything else."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, (bytes, bytearray)):
        return o.hex()
    return str(o)


def emit(obj: dict[str, Any], as_json: bool, text: Callable[[dict[str, Any]], str]) -> None:
    """Print ``obj`` as one JSON line or as ``text(obj)``, and flush (parents read lines)."""
    click.echo(json.dumps(obj, default=json_default) if as_json else text(obj))
    sys.stdout.flush()
