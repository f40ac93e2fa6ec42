"""Fixed-step closed-loop simulator for heterogeneous teams (quadrotors + 2WMRs).

One :class:`Simulation` advances every agent at once with array operations
(no per-agent objects in the loop).  Per control step ``t_k = k dt``:

0. optional formation hook (below): new offsets, graph, reference rows,
   quadrotor heights for this step (LiDAR cloud on every new scan);
1. every agent's *communicated* state (formation point p, velocity v,
   θ-equivalent and θ̇) is assembled into ``(n, 2)`` arrays.  A quadrotor's
   formation point is its horizontal position; a 2WMR's is its hand point
   under SMC (the controlled point) and its centre under TSMC.  Neighbours'
   θ̇ and a 2WMR's velocity come from the previous step's commands (one
   control period of communication delay, which also avoids an algebraic
   loop).  2WMR θ-equivalents are dropped (see :mod:`controllers.sliding_mode`),
   or with ``ground_acceleration`` carry the centripetal acceleration ``v·ω/g``;
2. local errors ``e = M (x - δ) - b x_VL`` for position, velocity and θ;
3. the quadrotor law (both axes, all quadrotors) and the 2WMR law;
4. optional avoidance hook ``(Δv, Δω)`` for the 2WMRs (added before the plant
   saturates), fed with LiDAR scans re-cast every ``scan_period`` (with
   ``lidar_ignores_team`` the returns off teammates' bodies dropped);
5. the plants: exact ZOH for the quadrotor axes (with disturbance), altitude
   PID, exact unicycle arcs with saturation (NaN commands raise);
6. recording (every ``record_every`` steps), then the stop tests at
   ``t_{k+1}``: collision (agent–obstacle by the world's signed distance
   minus the body radius; agent–agent by body radii, quadrotors only against
   quadrotors within ``z_separation``), goal (reference at rest and every
   agent within ``goal_tolerance`` of its target for ``goal_hold``), stuck
   (distance to target not improved by ``stuck_threshold`` within
   ``stuck_window``), timeout.  The obstacle clearance is exact (all
   primitives in one vectorised evaluation) and skipped on steps where no
   body can have reached an obstacle or a new minimum clearance.

The virtual leader is sampled over the whole horizon before the loop (it does
not depend on the state; a formation hook may replace it step by step), as
are the disturbances, so a run is deterministic for a given seed.  A
heading-aware reference (``sample_heading``, e.g. a refined unicycle
trajectory) is sampled the same way and its ``θ_d, ω_d`` go to every 2WMR's
TSMC (the heading of a translating formation is the leader's); not with
per-agent goals or a formation hook, whose rows are not the reference's.

Avoidance protocol (the APF module implements it)::

    scan_period: float   # [s] period of new LiDAR scans (0.2 at 5 Hz); 0 -> every step
    needs_scan: bool     # True -> ranges (N_ground, 360) from maps.raycast are supplied
    def reset(self, n: int) -> None
    def __call__(self, t, poses (N,3), v (N,), goals (N,2), ranges (N,360) | None) -> (dv (N,), dw (N,))

``goals`` are the 2WMRs' current desired points (their target, or the
neighbours' consensus point when following a formation).

Formation protocol (time-varying formations; :mod:`controllers.formation_loop`
implements it)::

    needs_points: bool   # True -> the merged world-frame LiDAR cloud of the 2WMRs is passed on every new scan
    scan_period: float   # [s] scan period when no avoidance hook schedules scans (0.2 at 5 Hz)
    def reset(self, sim) -> None     # start of a run (sim.team, sim.world, sim.config, sim.reference, sim.times)
    def __call__(self, t, positions (n,2), headings (n,), points (K,2) | None) -> FormationUpdate | None

It is called at the start of every control step, before the local errors,
with the formation points and 2WMR headings (0 for quadrotors) in the team's
order; ``points`` is None between scans (one scan serves both hooks).  A
returned :class:`FormationUpdate` swaps, from this step on, the desired
offsets (and their rates, the velocity feed-forward), the communication
graph (``M``, ``b`` and the gains are precomputed once per distinct graph and
switched, not rebuilt), the reference (one shared virtual leader or one row
per agent, e.g. leaders pinned to their own planned trajectories) and the
quadrotors' commanded heights; ``done`` (every formation goal reached) makes
the goal test ignore the precomputed reference's rest time: the run stops
once every agent is within ``goal_tolerance`` of its target (for
``goal_hold``); ``impassable`` held for ``impassable_hold`` ends the run with
status ``impassable``.  The recording then holds the offsets, graph and
reference of every sample, so local errors and targets are those the loop
used.

Package layout: :mod:`.config` (:class:`SimConfig`, :class:`Team`, :class:`FormationUpdate`),
:mod:`.loop` (:class:`Simulation`, the step; :func:`simulate`), :mod:`.stops` (stop tests and collision
bookkeeping), :mod:`.recorder` (recording, the derived arrays and the result), :mod:`.sensing` (obstacle
clearance, LiDAR scheduling), :mod:`.hooks` (formation and avoidance hook calls), :mod:`.result`
(:class:`SimResult` and its JSON) and :mod:`.scenario` (:func:`simulation_from_scenario`).
"""
from __future__ import annotations

from .config import FormationUpdate, SimConfig, Team
from .loop import Simulation, StepConstants, simulate  # noqa: F401
from .result import STATUSES, SimResult
from .scenario import simulation_from_scenario
from .sensing import Clearance, _Clearance  # noqa: F401  (tests use _Clearance)

__all__ = ["SimConfig", "Team", "Simulation", "SimResult", "FormationUpdate", "simulate", "simulation_from_scenario",
           "STATUSES"]
