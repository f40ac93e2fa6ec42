"""The progress hook of a reproduction suite: ``progress(label, fraction)``, ``fraction`` of the whole suite.

A suite reports through the caller's hook (``tvf bench`` passes a bar or plain lines on stderr, see
:mod:`server.commands.progress`) and is silent without one.  A suite calls it with ``fraction`` 1.0 at its end.
"""
from __future__ import annotations

__all__ = ["quiet", "suite_hook"]


def quiet(label: str, fraction: float) -> None:
    """The hook of a suite run without one: no output."""


def suite_hook(progress):
    """``progress`` when given, else :func:`quiet`."""
    return progress if progress is not None else quiet
