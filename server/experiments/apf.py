"""Moved to :mod:`reproductions.apf` (issue 12: the reproductions behind ``tvf bench`` are an installed package
that does not depend on the service layer).  This old import path re-exports every name of it."""
from __future__ import annotations

from reproductions import apf as _impl
from reproductions.apf import *  # noqa: F401,F403

__all__ = list(getattr(_impl, "__all__", ()))


def __getattr__(name: str):
    return getattr(_impl, name)
