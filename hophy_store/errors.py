"""One error hierarchy for HOPHY.  Each class also inherits a builtin so callers can catch
``ValueError`` / ``OSError`` / ``KeyError`` as usual."""

from __future__ import annotations


class HophyError(Exception):
    """Base class of every error HOPHY raises on purpose."""


class InputError(HophyError, ValueError):
    """Bad user input: a raster, a parameter, a coordinate.  The message names the fix."""


class RasterError(InputError):
    """A raster file that is missing, unreadable, unusable or inconsistent with its pair."""


class StoreError(HophyError, OSError):
    """A store file that cannot be opened, created or written."""


class SchemaVersionError(StoreError):
    """The store was written by another schema version than this library reads."""


class ReadOnlyError(StoreError):
    """A write was attempted on a store opened read-only, or a statement that is not a query."""


class NotFoundError(HophyError, KeyError):
    """A named thing (map, agent, hyperedge) does not exist."""

    def __str__(self) -> str:  # KeyError quotes its argument; we want the plain message
        return str(self.args[0]) if self.args else ""
