"""Tracker clients (``tvf track``): one robot following its role on Zenoh.

* :mod:`.core` — :class:`Tracker`, :class:`TrackerConfig`: the composition of the parts below (control loop,
  modes, faults, publishing);
* :mod:`.link` — the Zenoh side of a tracker (session, subscriptions, cache queryables, publications, teardown);
* :mod:`.view` — pure view building: received roles / trajectories / neighbour states → what the controller sees;
* :mod:`.control` — pure control: the TSMC laws, the LiDAR APF call, braking, quadrotor height;
* :mod:`.accounting` — run log samples, events, counters, the run log document;
* :mod:`.plan` — :class:`PlanTrack`: a published trajectory as a per-step reference;
* :mod:`.formation` — roles → slots, follower topology, time-varying formation shape;
* :mod:`.plant` — state sources: built-in simulated unicycle / quadrotor, Zenoh odometry;
* :mod:`.clock` — :class:`TeamClock` (epoch + time scale shared by every process of a run);
* :mod:`.host` — several trackers in one process (load tests, ``python -m server.tracker.host``).

Role reassignment when an agent disappears lives in :mod:`server.role_manager`.
"""
from .clock import TeamClock
from .core import MODES, Tracker, TrackerConfig, TrackerError, View
from .formation import ShapeTransform, role_slots, topology_for
from .plan import PlanTrack
from .plant import RobotSample, SimulatedQuadrotor, SimulatedUnicycle, StateSource, ZenohOdometrySource

__all__ = ["TeamClock", "Tracker", "TrackerConfig", "TrackerError", "View", "MODES", "ShapeTransform", "role_slots",
           "topology_for", "PlanTrack", "RobotSample", "SimulatedQuadrotor", "SimulatedUnicycle", "StateSource",
           "ZenohOdometrySource"]
