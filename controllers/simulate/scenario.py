"""The scenario adapter: :func:`simulation_from_scenario` builds a :class:`Simulation` for a
:class:`maps.scenario.Scenario` (agents, topology, offsets, reference, parameters)."""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..errors import ControllerValueError
from ..graph import CommGraph
from ..models import AgentConfig, Disturbance
from ..reference import PointReference, WaypointReference, reference_from_dict
from ..sliding_mode import ControllerConfig, make_controller
from .config import SimConfig, Team
from .loop import Simulation

__all__ = ["simulation_from_scenario"]


def simulation_from_scenario(scenario, controller: "str | ControllerConfig" = "tsmc", *, seed: int | None = None,
                             sim_overrides: Mapping | None = None, controller_overrides: Mapping | None = None,
                             disturbance: Disturbance | None = None, avoidance=None, lidar=None,
                             reference_speed: float | None = None, formation=None,
                             sim_config: SimConfig | None = None) -> Simulation:
    """A :class:`Simulation` for a :class:`maps.scenario.Scenario`.

    * agents from the scenario's team (file order);
    * topology: the explicit mapping, or ``auto`` = complete graph (everyone
      receives everyone) with the listed pinned agents, or every agent pinned
      when none are listed;
    * offsets: the scenario's formation (agents outside ``members`` get 0);
    * reference: the scenario's ``reference``; else a waypoint path from the
      formation centre at the start through the team ``goals`` at
      ``reference_speed`` (default 0.8 × the slowest 2WMR's v_max, 0.5 m/s for
      quadrotors only); else agents with their own ``goals`` track them;
      else the start centroid (hold position);
    * parameters: the ``controller`` and ``sim`` sections (unknown names raise),
      then ``controller_overrides`` / ``sim_overrides`` (and ``seed``); or the typed
      configs composed already (``server.compose.compose``): ``controller`` a
      :class:`ControllerConfig` and ``sim_config`` a :class:`SimConfig`, used as
      given (the sections are not read again; overrides belong in the composition,
      and giving them too is an error);
    * ``formation``: a formation hook (module docstring), e.g. from
      :func:`controllers.formation_loop.formation_hook_from_scenario`; it then
      supplies offsets, topology and reference, and per-agent goals are not used.
    """
    agents = tuple(AgentConfig.from_spec(a) for a in scenario.agents)
    ids = tuple(a.id for a in agents)
    topo = scenario.topology
    pinned = tuple(scenario.pinned)
    if isinstance(topo, Mapping):
        graph = CommGraph.from_neighbours(ids, topo, pinned)
    else:
        graph = CommGraph.complete(ids, pinned if pinned else None)
    offsets = np.zeros((len(ids), 2))
    if scenario.formation is not None:
        for i, aid in enumerate(ids):
            if aid in scenario.formation.offsets:
                offsets[i] = scenario.formation.offsets[aid]
    goals = ()
    starts = np.array([a.start[:2] for a in agents])
    if scenario.reference is not None:
        reference = reference_from_dict(dict(scenario.reference))
    elif scenario.goals:
        centre = (starts - offsets).mean(axis=0)
        pts = np.vstack([centre] + [np.asarray(g) for g in scenario.goals])
        if reference_speed is None:
            vg = [a.v_max for a in agents if a.is_ground]
            reference_speed = 0.8 * min(vg) if vg else 0.5
        reference = WaypointReference(points=pts, speed=reference_speed)
    elif any(len(a.goals) for a in scenario.agents) and formation is None:
        reference = PointReference(point=starts.mean(axis=0))
        goals = tuple(tuple(a.goals) for a in scenario.agents)
        b = np.array(graph.pinning, dtype=float)
        b[[i for i, a in enumerate(scenario.agents) if len(a.goals)]] = 1.0
        graph = CommGraph(ids=ids, adjacency=graph.adjacency, pinning=b)
    else:
        reference = PointReference(point=(starts - offsets).mean(axis=0))
    if isinstance(controller, ControllerConfig):
        if controller_overrides:
            raise ControllerValueError("controller_overrides with a built ControllerConfig: compose the overrides "
                                       "into it (server.compose.compose(controller_overrides=...))")
        ctrl = controller
    else:
        ctrl_over = dict(scenario.section("controller"))
        ctrl_over.update(controller_overrides or {})
        ctrl = make_controller(controller, ctrl_over)
    if sim_config is not None:
        if not isinstance(sim_config, SimConfig):
            raise ControllerValueError(f"sim_config must be a SimConfig, got {type(sim_config).__name__}")
        if sim_overrides or seed is not None:
            raise ControllerValueError("sim_overrides / seed with a built sim_config: compose them into it "
                                       "(server.compose.compose(sim_overrides=...))")
        config = sim_config
    else:
        base = {} if seed is None else {"seed": seed}
        sim_over = dict(scenario.section("sim"))
        sim_over.update(sim_overrides or {})
        if seed is not None:
            sim_over["seed"] = seed
        config = SimConfig.from_overrides(sim_over, **base)
    team = Team(agents=agents, graph=graph, offsets=offsets, goals=goals)
    return Simulation(team, ctrl, reference, world=scenario.world, config=config, disturbance=disturbance,
                      avoidance=avoidance, lidar=lidar, formation=formation, moving=getattr(scenario, "moving", ()))
