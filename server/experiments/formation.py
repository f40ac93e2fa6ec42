"""``tvf bench formation`` with the service's planner: :mod:`reproductions.formation` with ``planned_hook``
bound to :func:`server.sim_hooks.planned_hook` (GPMP2 + formation factor for the planned cases ``ch5_gp_case1..3``).

Every other name is the reproduction's (re-exported); :data:`server.commands.bench.SUITES` runs this module's
:func:`bench`.
"""
from __future__ import annotations

from functools import partial

from reproductions import formation as _impl
from reproductions.formation import *  # noqa: F401,F403
from server.sim_hooks import planned_hook

__all__ = [*_impl.__all__, "planned_hook"]

build_run = partial(_impl.build_run, planned_hook=planned_hook)
""":func:`reproductions.formation.build_run` planning with the service."""
run_scenario = partial(_impl.run_scenario, planned_hook=planned_hook)
""":func:`reproductions.formation.run_scenario` planning with the service."""
bench = partial(_impl.bench, planned_hook=planned_hook)
""":func:`reproductions.formation.bench` planning with the service (``tvf bench formation``)."""


def __getattr__(name: str):
    return getattr(_impl, name)
