"""``tvf bench refine`` with the service's planner: :mod:`reproductions.refine` with ``plan_scenario`` bound to
:func:`server.planning.plan_scenario` (imported on first use).

Every other name is the reproduction's (re-exported); :data:`server.commands.bench.SUITES` runs this module's
:func:`bench`.
"""
from __future__ import annotations

from functools import partial

from reproductions import refine as _impl
from reproductions.refine import *  # noqa: F401,F403

from server.sim_hooks import plan_scenario  # noqa: E402  (the service's planner, lazily)

__all__ = list(_impl.__all__)


prepare_case = partial(_impl.prepare_case, plan_scenario=plan_scenario)
""":func:`reproductions.refine.prepare_case` planning with the service."""
run_suite = partial(_impl.run_suite, plan_scenario=plan_scenario)
""":func:`reproductions.refine.run_suite` planning with the service."""
bench = partial(_impl.bench, plan_scenario=plan_scenario)
""":func:`reproductions.refine.bench` planning with the service (``tvf bench refine``)."""


def __getattr__(name: str):
    return getattr(_impl, name)
