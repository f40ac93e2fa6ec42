"""Planner output wired into the simulator: the formation hooks of planned scenarios (server composition).

:func:`planned_hook` plans a scenario's leader slots with the service's planning step
(:func:`server.planning.plan_scenario`: GPMP2 + formation factor, roles by E-CARGO) and wraps the trajectories in
:class:`controllers.formation_loop.PlannedLeadersFormation`.  ``tvf sim`` (planned formation scenarios),
``tvf bench formation`` (:mod:`server.experiments.formation`) and ``tvf bench e2e`` use it.
"""
from __future__ import annotations

import time

import numpy as np

from controllers.formation_loop import PlannedLeadersFormation

__all__ = ["planned_hook", "plan_scenario"]


def plan_scenario(scenario, **kwargs):
    """:func:`server.planning.plan_scenario`, imported on first use (the planner loads only when planning): what
    the service-bound reproductions (:mod:`server.experiments.refine`, :mod:`server.experiments.replan`) pass in."""
    from server.planning import plan_scenario as plan

    return plan(scenario, **kwargs)


def planned_hook(sc, planner_overrides=None):
    """``(PlannedLeadersFormation, info)``: plan the scenario's leader slots (GPMP2 + formation factor, roles by
    E-CARGO) and wrap the trajectories in the hook (:mod:`reproductions.formation` module docstring)."""
    t0 = time.perf_counter()
    out = plan_scenario(sc, overrides=planner_overrides)
    plan_time = time.perf_counter() - t0
    ids = sc.ids
    setup = out.setup
    offsets = np.array([setup.offsets[a] for a in ids], dtype=float)
    lead = [ids.index(a) for a in setup.leaders]
    trajs = {ids.index(a): out.result.trajectories[a] for a in setup.leaders}
    starts = np.array([a.start[:2] for a in sc.agents], dtype=float)
    d = np.asarray(sc.goals[0], dtype=float) - starts.mean(axis=0)
    forward = d / max(float(np.hypot(*d)), 1e-9)
    shape_leaders = (lead[0], lead[1]) if len(lead) >= 2 else None
    hook = PlannedLeadersFormation(offsets, trajs, shape_leaders=shape_leaders, forward=forward)
    info = {"plan_status": str(out.result.status), "plan_time_s": round(plan_time, 3),
            "plan_min_clearance_m": None if out.result.min_clearance_m is None else round(float(out.result.min_clearance_m), 4),
            "roles": dict(setup.roles)}
    return hook, info
