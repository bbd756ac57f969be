"""What every ``hophy`` command shares: output, progress logging and error handling."""

from __future__ import annotations

import json
import sys
from typing import Any, Callable

import click

from hophy_store.errors import HophyError

__all__ = ["HophyGroup", "emit", "json_default", "log"]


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


def log(quiet: bool) -> Callable[[str], None]:
    """A progress logger to stderr (silent when ``quiet``)."""
    return (lambda _m: None) if quiet else (lambda m: click.echo(m, err=True))


class HophyGroup(click.Group):
    """Turns HOPHY's own errors into one clear line and exit code 2, not a traceback."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except HophyError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)
