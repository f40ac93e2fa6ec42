"""tvf.controllers — agent models, communication graph, sliding-mode formation controllers, simulator.

Imports maps, numpy and scipy only (plotting lives in :mod:`controllers.plots`,
imported lazily by callers).  Main entry points:

* :class:`~controllers.simulate.Simulation` (or :func:`controllers.simulate.simulate`, not re-exported here so
  that ``import controllers.simulate`` keeps naming the module)
  for a :class:`~controllers.simulate.Team` (agents + :class:`~controllers.graph.CommGraph`
  + offsets) under :func:`~controllers.sliding_mode.make_controller` ``("smc" | "tsmc")``
  following a :class:`~controllers.reference.Reference`;
* :func:`~controllers.simulate.simulation_from_scenario` for a
  :class:`maps.scenario.Scenario`.
"""
from .errors import ControllerError, ControllerValueError, GraphError, InvalidCommandError, ReferenceValueError
from .graph import CommGraph, local_errors
from .metrics import Metrics
from .models import PRESETS, AgentConfig, AltitudePID, Disturbance, QuadrotorModel, SensorNoise
from .reference import (CircleReference, LineReference, PointReference, Reference, SpiralReference,
                        WaypointReference, reference_from_dict)
from .simulate import SimConfig, SimResult, Simulation, Team, simulation_from_scenario
from .sliding_mode import (ControllerConfig, GroundSMCParams, GroundTSMCParams, QuadSMCParams, QuadTSMCParams,
                           make_controller)

__all__ = [
    "ControllerError", "ControllerValueError", "GraphError", "InvalidCommandError", "ReferenceValueError",
    "CommGraph", "local_errors", "Metrics", "PRESETS", "AgentConfig", "AltitudePID", "Disturbance", "QuadrotorModel",
    "SensorNoise", "CircleReference", "LineReference", "PointReference", "Reference", "SpiralReference",
    "WaypointReference", "reference_from_dict", "SimConfig", "SimResult", "Simulation", "Team",
    "simulation_from_scenario", "ControllerConfig", "GroundSMCParams", "GroundTSMCParams", "QuadSMCParams",
    "QuadTSMCParams", "make_controller",
]
