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
"""
from __future__ import annotations

import json
import math
import time as _time
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from .errors import ControllerValueError, InvalidCommandError
from .graph import CommGraph
from .metrics import Metrics, convergence_time, path_lengths, rms_after, team_error
from .models import (AgentConfig, AltitudePID, Disturbance, QuadrotorModel, SensorNoise, altitude_step,
                     sample_disturbance, saturate_unicycle)
from .reference import (PointReference, WaypointReference, reference_duration, reference_from_dict, sample_heading,
                        sample_reference)
from .sliding_mode import ControllerConfig, ground_smc_complex, ground_tsmc_complex, make_controller, quad_smc, quad_tsmc

_add_reduce, _min_reduce, _dot = np.add.reduce, np.minimum.reduce, np.dot  # skip the ndarray-method wrappers

__all__ = ["SimConfig", "Team", "Simulation", "SimResult", "FormationUpdate", "simulate", "simulation_from_scenario",
           "STATUSES"]

STATUSES = ("goal", "timeout", "collision", "stuck", "impassable")


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Simulator settings."""

    dt: float = 0.01
    """[s] control and integration step (100 Hz)."""
    t_max: float = 100.0
    """[s] timeout."""
    record_every: int = 1
    """[steps] record one sample every this many steps (1 = all)."""
    stop_on_goal: bool = True
    """Stop when the reference is at rest and every agent holds its target."""
    goal_tolerance: float = 0.05
    """[m] distance of an agent's formation point to its target that counts as 'at goal'."""
    goal_hold: float = 0.0
    """[s] how long every agent must stay within goal_tolerance before the run stops on goal."""
    collision: str = "stop"
    """``stop`` (end the run, status collision), ``count`` (record and continue) or ``off``."""
    z_separation: float = 0.3
    """[m] quadrotors closer than this in height can collide with each other (2WMRs never with quadrotors)."""
    stuck_window: float = 0.0
    """[s] window of the stuck test (0 = off): no improvement of the distance to target within it -> 'stuck'."""
    stuck_threshold: float = 0.05
    """[m] improvement of the distance to target that resets the stuck timer."""
    convergence_tolerance: float = 0.1
    """[m] team formation error below which the run counts as converged (metrics)."""
    formation_point: str = "auto"
    """2WMR point used in the formation: ``auto`` (hand under SMC, centre under TSMC), ``hand`` or ``centre``."""
    seed: int = 0
    """Seed of the numpy Generator for gusts and sensor noise."""
    ground_acceleration: bool = False
    """Communicate each 2WMR's centripetal acceleration ``v·ω`` (over g, last command) as its θ-equivalent
    instead of dropping it, so that a 2WMR following neighbours on a curve gets their acceleration as
    feed-forward (the along-track part ``v̇`` is still dropped: for a kinematic unicycle it is an impulse
    train).  Off by default (SPEC §2's 'drop that term'); formation scenarios on curved paths turn it on."""
    lidar_ignores_team: bool = False
    """Drop LiDAR returns that hit another 2WMR of the team (matched against its known position and body
    radius) before the hooks see a scan: the APF then avoids obstacles only and the formation controller
    alone keeps the agents apart (a column of 2WMRs would otherwise brake on the robot ahead).  The
    teammate still occludes what is behind it (those beams report no return)."""
    lidar_team_keep_within: float = 0.0
    """[m] with ``lidar_ignores_team``, teammate returns at a range below this are kept: the APF still pushes off
    a teammate that comes this close (0 = drop them all).  0.3–0.45 for burgers keeps a safety margin
    without braking a column whose spacing is larger."""
    impassable_hold: float = 2.0
    """[s] how long a formation hook must report the way ahead impassable before the run ends (status
    ``impassable``); brief misdetections while a gap comes into view do not end it."""

    def __post_init__(self):
        for f, lo in (("dt", 0.0), ("t_max", 0.0), ("goal_tolerance", 0.0), ("z_separation", 0.0),
                      ("stuck_threshold", 0.0), ("convergence_tolerance", 0.0)):
            v = float(getattr(self, f))
            if not math.isfinite(v) or v <= lo:
                raise ControllerValueError(f"SimConfig.{f} must be a positive finite number, got {getattr(self, f)!r}")
            object.__setattr__(self, f, v)
        for f in ("goal_hold", "stuck_window", "impassable_hold", "lidar_team_keep_within"):
            v = float(getattr(self, f))
            if not math.isfinite(v) or v < 0:
                raise ControllerValueError(f"SimConfig.{f} must be a non-negative finite number, got {getattr(self, f)!r}")
            object.__setattr__(self, f, v)
        if self.dt > self.t_max:
            raise ControllerValueError(f"SimConfig.dt ({self.dt}) must not exceed t_max ({self.t_max})")
        if int(self.record_every) != self.record_every or self.record_every < 1:
            raise ControllerValueError(f"SimConfig.record_every must be a positive integer, got {self.record_every!r}")
        object.__setattr__(self, "record_every", int(self.record_every))
        if self.collision not in ("stop", "count", "off"):
            raise ControllerValueError(f"SimConfig.collision must be stop, count or off, got {self.collision!r}")
        if self.formation_point not in ("auto", "hand", "centre"):
            raise ControllerValueError(f"SimConfig.formation_point must be auto, hand or centre, got {self.formation_point!r}")
        object.__setattr__(self, "stop_on_goal", bool(self.stop_on_goal))
        object.__setattr__(self, "ground_acceleration", bool(self.ground_acceleration))
        object.__setattr__(self, "lidar_ignores_team", bool(self.lidar_ignores_team))
        object.__setattr__(self, "seed", int(self.seed))

    @classmethod
    def from_overrides(cls, overrides: Mapping | None, **base) -> "SimConfig":
        """Defaults, then ``base``, then ``overrides`` (e.g. a scenario's ``sim`` section); unknown names raise."""
        names = {f.name for f in fields(cls)}
        kw = dict(base)
        for k, v in (overrides or {}).items():
            if k not in names:
                raise ControllerValueError(f"unknown sim parameter {k!r}; valid: {', '.join(sorted(names))}")
            kw[k] = v
        return cls(**kw)


@dataclass(frozen=True, kw_only=True)
class Team:
    """Agents, communication graph, formation offsets and optional per-agent goal sequences."""

    agents: tuple
    """:class:`AgentConfig` in the graph's order."""
    graph: CommGraph
    """Who receives whom; pinned agents receive the reference."""
    offsets: np.ndarray | None = None
    """[m] (n, 2) formation offsets δ_i from the reference (None = zeros: consensus)."""
    goals: tuple = ()
    """Per-agent goal sequences ((K_i, 2) arrays, empty tuple for none); an agent with goals tracks them
    (advancing at goal_tolerance) instead of the team reference."""

    def __post_init__(self):
        agents = tuple(self.agents)
        if not agents or not all(isinstance(a, AgentConfig) for a in agents):
            raise ControllerValueError("a team needs a non-empty tuple of AgentConfig")
        ids = tuple(a.id for a in agents)
        if ids != self.graph.ids:
            raise ControllerValueError(f"team agent ids {ids} must match the graph's ids {self.graph.ids} (same order)")
        n = len(agents)
        off = np.zeros((n, 2)) if self.offsets is None else np.array(self.offsets, dtype=float)
        if off.shape != (n, 2) or not np.all(np.isfinite(off)):
            raise ControllerValueError(f"offsets must be a finite ({n}, 2) array, got shape {off.shape}")
        off.setflags(write=False)
        object.__setattr__(self, "agents", agents)
        object.__setattr__(self, "offsets", off)
        goals = tuple(self.goals)
        if goals:
            if len(goals) != n:
                raise ControllerValueError(f"goals must have one (possibly empty) sequence per agent ({n}), got {len(goals)}")
            clean = []
            for a, gseq in zip(agents, goals):
                g = np.array(gseq, dtype=float).reshape(-1, 2) if len(gseq) else np.zeros((0, 2))
                if not np.all(np.isfinite(g)):
                    raise ControllerValueError(f"agent {a.id!r}: goals must be finite (x, y) points")
                if len(g) and not self.graph.pinning[ids.index(a.id)] > 0:
                    raise ControllerValueError(f"agent {a.id!r} has its own goals but is not pinned; pin it")
                g.setflags(write=False)
                clean.append(g)
            goals = tuple(clean)
        object.__setattr__(self, "goals", goals)

    @property
    def ids(self) -> tuple:
        return self.graph.ids

    @property
    def n(self) -> int:
        return len(self.agents)


@dataclass(frozen=True, kw_only=True)
class FormationUpdate:
    """What a formation hook changes from the current control step on (team order; None = keep).

    Built once per control step, so it is checked lightly here (shapes and
    finiteness are checked by the simulator when it applies the update).
    """

    offsets: np.ndarray | None = None
    """[m] (n, 2) desired offsets δ_i from the reference."""
    offset_rates: np.ndarray | None = None
    """[m/s] (n, 2) dδ_i/dt, the velocity feed-forward of changing offsets (None with new offsets: zeros)."""
    graph: CommGraph | None = None
    """New communication graph (same ids and order as the team)."""
    reference: tuple | None = None
    """``(p, v, a)`` [m, m/s, m/s²]: each (2,) (one virtual leader for every pinned agent) or (n, 2) (one row
    per agent: a pinned agent tracks its own row); replaces the precomputed reference until the next one."""
    heights: np.ndarray | None = None
    """[m] (n,) commanded heights (quadrotor entries are used)."""
    done: bool = False
    """Every formation goal is reached: the run stops once every agent holds its target."""
    impassable: bool = False
    """The way ahead is narrower than the formation can become (SPEC §5.2, §6)."""


class _Clearance:
    """Exact signed distance to a world's primitives, vectorised over all circles and polygon edges at once.

    The same quantity as :meth:`maps.World.primitive_distance` (minimum over circles of
    ``|p - c| - r`` and over polygons of the edge distance, negative inside by the even-odd rule), but
    one set of array operations for every primitive instead of one call per polygon (the per-step
    collision test is then ~20× cheaper for walls).  Polygons are padded to a common vertex count by
    repeating their last vertex: a zero-length edge neither lowers the distance nor crosses a ray.
    A world with an occupancy grid falls back to :meth:`maps.World.distance`.
    """

    def __init__(self, world):
        self.world = world
        self.grid = getattr(world, "grid", None) is not None
        # bound on |d(p) - d(q)| / |p - q|: 1 for exact distances, √2 for a bilinear grid SDF (conservative)
        self.lipschitz = math.sqrt(2.0) if self.grid else 1.0
        cen, rad = world.circles
        self.cen = np.asarray(cen, dtype=float).reshape(-1, 2) @ np.array([1.0, 1j])
        self.rad = np.asarray(rad, dtype=float).reshape(-1)
        polys = [np.asarray(p.vertices, dtype=float) for p in world.polygons]
        self.n_poly = len(polys)
        if polys:
            K = max(len(v) for v in polys)
            V = np.stack([np.vstack([v, np.repeat(v[-1:], K - len(v), axis=0)]) for v in polys])  # (P, K, 2)
            a = V.reshape(-1, 2)
            b = np.roll(V, -1, axis=1).reshape(-1, 2)
            self.K = K
            self.a = a @ np.array([1.0, 1j])
            self.d = (b - a) @ np.array([1.0, 1j])
            L2 = np.abs(self.d) ** 2
            self.inv_L2 = np.where(L2 > 0, 1.0 / np.where(L2 > 0, L2, 1.0), 0.0)
            self.y0, self.y1 = a[:, 1], b[:, 1]
            self.x0 = a[:, 0]
            dy = b[:, 1] - a[:, 1]
            self.slope = np.where(dy != 0, (b[:, 0] - a[:, 0]) / np.where(dy != 0, dy, 1.0), 0.0)
            self.lo = V.min(axis=1)  # (P, 2) bounding boxes: the even-odd test only runs for points inside one
            self.hi = V.max(axis=1)

    def __call__(self, P: np.ndarray) -> np.ndarray:
        """(n,) signed distance of the complex points P (n,)."""
        if self.grid:
            return self.world.distance(np.stack((P.real, P.imag), axis=1))
        out = np.full(len(P), np.inf)
        if len(self.rad):
            out = (np.abs(P[:, None] - self.cen[None]) - self.rad[None]).min(axis=1)
        if self.n_poly:
            rel = P[:, None] - self.a[None]  # (n, E)
            t = (rel * self.d.conj()).real * self.inv_L2
            np.clip(t, 0.0, 1.0, out=t)
            dist = np.abs(rel - t * self.d).reshape(len(P), self.n_poly, self.K).min(axis=2)
            x, y = P.real[:, None], P.imag[:, None]
            if ((x >= self.lo[:, 0]) & (x <= self.hi[:, 0]) & (y >= self.lo[:, 1]) & (y <= self.hi[:, 1])).any():
                hit = ((self.y0 > y) != (self.y1 > y)) & (x < self.x0 + (y - self.y0) * self.slope)
                inside = (hit.reshape(len(P), self.n_poly, self.K).sum(axis=2) % 2) == 1
                dist = np.where(inside, -dist, dist)
            out = np.minimum(out, dist.min(axis=1))
        return out


# ------------------------------------------------------------------ result
@dataclass(frozen=True, kw_only=True)
class SimResult:
    """Outcome and recording of one run.  Arrays are (T, ...) over the recorded samples."""

    status: str
    """``goal`` | ``timeout`` | ``collision`` | ``stuck``."""
    message: str
    """Human-readable reason."""
    t_end: float
    """[s] simulated time at the end."""
    steps: int
    """Control steps taken."""
    wall_time_s: float
    """[s] wall-clock time of the run."""
    dt: float
    """[s] control step."""
    ids: tuple
    types: tuple
    controller: dict
    """Controller kind and parameters."""
    reference_at_rest: bool
    """The reference had come to rest by t_end (a moving VL that never stops: False)."""
    times: np.ndarray
    """[s] (T,)."""
    positions: np.ndarray
    """[m] (T, n, 2) body position (2WMR centre, quadrotor x-y)."""
    z: np.ndarray
    """[m] (T, n) height (0 for 2WMRs)."""
    headings: np.ndarray
    """[rad] (T, n) 2WMR heading (0 for quadrotors)."""
    velocities: np.ndarray
    """[m/s] (T, n, 2) horizontal velocity."""
    commands: np.ndarray
    """(T, n, 2) applied commands: quadrotor (u_x, u_y), 2WMR (v [m/s], ω [rad/s]) after saturation."""
    local_errors: np.ndarray
    """[m] (T, n, 2) local position errors e_i (SPEC §2) on the formation point."""
    sliding: np.ndarray
    """(T, n, 2) sliding variables: quadrotor (s_x, s_y), 2WMR SMC (s_x, s_y), 2WMR TSMC (s_α, x_e)."""
    tilt: np.ndarray
    """[rad] (T, n, 2) quadrotor (pitch θ_x, roll θ_y); zeros for 2WMRs."""
    formation_errors: np.ndarray
    """[m] (T, n, 2) formation point minus target (reference + offset)."""
    targets: np.ndarray
    """[m] (T, n, 2) each agent's target."""
    saturated: np.ndarray
    """(T, n) bool: the plant clipped this 2WMR command."""
    metrics: Metrics
    events: tuple = ()
    """(t, kind, ids) collision (and ``impassable``) events."""
    offsets: np.ndarray | None = None
    """[m] (T, n, 2) desired offsets δ_i(t) the loop used (constant without a formation hook)."""
    height_commands: np.ndarray | None = None
    """[m] (T, n) commanded heights (quadrotors; 0 for 2WMRs)."""
    formation: dict | None = None
    """The formation hook's report (``hook.report()`` when it has one): leader events, ζ, W, ..."""

    @property
    def ok(self) -> bool:
        """Successful: reached the goal, or ran a never-resting reference to the end converged."""
        return self.status == "goal" or (self.status == "timeout" and not self.reference_at_rest and self.metrics.converged)

    @property
    def quad_mask(self) -> np.ndarray:
        return np.array([t == "crazyflie" for t in self.types])

    def summary(self) -> str:
        m = self.metrics
        ct = f"{m.convergence_time_s:.1f} s" if m.convergence_time_s is not None else "never"
        rms = f"{m.rms_error_m:.3g} m" if m.rms_error_m is not None else "-"
        tilt = f", peak tilt {m.peak_tilt_deg:.2f}°" if m.peak_tilt_deg is not None else ""
        return (f"{self.status} at t = {self.t_end:.2f} s ({self.steps} steps, {self.wall_time_s:.2f} s wall): "
                f"converged {ct}, RMS {rms}, final error {m.final_error_m:.3g} m{tilt}, "
                f"{m.collisions} collision(s), {m.saturated_commands} saturated command(s)")

    def to_dict(self, *, arrays: bool = False, max_samples: int = 2000) -> dict:
        """JSON-friendly dict; with ``arrays`` the recordings are included, decimated to ≤ max_samples."""
        d = {"schema": "tvf.simresult/1", "status": self.status, "ok": self.ok, "message": self.message,
             "t_end": self.t_end, "steps": self.steps, "wall_time_s": self.wall_time_s, "dt": self.dt,
             "ids": list(self.ids), "types": list(self.types), "controller": self.controller,
             "reference_at_rest": self.reference_at_rest, "metrics": self.metrics.to_dict(),
             "events": [{"t": t, "kind": k, "ids": list(i)} for t, k, i in self.events]}
        if self.formation is not None:
            d["formation"] = self.formation
        if arrays:
            step = max(1, int(math.ceil(len(self.times) / max(1, max_samples))))
            for name in ("times", "positions", "z", "headings", "velocities", "commands", "local_errors", "sliding",
                         "tilt", "formation_errors", "targets", "offsets", "height_commands"):
                if getattr(self, name) is None:
                    continue
                a = getattr(self, name)[::step]
                d[name] = np.round(a, 6).tolist()
        return d

    def to_json(self, path=None, *, arrays: bool = False, max_samples: int = 2000) -> str:
        """JSON text of :meth:`to_dict`; written to ``path`` when given."""
        s = json.dumps(self.to_dict(arrays=arrays, max_samples=max_samples), indent=1, allow_nan=False)
        if path is not None:
            with open(path, "w") as fh:
                fh.write(s + "\n")
        return s


# -------------------------------------------------------------- simulation
class Simulation:
    """A closed-loop run of ``team`` under ``controller`` following ``reference``.

    Parameters: ``controller`` a :class:`ControllerConfig` or ``"smc"``/``"tsmc"``;
    ``reference`` anything with ``sample(t) -> (p, v, a)`` (default: a point at
    the origin); ``world`` a :class:`maps.World` for obstacle collisions and
    ray casting; ``disturbance`` / ``noise`` for the quadrotors / all agents;
    ``avoidance`` the 2WMR hook described in the module docstring; ``lidar``
    passed to ``maps.raycast.scan`` as its spec; ``formation`` the formation
    hook described in the module docstring (time-varying offsets, graph,
    reference and heights).

    Internally agents are ordered quadrotors first, then 2WMRs (slices instead
    of index arrays); every array handed out (results, ``poses``) is in the
    team's order.
    """

    def __init__(self, team: Team, controller: ControllerConfig | str = "tsmc", reference=None, *, world=None,
                 config: SimConfig | None = None, model: QuadrotorModel | None = None,
                 altitude: AltitudePID | None = None, disturbance: Disturbance | None = None,
                 noise: SensorNoise | None = None, avoidance=None, lidar=None, formation=None, moving=()):
        if not isinstance(team, Team):
            raise ControllerValueError(f"team must be a Team, got {type(team).__name__}")
        self.team = team
        self.controller = make_controller(controller) if isinstance(controller, str) else controller
        if not isinstance(self.controller, ControllerConfig):
            raise ControllerValueError(f"controller must be 'smc', 'tsmc' or a ControllerConfig, got {controller!r}")
        self.reference = PointReference(point=(0.0, 0.0)) if reference is None else reference
        if not hasattr(self.reference, "sample"):
            raise ControllerValueError("reference must have sample(t) -> (position, velocity, acceleration)")
        self.world = world
        self.config = config or SimConfig()
        self.model = model or QuadrotorModel()
        self.altitude = altitude or AltitudePID()
        self.disturbance = disturbance
        self.noise = noise
        self.avoidance = avoidance
        self.lidar = lidar
        if formation is not None and not callable(formation):
            raise ControllerValueError("formation must be a hook: reset(sim) and __call__(t, positions, headings, points)")
        if formation is not None and team.goals:
            raise ControllerValueError("a formation hook drives the reference itself; give no per-agent goals with it")
        self.formation = formation
        agents = team.agents
        quad = [i for i, a in enumerate(agents) if not a.is_ground]
        ground = [i for i, a in enumerate(agents) if a.is_ground]
        self.perm = np.array(quad + ground, dtype=int)  # internal row r holds team agent perm[r]
        self.inv_perm = np.argsort(self.perm)
        self.m, self.kg = len(quad), len(ground)
        fp = self.config.formation_point
        self.use_hand = (fp == "hand") or (fp == "auto" and self.controller.kind == "smc")
        if self.use_hand and self.controller.kind == "tsmc":
            raise ControllerValueError("formation_point 'hand' is only meaningful with the SMC (hand-point) law")
        self._has_obstacles = world is not None and (len(getattr(world, "primitives", ())) > 0
                                                     or getattr(world, "grid", None) is not None)
        self._clearance = _Clearance(world) if self._has_obstacles else None
        self.moving = tuple(moving or ())
        """Moving discs (``position(t)``, ``radius``: maps.moving.MovingDisc): seen by the LiDAR, collided with."""
        for d in self.moving:
            if not (hasattr(d, "position") and hasattr(d, "radius")):
                raise ControllerValueError("moving obstacles need position(t) and radius (maps.moving.MovingDisc)")
        self.reset()

    # ---------------------------------------------------------------- setup
    def reset(self) -> None:
        """Put every agent back at its start; resample the reference and disturbances (same seed -> same run)."""
        cfg, team, model = self.config, self.team, self.model
        n, m, kg, perm = team.n, self.m, self.kg, self.perm
        self._fast = None
        agents = [team.agents[i] for i in perm]
        self._agents_int = agents
        self.rng = np.random.default_rng(cfg.seed)
        self.n_steps = int(math.floor(cfg.t_max / cfg.dt + 1e-9))
        ts = np.arange(self.n_steps + 1) * cfg.dt
        P, V, A, J = sample_reference(self.reference, ts)
        g = model.g
        self._R = np.concatenate((P, V, A / g, J / g), axis=1)  # (T+1, 8) VL rows [p, v, θ_eq, θ̇_eq]
        self._R4 = np.ascontiguousarray(self._R.reshape(-1, 4, 1, 2))  # per step (4, 1, 2), broadcast over agents
        # a heading-aware reference (sample_heading): the 2WMR TSMC takes θ_d, ω_d from it (every 2WMR shares the
        # VL's heading: a translating formation); not with per-agent goals or a formation hook (their rows differ)
        hw = sample_heading(self.reference, ts) if (self.controller.kind == "tsmc" and self.formation is None
                                                     and not any(len(g) for g in (team.goals or ()))) else None
        self._HW = None if hw is None else (np.exp(1j * hw[0]), hw[1])
        self.ref_duration = reference_duration(self.reference)
        self._dist = sample_disturbance(self.disturbance, ts, m, self.rng)
        if self._dist is not None:
            self._dist = np.ascontiguousarray(self._dist.reshape(len(ts), 2 * m))
        Phi, Gu, Gd = model.discretise(cfg.dt)
        self._Phi, self._Gu, self._Gd = Phi, Gu.reshape(3, 1), Gd.reshape(3, 1)
        self._graphs: dict = {}  # (adjacency, pinning) bytes -> index into self._graph_list
        self._graph_list: list = []  # (MA, bcol, invg, inv_gcb) per distinct graph, internal order
        self._gi = -1
        self._set_graph(team.graph)
        self._cAcB = model.c_A / model.c_B
        self._D8 = np.zeros((n, 8))
        self._D8[:, 0:2] = team.offsets[perm]
        self._D = np.ascontiguousarray(self._D8.reshape(n, 4, 2).transpose(1, 0, 2))  # (4, n, 2) layout of Z
        self._offsets = self._D[0]  # view: a formation hook writes new offsets into _D in place
        # communicated state Z = [p, v, θ_eq, θ̇_eq] (x, y pairs) and its complex view
        # Z[q, i, axis] with q = 0 position, 1 velocity, 2 θ-equivalent, 3 last quadrotor command u (2WMR: 0):
        # each (n, 2) block and each agent-kind sub-block is contiguous (strided views cost numpy ~2.5x per op)
        self.Z = np.zeros((4, n, 2))
        self.Zc0 = self.Z[0].view(complex)[:, 0]  # positions x + iy
        self.Zc1 = self.Z[1].view(complex)[:, 0]  # velocities
        self.Zc2 = self.Z[2].view(complex)[:, 0]  # θ-equivalents (2WMRs: 0, or v·ω/g with ground_acceleration)
        self.Xq = self.Z[0:3, :m].transpose(1, 0, 2)  # (m, 3, 2) view: quadrotor plant state [p; v; θ] x [x, y]
        self._Zq = self.Z[:, :m].reshape(4, 2 * m)  # (4, 2m) view: [p; v; θ; u] rows for one ZOH product
        if m:
            assert np.shares_memory(self._Zq, self.Z) and np.shares_memory(self.Xq, self.Z)
        for r in range(m):
            self.Xq[r, 0] = agents[r].start[:2]
        self.uq = np.zeros((m, 2))
        self.zq = np.array([a.z for a in agents[:m]], dtype=float)
        self.zq_dot = np.zeros(m)
        self.zq_int = np.zeros(m)
        self.zq_cmd = np.array([a.height_command for a in agents[:m]], dtype=float)
        self._alt_active = bool(np.any(self.zq_cmd != self.zq))
        st = np.array([a.start for a in agents[m:]], dtype=float).reshape(kg, 3)
        self.pc = st[:, 0] + 1j * st[:, 1]  # 2WMR centres (complex)
        self.h = np.exp(1j * st[:, 2])  # unit headings e^{iθ}
        self.v = np.zeros(kg)
        self.w = np.zeros(kg)
        self.vmax = np.array([a.v_max for a in agents[m:]], dtype=float)
        self.wmax = np.array([a.omega_max for a in agents[m:]], dtype=float)
        self.radius = np.array([a.radius for a in agents], dtype=float)
        self.ids_int = tuple(a.id for a in agents)
        self._L = self.controller.ground.L if self.use_hand else 0.0
        # per-agent goals (rows in internal order)
        goals = [team.goals[i] for i in perm] if team.goals else [np.zeros((0, 2))] * n
        self._goals = goals
        self.has_goals = np.array([len(gq) > 0 for gq in goals], dtype=bool)
        self._any_goals = bool(self.has_goals.any())
        self._last_goal = np.array([max(len(gq) - 1, 0) for gq in goals], dtype=int)
        self.goal_idx = np.zeros(n, dtype=int)
        # collision bookkeeping
        self._rsum = self.radius[:, None] + self.radius[None, :]
        self._zfull = np.zeros(n)
        self._zfull[:m] = self.zq
        self._can = self._can_collide()
        self._can_key = None
        self._any_pair_hit = False
        self._in_pair = np.zeros(len(self._pair_i), dtype=bool)
        self._in_obst = np.zeros(n, dtype=bool)
        self._in_moving = np.zeros(n, dtype=bool)
        self._clear_last = np.full(n, -np.inf)  # exact clearances at the last evaluation (-inf: evaluate)
        self._clear_at = np.zeros(n, dtype=complex)
        self.collisions = 0
        self.events: list = []
        self.min_clearance = math.inf
        self.min_separation = math.inf
        # goal / stuck bookkeeping
        self._best = np.full(n, np.inf)
        self._t_best = np.zeros(n)
        self._goal_since = None
        # avoidance and formation hooks (one LiDAR scan schedule serves both)
        self._ranges = None
        self._next_scan = 0.0
        self._avoid_scans = self.avoidance is not None and bool(getattr(self.avoidance, "needs_scan", False))
        fh = self.formation
        self._form_points = fh is not None and bool(getattr(fh, "needs_points", False))
        src = self.avoidance if self._avoid_scans else fh
        self._scan_period = float(getattr(src, "scan_period", 0.0) or 0.0) if src is not None else 0.0
        if self.avoidance is not None:
            self.avoidance.reset(kg)
        self._Rf = None  # reference rows supplied by the formation hook (None: the precomputed reference)
        self._fdone = False
        self._fimp_since = None
        self._hd = np.zeros(n)  # headings handed to the formation hook (quadrotors: 0)
        self.k = 0
        self.t = 0.0
        self.status = None
        self.message = ""
        self._noise_on = self.noise is not None and self.noise.active
        self._gacc = bool(cfg.ground_acceleration) and kg > 0
        self._inv_g = 1.0 / model.g
        self._rec_every = cfg.record_every
        self._alloc_recording()
        self._update_ground_comm()
        self._prepare_fast()
        if fh is not None:
            fh.reset(self)

    def _set_graph(self, graph: CommGraph) -> None:
        """Make ``graph`` the active one; its matrices are computed once per distinct graph."""
        if graph.ids != self.team.ids:
            raise ControllerValueError(f"graph ids {graph.ids} must be the team's ids {self.team.ids} (same order)")
        key = (graph.adjacency.tobytes(), graph.pinning.tobytes())
        gi = self._graphs.get(key)
        if gi is None:
            perm, m = self.perm, self.m
            Mp = graph.M[np.ix_(perm, perm)]
            Ap = graph.adjacency[np.ix_(perm, perm)]
            b = graph.pinning[perm]
            gamma = graph.gamma[perm]
            entry = (np.ascontiguousarray(np.vstack((Mp, Ap))), b.reshape(-1, 1).copy(), (1.0 / gamma).reshape(-1, 1),
                     (1.0 / (gamma[:m] * self.model.c_B)).reshape(-1, 1), b, gamma)
            gi = len(self._graph_list)
            self._graph_list.append(entry)
            self._graphs[key] = gi
        if gi == self._gi:
            return
        self._gi = gi
        self._MA, self._bcol, self._invg, self._inv_gcb, self._b, self._gamma = self._graph_list[gi]
        if self._fast is not None:
            self._prepare_fast()

    def _can_collide(self) -> np.ndarray:
        """Pairs that can collide (|Δz| < z_separation), as a matrix and as upper-triangle index arrays."""
        z = self._zfull
        can = np.abs(z[:, None] - z[None, :]) < self.config.z_separation
        np.fill_diagonal(can, False)
        i, j = np.nonzero(np.triu(can, 1))
        m = self.m
        self._pair_i, self._pair_j = i, j
        self._pair_rsum = self.radius[i] + self.radius[j]
        # which positions array the pairs need: 2WMR centres only, quadrotors only, or both
        if len(i) and np.all(i >= m):
            self._pair_src, self._pair_i, self._pair_j = "g", i - m, j - m
        elif len(i) and np.all(j < m):
            self._pair_src = "q"
        else:
            self._pair_src = "all"
        return can

    def _alloc_recording(self):
        T = self.n_steps // self.config.record_every + 2
        n, m, kg = self.team.n, self.m, self.kg
        self.rec_n = 0
        self._rt = np.zeros(T)
        self._rZ = np.zeros((T, 4, n, 2))  # communicated state (layout of Z)
        self._ru = np.zeros((T, m, 2))
        self._rz = np.zeros((T, m))
        self._rp = np.zeros((T, kg), dtype=complex)
        self._rh = np.zeros((T, kg), dtype=complex)
        self._rvw = np.zeros((T, kg, 2))  # 2WMR commands before saturation (incl. avoidance)
        hook = self.formation is not None
        self._rR = np.zeros((T, 4, n, 2)) if (self._any_goals or hook) else None
        self._rZn = np.zeros((T, 4, n, 2)) if (self.noise is not None and self.noise.active) else None
        self._rD = np.zeros((T, 2, n, 2)) if hook else None  # offsets and their rates
        self._rG = np.zeros(T, dtype=np.int64) if hook else None  # index of the active graph
        self._rH = np.zeros((T, m)) if hook else None  # commanded heights

    # ------------------------------------------------------------- state views
    @property
    def poses(self) -> np.ndarray:
        """(k, 3) 2WMR poses [x, y, θ] in team order of the 2WMRs."""
        return np.stack((self.pc.real, self.pc.imag, np.angle(self.h)), axis=1)

    def _update_ground_comm(self):
        m = self.m
        if self.kg:
            if self.use_hand:
                self.Zc0[m:] = self.pc + self._L * self.h
                self.Zc1[m:] = (self.v + 1j * self._L * self.w) * self.h
            else:
                self.Zc0[m:] = self.pc
                self.Zc1[m:] = self.v * self.h

    def _rows(self, k):
        """VL rows for step k in the layout of Z: (4, 1, 2) shared, or (4, n, 2) when agents have own goals
        (or a formation hook supplies per-agent rows)."""
        if self._Rf is not None:
            return self._Rf
        R = self._R4[k]
        if not self._any_goals:
            return R
        Rn = np.broadcast_to(R, (4, self.team.n, 2)).copy()
        for i in np.flatnonzero(self.has_goals):
            Rn[:, i] = 0.0
            Rn[0, i] = self._goals[i][self.goal_idx[i]] - self._offsets[i]
        return Rn

    # ------------------------------------------------------------- the loop
    def _prepare_fast(self):
        """Locals of the inner loop: 0-d arrays for scalars (cheaper numpy operands than floats), laws, slices."""
        cfg, model, ctrl = self.config, self.model, self.controller
        m, kg = self.m, self.kg
        dt = cfg.dt
        c = lambda x: np.array(float(x))  # noqa: E731
        Phi_aug = np.zeros((3, 4))
        Phi_aug[:, :3] = self._Phi
        Phi_aug[:, 3] = self._Gu[:, 0]
        self._gc = np.array(complex(model.g))
        self._series_ok = bool(kg == 0 or float(self.wmax.max()) * dt * 0.5 < 0.05)
        self._fast = (
            m, kg, m + kg, self._MA, self._D, self._bcol, self._inv_gcb, self._invg[m:].copy(), Phi_aug, self._Gd.copy(),
            c(model.c_A), c(model.c_B), c(dt), c(0.5 * dt), c(model.g), self.vmax, -self.vmax, self.wmax, -self.wmax,
            quad_smc if ctrl.kind == "smc" else quad_tsmc, ctrl.kind == "smc", ctrl.quad, ctrl.ground, model,
            self.use_hand, c(self._L), c(1.0), c(1.0 / 6.0), c(1.0 / 120.0),
        )

    def step(self) -> bool:
        """Advance one control step; returns False once the run has ended (status set)."""
        if self.status is not None:
            return False
        (m, kg, n, MA, D, bcol, inv_gcb, invg_g, Phi_aug, Gd, cA, cB, dt, halfdt, g, vmax, nvmax, wmax, nwmax,
         quad_law, smc, qprm, gprm, model, use_hand, L, one, c6, c120) = self._fast
        k = self.k
        Z = self.Z
        if self._noise_on:
            Z = self._noisy(Z)
        if self.formation is not None:
            self._formation_step()
            R = self._rows(k)
        else:
            R = self._R4[k] if not self._any_goals else self._rows(k)
        # communicated θ̇_j = c_A θ_j + c_B u_j: Z[3] holds each quadrotor's last command u_j (0 for
        # 2WMRs), so Σ a_ij θ̇_j = c_A (A θ)_i + c_B (A u)_i comes out of the same product
        bR = bcol * R
        Y = np.matmul(MA, Z - D)  # (4, 2n, 2): rows :n are M x̃, rows n: are A x̃
        E = Y[:, :n] - bR  # local errors [e_p, e_v, e_θ, ·], each (n, 2) block contiguous
        chk = 0.0
        if m:
            u, sq = quad_law(E[0, :m], E[1, :m], E[2, :m], Z[2, :m], None,
                             cA * Y[2, n:n + m] + cB * Y[3, n:n + m] + bR[3, :m], qprm, model, inv_gain=inv_gcb)
            if model.u_max < math.inf:
                u = np.clip(u, -model.u_max, model.u_max)
            chk = _add_reduce(u, None)  # only its finiteness is used (NaN / inf anywhere -> non-finite)
            self.uq = u
        if kg:
            if smc:
                vc, wc, sg = ground_smc_complex(E[0, m:], Y[1, n + m:] + bR[1, m:], invg_g, self.h, gprm)
                pd = None
            else:
                Dd = (Z[0:3, m:] - E[0:3, m:] * invg_g).view(complex)  # desired [p, v, a/g], (3, k, 1)
                pd = Dd[0, :, 0]
                if self._HW is None:
                    vc, wc, sg, xe = ground_tsmc_complex(self.pc, self.h, self.v, pd, Dd[1, :, 0],
                                                         self._gc * Dd[2, :, 0], gprm)  # complex 0-d g: no cast
                else:  # heading-aware reference: θ_d, ω_d of step k
                    vc, wc, sg, xe = ground_tsmc_complex(self.pc, self.h, self.v, pd, Dd[1, :, 0],
                                                         self._gc * Dd[2, :, 0], gprm, heading_d=self._HW[0][k],
                                                         omega_d=self._HW[1][k])
            if self.avoidance is not None:
                if pd is None:
                    pd = (Z[0, m:] - E[0, m:] * invg_g).view(complex)[:, 0]
                dv, dw = self._avoid(pd - (self._L * self.h if use_hand else 0.0))
                vc = vc + dv
                wc = wc + dw
            vs = np.minimum(np.maximum(vc, nvmax), vmax)
            ws = np.minimum(np.maximum(wc, nwmax), wmax)
            chk = chk + (_dot(vs, vs) + _dot(ws, ws))
        if not math.isfinite(chk):
            self._reject(vc if kg else None, wc if kg else None)
        # ---- record the state at t_k with the command applied over [t_k, t_k+1)
        if k % self._rec_every == 0:  # minimal state; errors / sliding variables are recomputed later
            j = self.rec_n
            self._rt[j] = self.t
            self._rZ[j] = self.Z
            if self._rZn is not None:
                self._rZn[j] = Z
            if m:
                self._ru[j] = u
                self._rz[j] = self.zq
            if kg:
                self._rp[j] = self.pc
                self._rh[j] = self.h
                self._rvw[j, :, 0] = vc
                self._rvw[j, :, 1] = wc
            if self._rR is not None:
                self._rR[j] = R
                if self._rD is not None:
                    self._rD[j] = self._D[0:2]
                    self._rG[j] = self._gi
                    self._rH[j] = self.zq_cmd
            self.rec_n = j + 1
        # ---- plants
        Z = self.Z
        if m:
            Zq = self._Zq
            Zq[3] = u.reshape(-1)
            Xn = Phi_aug @ Zq  # exact ZOH: [p, v, θ]⁺ = Φ [p, v, θ] + Γ_u u, all quadrotors and axes at once
            if self._dist is not None:
                Xn += Gd * self._dist[k]
            Zq[0:3] = Xn
            if self._alt_active:
                self._altitude(self.config.dt)
        if kg:
            half = ws * halfdt
            if self._series_ok:
                x2 = half * half
                sinc = one - x2 * (c6 - x2 * c120)  # sin(x)/x to < 1e-13 for |x| < 0.05
            else:
                sinc = np.sinc(half / np.pi)
            rot = np.exp(half * 1j)
            hr = self.h * rot
            pc = self.pc + ((vs * sinc) * dt) * hr  # exact arc for (v, ω) held over dt
            h = hr * rot
            if k & 63 == 63:
                h = h / np.abs(h)
            self.pc, self.h, self.v, self.w = pc, h, vs, ws
            if use_hand:
                self.Zc0[m:] = pc + L * h
                self.Zc1[m:] = (vs + (L * ws) * 1j) * h
            else:
                self.Zc0[m:] = pc
                self.Zc1[m:] = vs * h
            if self._gacc:
                self.Zc2[m:] = ((vs * ws) * self._inv_g * 1j) * h  # centripetal acceleration / g
        k += 1
        self.k = k
        self.t = k * self.config.dt
        self._checks()
        return self.status is None

    def _formation_step(self):
        """Call the formation hook and apply its :class:`FormationUpdate` (module docstring)."""
        pts = None
        if self._form_points and self.kg and self._has_obstacles:
            if self._update_scan():
                from maps import raycast  # lazily: provided by the maps layer

                spec = self.lidar if self.lidar is not None else raycast.LidarSpec()
                pts = raycast.scan_to_points(self.poses, self._ranges, spec)
        ip = self.inv_perm
        pos = self.Z[0][ip]
        hd = self._hd
        if self.kg:
            hd[self.m:] = np.angle(self.h)
        upd = self.formation(self.t, pos, hd[ip], pts)
        if upd is None:
            return
        n, perm = self.team.n, self.perm
        if upd.offsets is not None:
            off = np.asarray(upd.offsets, dtype=float)
            if off.shape != (n, 2) or not math.isfinite(off.sum()):
                raise ControllerValueError(f"formation hook: offsets must be a finite ({n}, 2) array, got {off.shape}")
            self._D[0] = off[perm]
            if upd.offset_rates is None:
                self._D[1] = 0.0
        if upd.offset_rates is not None:
            rate = np.asarray(upd.offset_rates, dtype=float)
            if rate.shape != (n, 2) or not math.isfinite(rate.sum()):
                raise ControllerValueError(f"formation hook: offset_rates must be a finite ({n}, 2) array")
            self._D[1] = rate[perm]
        if upd.graph is not None:
            self._set_graph(upd.graph)
        if upd.reference is not None:
            p, v, a = (np.asarray(x, dtype=float) for x in upd.reference)
            if p.shape == (2,) and v.shape == (2,) and a.shape == (2,):
                R = np.zeros((4, 1, 2))
                R[0, 0], R[1, 0], R[2, 0] = p, v, a * self._inv_g
            elif p.shape == (n, 2) and v.shape == (n, 2) and a.shape == (n, 2):
                R = np.zeros((4, n, 2))
                R[0], R[1], R[2] = p[perm], v[perm], a[perm] / self.model.g
            else:
                raise ControllerValueError(f"formation hook: reference (p, v, a) must be three (2,) or three ({n}, 2) "
                                           f"arrays, got shapes {p.shape}, {v.shape}, {a.shape}")
            if not math.isfinite(R.sum()):
                raise ControllerValueError("formation hook: the reference must be finite")
            self._Rf = R
        if upd.heights is not None and self.m:
            hz = np.asarray(upd.heights, dtype=float).reshape(-1)
            if hz.shape != (n,) or not np.all(np.isfinite(hz)) or np.any(hz[perm[:self.m]] < 0):
                raise ControllerValueError(f"formation hook: heights must be ({n},) finite, quadrotors' >= 0")
            hq = hz[perm[:self.m]]
            if not np.array_equal(hq, self.zq_cmd):
                self.zq_cmd = hq
                self._alt_active = True
        self._fdone = bool(upd.done)
        if upd.impassable:
            if self._fimp_since is None:
                self._fimp_since = self.t
                self.events.append((round(self.t, 6), "impassable", ()))
        else:
            self._fimp_since = None

    def _reject(self, vc, wc):
        if self.m and not np.all(np.isfinite(self.uq)):
            bad = [self.ids_int[r] for r in np.flatnonzero(~np.isfinite(self.uq).all(axis=1))]
            raise InvalidCommandError(f"non-finite quadrotor command for agent(s) {bad}; check states and parameters")
        saturate_unicycle(vc, wc, self.vmax, self.wmax, self.ids_int[self.m:])  # raises naming the agents

    def _noisy(self, Z):
        nz = self.noise
        Zn = Z.copy()
        n = Z.shape[1]
        if nz.position_std:
            Zn[0] += self.rng.normal(0.0, nz.position_std, (n, 2))
        if nz.velocity_std:
            Zn[1] += self.rng.normal(0.0, nz.velocity_std, (n, 2))
        if nz.angle_std and self.m:
            Zn[2, :self.m] += self.rng.normal(0.0, nz.angle_std, (self.m, 2))
        return Zn

    def _altitude(self, dt):
        self.zq, self.zq_dot, self.zq_int = altitude_step(self.zq, self.zq_dot, self.zq_int, self.zq_cmd,
                                                          self.altitude, dt)
        self._zfull[:self.m] = self.zq
        # the pair set can only change when some quadrotor's |Δz| to another agent crosses z_separation
        key = (np.abs(self.zq[:, None] - self._zfull[None, :]) < self.config.z_separation).tobytes()
        if key != getattr(self, "_can_key", None):
            self._can_key = key
            before = (self._pair_src, self._pair_i.tolist(), self._pair_j.tolist())
            self._can = self._can_collide()
            if before != (self._pair_src, self._pair_i.tolist(), self._pair_j.tolist()):
                self._in_pair = np.zeros(len(self._pair_i), dtype=bool)  # new pair set: onsets restart
                self._any_pair_hit = False
        if np.all(np.abs(self.zq_cmd - self.zq) < 1e-9) and np.all(np.abs(self.zq_dot) < 1e-9):
            self._alt_active = False

    def _update_scan(self) -> bool:
        """Cast new LiDAR scans when one is due (``scan_period`` of the avoidance hook, else of the formation
        hook); returns True when ``self._ranges`` was renewed this call."""
        period = self._scan_period
        if self._ranges is None or period <= 0 or self.t >= self._next_scan - 1e-12:
            self._ranges = self._scan()
            self._next_scan = self.t + period
            return True
        return False

    def _avoid(self, goals_c):
        av = self.avoidance
        ranges = None
        if self._avoid_scans:
            self._update_scan()
            ranges = self._ranges
        goals = np.stack((goals_c.real, goals_c.imag), axis=1)
        dv, dw = av(self.t, self.poses, self.v.copy(), goals, ranges)
        dv = np.asarray(dv, dtype=float).reshape(-1)
        dw = np.asarray(dw, dtype=float).reshape(-1)
        if dv.shape != (self.kg,) or dw.shape != (self.kg,):
            raise ControllerValueError(f"avoidance must return (dv, dw) of shape ({self.kg},), got {dv.shape} and {dw.shape}")
        return dv, dw

    def _scan(self):
        if self.world is None:
            raise ControllerValueError("the avoidance hook needs LiDAR scans but the simulation has no world")
        from maps import raycast  # lazily: provided by the maps layer

        poses = self.poses
        others = (poses[:, :2].copy(), self.radius[self.m:])  # other 2WMRs' bodies (quadrotors fly above)
        if self.moving:  # and the moving discs where they are now (after the robots: self_index stays valid)
            c = np.array([d.position(self.t) for d in self.moving])
            r = np.array([d.radius for d in self.moving])
            others = (np.vstack([others[0], c]), np.concatenate([others[1], r]))
        spec = self.lidar if self.lidar is not None else raycast.LidarSpec()
        ranges = raycast.scan(poses, self.world, spec, others, self_index=np.arange(self.kg))
        if self.config.lidar_ignores_team and self.kg > 1:
            ranges = self._drop_team_returns(ranges, spec)
        return ranges

    def _drop_team_returns(self, ranges, spec):
        """``ranges`` with the returns that hit another 2WMR's body set to inf (``lidar_ignores_team``).

        Only the beams inside the angular window a teammate subtends (plus one beam) can hit it, so each
        robot tests those windows only: a return hits teammate j when its point is within j's radius."""
        kg, inc, nb = self.kg, spec.angle_increment, spec.n_beams
        ar = np.arange(kg)
        pc, h, rg = self.pc, self.h, self.radius[self.m:]
        rel = pc[None, :] - pc[:, None]  # (i, j): from robot i to robot j
        ang = np.angle(rel * h.conj()[:, None])  # bearing of j in i's frame
        kc = np.rint(ang / inc).astype(np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.arcsin(np.clip((rg[None, :] + 1e-6) / np.abs(rel), 0.0, 1.0)) / inc
        w[ar, ar] = 0.0
        W = int(np.ceil(np.nan_to_num(w).max())) + 1
        idx = (kc[..., None] + np.arange(-W, W + 1)) % nb  # (i, j, window) beam indices
        ii = np.broadcast_to(ar[:, None, None], idx.shape)
        r = ranges[ii, idx]
        fin = np.isfinite(r)
        beams = np.exp(1j * inc * idx)
        dist = np.abs(np.where(fin, r, 0.0) * (h[:, None, None] * beams) - rel[..., None])
        hit = fin & (dist <= rg[None, :, None] + 1e-6) & (r >= self.config.lidar_team_keep_within)
        hit[ar, ar] = False
        if not hit.any():
            return ranges
        out = ranges.copy()
        out[ii[hit], idx[hit]] = np.inf
        return out

    def _body_positions(self) -> np.ndarray:
        """(n,) complex body positions in internal order."""
        if not self.kg:
            return self.Zc0.copy()
        if not self.m:
            return self.pc
        return np.concatenate((self.Zc0[:self.m], self.pc))

    def _checks(self):
        cfg = self.config
        t = self.t
        hook = self.formation is not None
        need_dist = (self._any_goals or cfg.stuck_window > 0 or (cfg.stop_on_goal and t >= self.ref_duration - 1e-9)
                     or (hook and self._fdone))
        if need_dist:
            R = self._rows(min(self.k, self.n_steps))
            tgt = R[0] + self._offsets
            dvec = self.Z[0] - tgt
            dist = np.sqrt((dvec * dvec).sum(axis=1))
            if self._any_goals:
                adv = self.has_goals & (dist < cfg.goal_tolerance) & (self.goal_idx < self._last_goal)
                if adv.any():
                    self.goal_idx[adv] += 1
                    dist = np.where(adv, np.inf, dist)  # distance to the new waypoint is measured next step
                    self._best[adv] = np.inf  # and its stuck timer restarts
        if cfg.collision != "off":
            self._collisions(t)
            if self.status is not None:
                return
        if hook and self._fimp_since is not None and t - self._fimp_since >= cfg.impassable_hold - 1e-9:
            self.status = "impassable"
            self.message = (f"the formation hook has reported the way ahead impassable since t = {self._fimp_since:.2f} s "
                            "(narrower than the formation can become); re-plan another route")
            return
        if need_dist and cfg.stop_on_goal:
            if hook:
                ref_rest = self._fdone
            else:
                ref_rest = t >= self.ref_duration - 1e-9 or bool(self.has_goals.all())
            at_goal = ref_rest and bool(np.all(self.goal_idx == self._last_goal)) and bool(np.all(dist < cfg.goal_tolerance))
            if at_goal:
                if self._goal_since is None:
                    self._goal_since = t
                if t - self._goal_since >= cfg.goal_hold - 1e-9:
                    self.status, self.message = "goal", f"every agent within {cfg.goal_tolerance} m of its goal"
                    return
            else:
                self._goal_since = None
        if cfg.stuck_window > 0:
            reset = (dist < self._best - cfg.stuck_threshold) | np.isinf(self._best)
            self._best = np.where(reset, dist, self._best)
            self._t_best = np.where(reset, t, self._t_best)
            stuck = (t - self._t_best > cfg.stuck_window) & (dist >= cfg.goal_tolerance)
            if stuck.any():
                who = [self.ids_int[i] for i in np.flatnonzero(stuck)]
                self.status = "stuck"
                self.message = (f"agent(s) {', '.join(who)} did not get {cfg.stuck_threshold} m closer to the goal "
                                f"within {cfg.stuck_window} s")
                return
        if self.k >= self.n_steps:
            self.status, self.message = "timeout", f"t_max = {cfg.t_max} s reached"

    def _collisions(self, t):
        B = None
        if self.moving:
            self._moving_collisions(t)
        if self._has_obstacles:
            B = self._body_positions()
            # a body moves at most |B - B_last| closer to any obstacle: while every such lower bound stays above
            # both 0 and the minimum clearance so far, no agent can touch an obstacle or set a new minimum,
            # and the exact evaluation is skipped (the result is the same as evaluating every step)
            lb = self._clear_last - self._clearance.lipschitz * np.abs(B - self._clear_at)
            if lb.min() > max(self.min_clearance, 0.0):
                return self._pair_collisions(t, B)
            clear = self._clearance(B) - self.radius
            self._clear_last, self._clear_at = clear, B.copy()
            self._in_obst = self._count_contacts(t, clear, self._in_obst, "obstacle")
        self._pair_collisions(t, B)

    def _count_contacts(self, t, clear, was_inside, kind: str):
        """Fold body clearances into ``min_clearance``; count and record the bodies that just came into contact
        (collision events of ``kind``); returns who is in contact now."""
        self.min_clearance = min(self.min_clearance, float(clear.min()))
        inside = clear <= 0.0
        new = inside & ~was_inside
        if new.any():
            who = tuple(self.ids_int[i] for i in np.flatnonzero(new))
            self.collisions += int(new.sum())
            self.events.append((round(t, 6), kind, who))
        return inside

    def _moving_collisions(self, t):
        """Bodies against the moving discs at ``t`` (their clearance counts in ``min_clearance``)."""
        B = self._body_positions()
        c = np.array([complex(*d.position(t)) for d in self.moving])
        r = np.array([d.radius for d in self.moving])
        clear = (np.abs(B[:, None] - c[None, :]) - r[None, :]).min(axis=1) - self.radius
        self._in_moving = self._count_contacts(t, clear, self._in_moving, "moving")

    def _pair_collisions(self, t, B):
        if len(self._pair_i):
            src = self._pair_src
            B = self.pc if src == "g" else (self.Zc0[:self.m] if src == "q" else self._body_positions())
            gaps = np.abs(B[self._pair_i] - B[self._pair_j]) - self._pair_rsum
            gmin = float(_min_reduce(gaps))
            if gmin < self.min_separation:
                self.min_separation = gmin
            if gmin <= 0.0 or self._any_pair_hit:
                hit = gaps <= 0.0
                new = hit & ~self._in_pair
                self._in_pair = hit
                self._any_pair_hit = bool(hit.any())
                if new.any():
                    off = self.m if src == "g" else 0
                    for q in np.flatnonzero(new):
                        i, j = self._pair_i[q] + off, self._pair_j[q] + off
                        self.events.append((round(t, 6), "agent", (self.ids_int[i], self.ids_int[j])))
                    self.collisions += int(new.sum())
        if self.collisions and self.config.collision == "stop":
            last = self.events[-1]
            self.status = "collision"
            self.message = f"collision ({last[1]}) of {', '.join(last[2])} at t = {last[0]:.2f} s"

    # ----------------------------------------------------------------- run
    def run(self, progress=None) -> SimResult:
        """Run to the end; ``progress(fraction)`` is called about 100 times.  Returns the :class:`SimResult`."""
        t0 = _time.perf_counter()
        every = max(1, self.n_steps // 100)
        step = self.step
        if progress is None:
            while step():
                pass
        else:
            while step():
                if self.k % every == 0:
                    progress(self.k / self.n_steps)
            progress(1.0)
        if self.rec_n == 0 or self._rt[self.rec_n - 1] < self.t - 1e-12:
            self._record_final()
        return self._result(_time.perf_counter() - t0)

    def _record_final(self):
        """Record the state at t_end (the last command is repeated)."""
        j = self.rec_n
        self._rt[j] = self.t
        self._rZ[j] = self.Z
        if self.m:
            self._ru[j] = self.uq
            self._rz[j] = self.zq
        if self.kg:
            self._rp[j] = self.pc
            self._rh[j] = self.h
            self._rvw[j, :, 0] = self.v
            self._rvw[j, :, 1] = self.w
        if self._rR is not None:
            self._rR[j] = self._rows(min(self.k, self.n_steps))
        if self._rD is not None:
            self._rD[j] = self._D[0:2]
            self._rG[j] = self._gi
            self._rH[j] = self.zq_cmd
        if self._rZn is not None:
            self._rZn[j] = self.Z
        self.rec_n = j + 1

    def recordings(self) -> dict:
        """The recorded arrays (team order), as in :class:`SimResult`.

        Only the state is stored per step; local errors and sliding variables
        are recomputed here, batched over time, with the same law functions
        the loop used (so they are the values the controller acted on).
        """
        T, m, kg, n = self.rec_n, self.m, self.kg, self.team.n
        ctrl, model = self.controller, self.model
        to8 = lambda a: a.transpose(0, 2, 1, 3).reshape(a.shape[0], a.shape[2], 8)  # noqa: E731  (T, n, 8)
        Z = to8(self._rZ[:T])  # true state, columns [p, v, θ_eq, u]
        Zs = Z if self._rZn is None else to8(self._rZn[:T])  # what the controllers saw
        times = self._rt[:T].copy()
        if self._rR is not None:
            R = to8(self._rR[:T])
        else:
            idx = np.minimum(np.rint(times / self.config.dt).astype(int), self.n_steps)
            R = self._R[idx][:, None, :]
        if self._rD is None:  # one graph and constant offsets: broadcast
            MA, bcol, invg, inv_gcb = self._MA[None], self._bcol[None], self._invg[None], self._inv_gcb[None]
            D8 = self._D8[None]
            offsets = np.broadcast_to(self._offsets[None], (T, n, 2))
        else:  # a formation hook: the graph and offsets of every sample
            gi = self._rG[:T]
            stack = lambda k: np.stack([g[k] for g in self._graph_list])[gi]  # noqa: E731
            MA, bcol, invg, inv_gcb = stack(0), stack(1), stack(2), stack(3)
            D8 = np.zeros((T, n, 8))
            D8[:, :, 0:2] = self._rD[:T, 0]
            D8[:, :, 2:4] = self._rD[:T, 1]
            offsets = self._rD[:T, 0]
        bR = bcol * R
        Y = np.matmul(MA, Zs - D8)
        E = Y[:, :n] - bR
        F = Y[:, n:]
        S = np.zeros((T, n, 2))
        positions = np.zeros((T, n, 2))
        z = np.zeros((T, n))
        headings = np.zeros((T, n))
        vel = np.zeros((T, n, 2))
        cmd = np.zeros((T, n, 2))
        tilt = np.zeros((T, n, 2))
        sat = np.zeros((T, n), dtype=bool)
        if m and T:
            law = quad_smc if ctrl.kind == "smc" else quad_tsmc
            f2 = lambda a: a.reshape(T * m, 2)  # noqa: E731
            ig = np.broadcast_to(inv_gcb, (T, m, 1)).reshape(T * m, 1)
            _, sq = law(f2(E[:, :m, 0:2]), f2(E[:, :m, 2:4]), f2(E[:, :m, 4:6]), f2(Zs[:, :m, 4:6]), None,
                        f2(model.c_A * F[:, :m, 4:6] + model.c_B * F[:, :m, 6:8] + bR[:, :m, 6:8]), ctrl.quad, model,
                        inv_gain=ig)
            S[:, :m] = sq.reshape(T, m, 2)
            positions[:, :m] = Z[:, :m, 0:2]
            vel[:, :m] = Z[:, :m, 2:4]
            tilt[:, :m] = Z[:, :m, 4:6]
            z[:, :m] = self._rz[:T]
            cmd[:, :m] = self._ru[:T]
        if kg and T:
            p = self._rp[:T]
            h = self._rh[:T]
            raw = self._rvw[:T]
            vs = np.minimum(np.maximum(raw[..., 0], -self.vmax), self.vmax)
            ws = np.minimum(np.maximum(raw[..., 1], -self.wmax), self.wmax)
            positions[:, m:, 0] = p.real
            positions[:, m:, 1] = p.imag
            headings[:, m:] = np.angle(h)
            vh = vs * h
            vel[:, m:, 0] = vh.real
            vel[:, m:, 1] = vh.imag
            cmd[:, m:, 0] = vs
            cmd[:, m:, 1] = ws
            sat[:, m:] = (vs != raw[..., 0]) | (ws != raw[..., 1])
            if ctrl.kind == "smc":
                S[:, m:] = E[:, m:, 0:2]
            else:
                Zc = np.ascontiguousarray(Z[:, m:, 0:6]).view(complex)  # formation point, velocity, θ_eq
                v_prev = (Zc[..., 1] * h.conj()).real
                Dd = np.ascontiguousarray(Zs[:, m:, 0:6] - E[:, m:, 0:6] * invg[:, m:]).view(complex)
                hk = {}
                if self._HW is not None:  # the θ_d, ω_d the loop used at each recorded step
                    ki = np.minimum(np.rint(times / self.config.dt).astype(int), self.n_steps)
                    hk = {"heading_d": np.repeat(self._HW[0][ki], kg), "omega_d": np.repeat(self._HW[1][ki], kg)}
                _, _, sg, xe = ground_tsmc_complex(p.ravel(), h.ravel(), v_prev.ravel(), Dd[..., 0].ravel(),
                                                   Dd[..., 1].ravel(), model.g * Dd[..., 2].ravel(), ctrl.ground, **hk)
                S[:, m:, 0] = sg.reshape(T, kg)
                S[:, m:, 1] = xe.reshape(T, kg)
        targets = np.broadcast_to(R[..., 0:2] + offsets, (T, n, 2)).copy()
        fe = Z[:, :, 0:2] - targets
        hc = np.zeros((T, n))
        if m:
            hc[:, :m] = self._rH[:T] if self._rH is not None else self.zq_cmd[None]
        out = {"times": times, "positions": positions, "z": z, "headings": headings, "velocities": vel,
               "commands": cmd, "local_errors": np.ascontiguousarray(E[:, :, 0:2]), "sliding": S, "tilt": tilt,
               "formation_errors": fe, "targets": targets, "saturated": sat, "offsets": np.array(offsets),
               "height_commands": hc}
        ip = self.inv_perm
        for key, a in out.items():
            if a.ndim >= 2:
                a = a[:, ip]
            a.setflags(write=False)
            out[key] = a
        return out

    def _result(self, wall: float) -> SimResult:
        rec = self.recordings()
        T = len(rec["times"])
        cfg = self.config
        terr = team_error(rec["formation_errors"])
        tc = convergence_time(rec["times"], terr, cfg.convergence_tolerance)
        quad = np.array([not a.is_ground for a in self.team.agents])
        if quad.any():
            pitch = float(np.degrees(np.abs(rec["tilt"][:, quad, 0]).max()))
            roll = float(np.degrees(np.abs(rec["tilt"][:, quad, 1]).max()))
            peak = max(pitch, roll)
            exceeded = peak > math.degrees(self.model.tilt_limit)
        else:
            pitch = roll = peak = None
            exceeded = False
        lengths = path_lengths(rec["positions"])
        metrics = Metrics(
            converged=tc is not None, convergence_tolerance_m=cfg.convergence_tolerance, convergence_time_s=tc,
            rms_error_m=rms_after(rec["times"], rec["formation_errors"], tc),
            final_error_m=float(terr[-1]) if T else math.nan, max_error_m=float(terr.max()) if T else math.nan,
            peak_roll_deg=roll, peak_pitch_deg=pitch, peak_tilt_deg=peak, tilt_exceeded=bool(exceeded),
            saturated_commands=int(rec["saturated"].sum()), collisions=int(self.collisions),
            min_clearance_m=None if not math.isfinite(self.min_clearance) else self.min_clearance,
            min_separation_m=None if not math.isfinite(self.min_separation) else self.min_separation,
            path_length_m={a.id: float(x) for a, x in zip(self.team.agents, lengths)},
        )
        return SimResult(
            status=self.status or "timeout", message=self.message, t_end=self.t, steps=self.k, wall_time_s=wall,
            dt=cfg.dt, ids=self.team.ids, types=tuple(a.type for a in self.team.agents),
            controller=self.controller.to_dict(), reference_at_rest=self._reference_at_rest(),
            metrics=metrics, events=tuple(self.events), formation=self._formation_report(), **rec)

    def _reference_at_rest(self) -> bool:
        if self.formation is not None and (self._fdone or self._Rf is not None):
            return self._fdone
        return bool(self.t >= self.ref_duration - 1e-9)

    def _formation_report(self):
        rep = getattr(self.formation, "report", None)
        return rep() if callable(rep) else None


def simulate(team: Team, controller: ControllerConfig | str = "tsmc", reference=None, **kwargs) -> SimResult:
    """Build a :class:`Simulation` and run it (keyword arguments as for :class:`Simulation`, plus ``progress``)."""
    progress = kwargs.pop("progress", None)
    return Simulation(team, controller, reference, **kwargs).run(progress=progress)


# ------------------------------------------------------------ scenarios
def simulation_from_scenario(scenario, controller: str = "tsmc", *, seed: int | None = None,
                             sim_overrides: Mapping | None = None, controller_overrides: Mapping | None = None,
                             disturbance: Disturbance | None = None, avoidance=None, lidar=None,
                             reference_speed: float | None = None, formation=None) -> Simulation:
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
      then ``controller_overrides`` / ``sim_overrides``;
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
    ctrl_over = dict(scenario.section("controller"))
    ctrl_over.update(controller_overrides or {})
    ctrl = make_controller(controller, ctrl_over)
    base = {} if seed is None else {"seed": seed}
    sim_over = dict(scenario.section("sim"))
    sim_over.update(sim_overrides or {})
    if seed is not None:
        sim_over["seed"] = seed
    config = SimConfig.from_overrides(sim_over, **base)
    team = Team(agents=agents, graph=graph, offsets=offsets, goals=goals)
    return Simulation(team, ctrl, reference, world=scenario.world, config=config, disturbance=disturbance,
                      avoidance=avoidance, lidar=lidar, formation=formation, moving=getattr(scenario, "moving", ()))

