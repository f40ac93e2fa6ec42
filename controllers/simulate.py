"""Fixed-step closed-loop simulator for heterogeneous teams (quadrotors + 2WMRs).

One :class:`Simulation` advances every agent at once with array operations
(no per-agent objects in the loop).  Per control step ``t_k = k dt``:

1. every agent's *communicated* state (formation point p, velocity v,
   θ-equivalent and θ̇) is assembled into ``(n, 2)`` arrays.  A quadrotor's
   formation point is its horizontal position; a 2WMR's is its hand point
   under SMC (the controlled point) and its centre under TSMC.  Neighbours'
   θ̇ and a 2WMR's velocity come from the previous step's commands (one
   control period of communication delay, which also avoids an algebraic
   loop).  2WMR θ-equivalents are dropped (see :mod:`controllers.sliding_mode`);
2. local errors ``e = M (x - δ) - b x_VL`` for position, velocity and θ;
3. the quadrotor law (both axes, all quadrotors) and the 2WMR law;
4. optional avoidance hook ``(Δv, Δω)`` for the 2WMRs (added before the plant
   saturates), fed with LiDAR scans re-cast every ``scan_period``;
5. the plants: exact ZOH for the quadrotor axes (with disturbance), altitude
   PID, exact unicycle arcs with saturation (NaN commands raise);
6. recording (every ``record_every`` steps), then the stop tests at
   ``t_{k+1}``: collision (agent–obstacle by the world's signed distance
   minus the body radius; agent–agent by body radii, quadrotors only against
   quadrotors within ``z_separation``), goal (reference at rest and every
   agent within ``goal_tolerance`` of its target for ``goal_hold``), stuck
   (distance to target not improved by ``stuck_threshold`` within
   ``stuck_window``), timeout.

The virtual leader is sampled over the whole horizon before the loop (it does
not depend on the state), as are the disturbances, so a run is deterministic
for a given seed.

Avoidance protocol (the APF module implements it)::

    scan_period: float   # [s] period of new LiDAR scans (0.2 at 5 Hz); 0 -> every step
    needs_scan: bool     # True -> ranges (N_ground, 360) from maps.raycast are supplied
    def reset(self, n: int) -> None
    def __call__(self, t, poses (N,3), v (N,), goals (N,2), ranges (N,360) | None) -> (dv (N,), dw (N,))

``goals`` are the 2WMRs' current desired points (their target, or the
neighbours' consensus point when following a formation).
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
from .reference import PointReference, WaypointReference, reference_duration, reference_from_dict, sample_reference
from .sliding_mode import ControllerConfig, ground_smc_complex, ground_tsmc_complex, make_controller, quad_smc, quad_tsmc

__all__ = ["SimConfig", "Team", "Simulation", "SimResult", "simulate", "simulation_from_scenario", "STATUSES"]

STATUSES = ("goal", "timeout", "collision", "stuck")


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

    def __post_init__(self):
        for f, lo in (("dt", 0.0), ("t_max", 0.0), ("goal_tolerance", 0.0), ("z_separation", 0.0),
                      ("stuck_threshold", 0.0), ("convergence_tolerance", 0.0)):
            v = float(getattr(self, f))
            if not math.isfinite(v) or v <= lo:
                raise ControllerValueError(f"SimConfig.{f} must be a positive finite number, got {getattr(self, f)!r}")
            object.__setattr__(self, f, v)
        for f in ("goal_hold", "stuck_window"):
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
    """(t, kind, ids) collision events."""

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
        if arrays:
            step = max(1, int(math.ceil(len(self.times) / max(1, max_samples))))
            for name in ("times", "positions", "z", "headings", "velocities", "commands", "local_errors", "sliding",
                         "tilt", "formation_errors", "targets"):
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
    passed to ``maps.raycast.scan`` as its spec.

    Internally agents are ordered quadrotors first, then 2WMRs (slices instead
    of index arrays); every array handed out (results, ``poses``) is in the
    team's order.
    """

    def __init__(self, team: Team, controller: ControllerConfig | str = "tsmc", reference=None, *, world=None,
                 config: SimConfig | None = None, model: QuadrotorModel | None = None,
                 altitude: AltitudePID | None = None, disturbance: Disturbance | None = None,
                 noise: SensorNoise | None = None, avoidance=None, lidar=None):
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
        self.reset()

    # ---------------------------------------------------------------- setup
    def reset(self) -> None:
        """Put every agent back at its start; resample the reference and disturbances (same seed -> same run)."""
        cfg, team, model = self.config, self.team, self.model
        n, m, kg, perm = team.n, self.m, self.kg, self.perm
        agents = [team.agents[i] for i in perm]
        self._agents_int = agents
        self.rng = np.random.default_rng(cfg.seed)
        self.n_steps = int(math.floor(cfg.t_max / cfg.dt + 1e-9))
        ts = np.arange(self.n_steps + 1) * cfg.dt
        P, V, A, J = sample_reference(self.reference, ts)
        g = model.g
        self._R = np.concatenate((P, V, A / g, J / g), axis=1)  # (T+1, 8) VL rows [p, v, θ_eq, θ̇_eq]
        self._R4 = np.ascontiguousarray(self._R.reshape(-1, 4, 1, 2))  # per step (4, 1, 2), broadcast over agents
        self.ref_duration = reference_duration(self.reference)
        self._dist = sample_disturbance(self.disturbance, ts, m, self.rng)
        if self._dist is not None:
            self._dist = np.ascontiguousarray(self._dist.reshape(len(ts), 2 * m))
        Phi, Gu, Gd = model.discretise(cfg.dt)
        self._Phi, self._Gu, self._Gd = Phi, Gu.reshape(3, 1), Gd.reshape(3, 1)
        graph = team.graph
        Mp = graph.M[np.ix_(perm, perm)]
        Ap = graph.adjacency[np.ix_(perm, perm)]
        self._MA = np.ascontiguousarray(np.vstack((Mp, Ap)))
        b = graph.pinning[perm]
        self._b = b
        self._bcol = b.reshape(-1, 1).copy()
        gamma = graph.gamma[perm]
        self._gamma = gamma
        self._invg = (1.0 / gamma).reshape(-1, 1)
        self._inv_gcb = (1.0 / (gamma[:m] * model.c_B)).reshape(-1, 1)
        self._cAcB = model.c_A / model.c_B
        self._D8 = np.zeros((n, 8))
        self._D8[:, 0:2] = team.offsets[perm]
        self._D = np.ascontiguousarray(self._D8.reshape(n, 4, 2).transpose(1, 0, 2))  # (4, n, 2) layout of Z
        self._offsets = team.offsets[perm]
        # communicated state Z = [p, v, θ_eq, θ̇_eq] (x, y pairs) and its complex view
        # Z[q, i, axis] with q = 0 position, 1 velocity, 2 θ-equivalent, 3 last quadrotor command u (2WMR: 0):
        # each (n, 2) block and each agent-kind sub-block is contiguous (strided views cost numpy ~2.5x per op)
        self.Z = np.zeros((4, n, 2))
        self.Zc0 = self.Z[0].view(complex)[:, 0]  # positions x + iy
        self.Zc1 = self.Z[1].view(complex)[:, 0]  # velocities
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
        self._any_pair_hit = False
        self._in_pair = np.zeros(len(self._pair_i), dtype=bool)
        self._in_obst = np.zeros(n, dtype=bool)
        self.collisions = 0
        self.events: list = []
        self.min_clearance = math.inf
        self.min_separation = math.inf
        # goal / stuck bookkeeping
        self._best = np.full(n, np.inf)
        self._t_best = np.zeros(n)
        self._goal_since = None
        # avoidance
        self._ranges = None
        self._next_scan = 0.0
        if self.avoidance is not None:
            self.avoidance.reset(kg)
        self.k = 0
        self.t = 0.0
        self.status = None
        self.message = ""
        self._noise_on = self.noise is not None and self.noise.active
        self._rec_every = cfg.record_every
        self._alloc_recording()
        self._update_ground_comm()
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
        self._rR = np.zeros((T, 4, n, 2)) if self._any_goals else None
        self._rZn = np.zeros((T, 4, n, 2)) if (self.noise is not None and self.noise.active) else None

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
        """VL rows for step k in the layout of Z: (4, 1, 2) shared, or (4, n, 2) when agents have own goals."""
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
            chk = u.sum()
            self.uq = u
        if kg:
            if smc:
                vc, wc, sg = ground_smc_complex(E[0, m:], Y[1, n + m:] + bR[1, m:], invg_g, self.h, gprm)
                pd = None
            else:
                Dd = (Z[0:3, m:] - E[0:3, m:] * invg_g).view(complex)  # desired [p, v, a/g], (3, k, 1)
                pd = Dd[0, :, 0]
                vc, wc, sg, xe = ground_tsmc_complex(self.pc, self.h, self.v, pd, Dd[1, :, 0], g * Dd[2, :, 0], gprm)
            if self.avoidance is not None:
                if pd is None:
                    pd = (Z[0, m:] - E[0, m:] * invg_g).view(complex)[:, 0]
                dv, dw = self._avoid(pd - (self._L * self.h if use_hand else 0.0))
                vc = vc + dv
                wc = wc + dw
            vs = np.minimum(np.maximum(vc, nvmax), vmax)
            ws = np.minimum(np.maximum(wc, nwmax), wmax)
            chk = chk + (vs @ vs + ws @ ws)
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
        k += 1
        self.k = k
        self.t = k * self.config.dt
        self._checks()
        return self.status is None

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
        before = (self._pair_src, self._pair_i.tolist(), self._pair_j.tolist())
        self._can = self._can_collide()
        if before != (self._pair_src, self._pair_i.tolist(), self._pair_j.tolist()):
            self._in_pair = np.zeros(len(self._pair_i), dtype=bool)  # new pair set: onsets restart
            self._any_pair_hit = False
        if np.all(np.abs(self.zq_cmd - self.zq) < 1e-9) and np.all(np.abs(self.zq_dot) < 1e-9):
            self._alt_active = False

    def _avoid(self, goals_c):
        av = self.avoidance
        ranges = None
        if getattr(av, "needs_scan", False):
            period = float(getattr(av, "scan_period", 0.0) or 0.0)
            if self._ranges is None or period <= 0 or self.t >= self._next_scan - 1e-12:
                self._ranges = self._scan()
                self._next_scan = self.t + period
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
        spec = self.lidar if self.lidar is not None else raycast.LidarSpec()
        return raycast.scan(poses, self.world, spec, others, self_index=np.arange(self.kg))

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
        need_dist = self._any_goals or cfg.stuck_window > 0 or (cfg.stop_on_goal and t >= self.ref_duration - 1e-9)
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
        if need_dist and cfg.stop_on_goal:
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
        if self._has_obstacles:
            B = self._body_positions()
            pts = np.stack((B.real, B.imag), axis=1)
            clear = self.world.distance(pts) - self.radius
            self.min_clearance = min(self.min_clearance, float(clear.min()))
            inside = clear <= 0.0
            new = inside & ~self._in_obst
            self._in_obst = inside
            if new.any():
                who = tuple(self.ids_int[i] for i in np.flatnonzero(new))
                self.collisions += int(new.sum())
                self.events.append((round(t, 6), "obstacle", who))
        if len(self._pair_i):
            src = self._pair_src
            B = self.pc if src == "g" else (self.Zc0[:self.m] if src == "q" else self._body_positions())
            gaps = np.abs(B[self._pair_i] - B[self._pair_j]) - self._pair_rsum
            gmin = float(gaps.min())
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
        bR = self._bcol[None] * R
        Y = np.matmul(self._MA[None], Zs - self._D8[None])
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
            ig = np.broadcast_to(self._inv_gcb[None], (T, m, 1)).reshape(T * m, 1)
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
                Dd = np.ascontiguousarray(Zs[:, m:, 0:6] - E[:, m:, 0:6] * self._invg[None, m:]).view(complex)
                _, _, sg, xe = ground_tsmc_complex(p.ravel(), h.ravel(), v_prev.ravel(), Dd[..., 0].ravel(),
                                                   Dd[..., 1].ravel(), model.g * Dd[..., 2].ravel(), ctrl.ground)
                S[:, m:, 0] = sg.reshape(T, kg)
                S[:, m:, 1] = xe.reshape(T, kg)
        targets = np.broadcast_to(R[..., 0:2] + self._offsets[None], (T, n, 2)).copy()
        fe = Z[:, :, 0:2] - targets
        out = {"times": times, "positions": positions, "z": z, "headings": headings, "velocities": vel,
               "commands": cmd, "local_errors": np.ascontiguousarray(E[:, :, 0:2]), "sliding": S, "tilt": tilt,
               "formation_errors": fe, "targets": targets, "saturated": sat}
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
            controller=self.controller.to_dict(), reference_at_rest=bool(self.t >= self.ref_duration - 1e-9),
            metrics=metrics, events=tuple(self.events), **rec)


def simulate(team: Team, controller: ControllerConfig | str = "tsmc", reference=None, **kwargs) -> SimResult:
    """Build a :class:`Simulation` and run it (keyword arguments as for :class:`Simulation`, plus ``progress``)."""
    progress = kwargs.pop("progress", None)
    return Simulation(team, controller, reference, **kwargs).run(progress=progress)


# ------------------------------------------------------------ scenarios
def simulation_from_scenario(scenario, controller: str = "tsmc", *, seed: int | None = None,
                             sim_overrides: Mapping | None = None, controller_overrides: Mapping | None = None,
                             disturbance: Disturbance | None = None, avoidance=None, lidar=None,
                             reference_speed: float | None = None) -> Simulation:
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
      then ``controller_overrides`` / ``sim_overrides``.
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
    elif any(len(a.goals) for a in scenario.agents):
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
                      avoidance=avoidance, lidar=lidar)

