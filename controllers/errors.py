"""Exceptions of the controllers layer.

One base (:class:`ControllerError`) and specific subclasses that also inherit
the matching built-in, so callers may catch either.  Messages say what is
wrong and how to fix it.
"""
from __future__ import annotations

__all__ = ["ControllerError", "ControllerValueError", "GraphError", "InvalidCommandError", "ReferenceValueError"]


class ControllerError(Exception):
    """Base of every error raised by :mod:`controllers`."""


class ControllerValueError(ControllerError, ValueError):
    """A parameter, state or option is out of range or malformed."""


class GraphError(ControllerValueError):
    """A communication graph is invalid (shape, weights, or no spanning tree rooted at the virtual leader)."""

    def __init__(self, message: str, *, unreachable: tuple = ()):
        self.unreachable = tuple(unreachable)
        super().__init__(message)


class InvalidCommandError(ControllerValueError):
    """A plant received a NaN / infinite command (a controller bug or an invalid input state)."""


class ReferenceValueError(ControllerValueError):
    """A reference (virtual-leader trajectory) definition is invalid."""
