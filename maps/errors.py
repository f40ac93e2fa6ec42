"""Exceptions of the maps layer.

One base (`MapError`) and specific subclasses that also inherit the matching
built-in, so callers may catch either.  Messages say what is wrong and how
to fix it.
"""
from __future__ import annotations


class MapError(Exception):
    """Base of every error raised by :mod:`maps`."""


class MapValueError(MapError, ValueError):
    """A value (number, array, option) is out of range or malformed."""


class MapFileNotFoundError(MapError, FileNotFoundError):
    """A map or scenario file (or a bundled name) does not exist."""


class MapFormatError(MapError, ValueError):
    """A file exists but its content does not follow the expected format."""


class ScenarioError(MapError, ValueError):
    """A scenario file is invalid; the message names file, field path and expectation."""

    def __init__(self, message: str, *, source: str = "<scenario>", path: str = ""):
        self.source = source
        self.path = path
        where = f"{source}: {path}: " if path else f"{source}: "
        super().__init__(where + message)


class CollisionError(ScenarioError):
    """A start or goal lies inside (or too close to) an obstacle."""


class MapPathForbiddenError(MapError, PermissionError):
    """A map file lies outside the folders it is confined to, or is not a regular file (FIFO, device, link out)."""
