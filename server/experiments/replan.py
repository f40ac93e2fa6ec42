"""``tvf bench replan`` with the service's planner: :mod:`reproductions.replan` with ``plan_scenario`` bound to
:func:`server.planning.plan_scenario` (imported on first use).

Every other name is the reproduction's (re-exported); :data:`server.commands.bench.SUITES` runs this module's
:func:`bench`, ``tvf sim`` and ``tvf bench e2e`` its :func:`replanning_hook`.
"""
from __future__ import annotations

from functools import partial

from reproductions import replan as _impl
from reproductions.replan import *  # noqa: F401,F403

from server.sim_hooks import plan_scenario  # noqa: E402  (the service's planner, lazily)

__all__ = list(_impl.__all__)


replanning_hook = partial(_impl.replanning_hook, plan_scenario=plan_scenario)
""":func:`reproductions.replan.replanning_hook` planning with the service."""
run_case = partial(_impl.run_case, plan_scenario=plan_scenario)
""":func:`reproductions.replan.run_case` planning with the service."""
bench = partial(_impl.bench, plan_scenario=plan_scenario)
""":func:`reproductions.replan.bench` planning with the service (``tvf bench replan``)."""


def __getattr__(name: str):
    return getattr(_impl, name)
