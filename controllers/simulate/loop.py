"""The closed loop: :class:`Simulation` (setup, the per-step control + plant update, the run) and
:func:`simulate`.  The stop tests, recording, sensing and hook calls are mixed in from
:mod:`.stops`, :mod:`.recorder`, :mod:`.sensing` and :mod:`.hooks`; the step order is described in
:mod:`controllers.simulate`."""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np

from maps.kinematics import arc_complex, series_ok
from maps.world import has_obstacles

from ..errors import ControllerValueError, InvalidCommandError
from ..graph import CommGraph
from ..models import (AltitudePID, Disturbance, QuadrotorModel, SensorNoise, altitude_step, sample_disturbance,
                      saturate_unicycle)
from ..reference import PointReference, reference_duration, sample_heading, sample_reference
from ..sliding_mode import ControllerConfig, ground_smc_complex, ground_tsmc_complex, make_controller, quad_smc, quad_tsmc
from .config import SimConfig, Team
from .hooks import HooksMixin
from .recorder import RecorderMixin
from .result import SimResult
from .sensing import Clearance, SensingMixin
from .stops import StopTestsMixin

__all__ = ["Simulation", "StepConstants", "simulate"]

_add_reduce, _dot = np.add.reduce, np.dot  # skip the ndarray-method wrappers

# -------------------------------------------------------------- simulation
@dataclass(frozen=True, slots=True)
class StepConstants:
    """What :meth:`Simulation.step` reads every step, fixed while one graph is active (internal agent order:
    quadrotors first).  Scalars are 0-d arrays: cheaper numpy operands than Python floats."""

    m: int
    """Number of quadrotors (rows :m)."""
    kg: int
    """Number of 2WMRs (rows m:)."""
    n: int
    """Team size m + kg."""
    MA: np.ndarray
    """(2n, n) [M; A] of the active graph: one product gives M x̃ and A x̃."""
    D: np.ndarray
    """(4, n, 2) desired offsets and their rates in the layout of Z (the simulator's array, written in place)."""
    bcol: np.ndarray
    """(n, 1) pinning gains b_i."""
    inv_gcb: np.ndarray
    """(m, 1) 1 / (γ_i c_B) of the quadrotors."""
    invg_g: np.ndarray
    """(kg, 1) 1 / γ_i of the 2WMRs."""
    Phi_aug: np.ndarray
    """(3, 4) [Φ | Γ_u] of the quadrotor axis ZOH."""
    Gd: np.ndarray
    """(3, 1) disturbance input of the ZOH."""
    cA: np.ndarray
    cB: np.ndarray
    """0-d quadrotor model constants c_A, c_B."""
    dt: np.ndarray
    halfdt: np.ndarray
    """[s] 0-d dt and dt / 2."""
    gc: np.ndarray
    """[m/s²] 0-d complex g (no cast in the complex TSMC product)."""
    vmax: np.ndarray
    nvmax: np.ndarray
    wmax: np.ndarray
    nwmax: np.ndarray
    """(kg,) 2WMR limits ±v_max [m/s], ±ω_max [rad/s]."""
    quad_law: object
    """quad_smc or quad_tsmc."""
    smc: bool
    """The 2WMRs use the SMC (hand-point) law."""
    qprm: object
    gprm: object
    """Quadrotor and 2WMR law parameters."""
    model: object
    """The :class:`~controllers.models.QuadrotorModel`."""
    use_hand: bool
    """The 2WMR formation point is its hand point."""
    L: np.ndarray
    """[m] 0-d hand-point distance (0 without the hand point)."""
    series_ok: bool
    """|ω_max dt / 2| < 0.05 for every 2WMR: :func:`maps.kinematics.arc_complex` may use its sinc series."""


class Simulation(SensingMixin, StopTestsMixin, RecorderMixin, HooksMixin):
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
        self._has_obstacles = has_obstacles(world)
        self._clearance = Clearance(world) if self._has_obstacles else None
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
        self._reset_stops()  # collision, goal and stuck bookkeeping (.stops)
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
        """The :class:`StepConstants` of the active graph (rebuilt when a formation hook switches graphs)."""
        cfg, model, ctrl = self.config, self.model, self.controller
        m, kg = self.m, self.kg
        dt = cfg.dt
        c = lambda x: np.array(float(x))  # noqa: E731
        Phi_aug = np.zeros((3, 4))
        Phi_aug[:, :3] = self._Phi
        Phi_aug[:, 3] = self._Gu[:, 0]
        self._fast = StepConstants(
            m=m, kg=kg, n=m + kg, MA=self._MA, D=self._D, bcol=self._bcol, inv_gcb=self._inv_gcb,
            invg_g=self._invg[m:].copy(), Phi_aug=Phi_aug, Gd=self._Gd.copy(), cA=c(model.c_A), cB=c(model.c_B),
            dt=c(dt), halfdt=c(0.5 * dt), gc=np.array(complex(model.g)), vmax=self.vmax, nvmax=-self.vmax,
            wmax=self.wmax, nwmax=-self.wmax, quad_law=quad_smc if ctrl.kind == "smc" else quad_tsmc,
            smc=ctrl.kind == "smc", qprm=ctrl.quad, gprm=ctrl.ground, model=model, use_hand=self.use_hand,
            L=c(self._L), series_ok=kg == 0 or series_ok(self.wmax, dt))

    def step(self) -> bool:
        """Advance one control step; returns False once the run has ended (status set)."""
        if self.status is not None:
            return False
        c = self._fast
        m, kg, n = c.m, c.kg, c.n
        k = self.k
        Z = self.Z
        if self._noise_on:
            Z = self._noisy(Z)
        if self.formation is not None:
            self._formation_step()  # a graph it switches is used from the next step on (c is this step's)
            R = self._rows(k)
        else:
            R = self._R4[k] if not self._any_goals else self._rows(k)
        # communicated θ̇_j = c_A θ_j + c_B u_j: Z[3] holds each quadrotor's last command u_j (0 for
        # 2WMRs), so Σ a_ij θ̇_j = c_A (A θ)_i + c_B (A u)_i comes out of the same product
        bR = c.bcol * R
        Y = np.matmul(c.MA, Z - c.D)  # (4, 2n, 2): rows :n are M x̃, rows n: are A x̃
        E = Y[:, :n] - bR  # local errors [e_p, e_v, e_θ, ·], each (n, 2) block contiguous
        chk = 0.0
        vc = wc = None
        if m:
            model = c.model
            u, sq = c.quad_law(E[0, :m], E[1, :m], E[2, :m], Z[2, :m], None,
                               c.cA * Y[2, n:n + m] + c.cB * Y[3, n:n + m] + bR[3, :m], c.qprm, model,
                               inv_gain=c.inv_gcb)
            if model.u_max < math.inf:
                u = np.clip(u, -model.u_max, model.u_max)
            chk = _add_reduce(u, None)  # only its finiteness is used (NaN / inf anywhere -> non-finite)
            self.uq = u
        if kg:
            invg_g = c.invg_g
            if c.smc:
                vc, wc, sg = ground_smc_complex(E[0, m:], Y[1, n + m:] + bR[1, m:], invg_g, self.h, c.gprm)
                pd = None
            else:
                Dd = (Z[0:3, m:] - E[0:3, m:] * invg_g).view(complex)  # desired [p, v, a/g], (3, k, 1)
                pd = Dd[0, :, 0]
                if self._HW is None:
                    vc, wc, sg, xe = ground_tsmc_complex(self.pc, self.h, self.v, pd, Dd[1, :, 0],
                                                         c.gc * Dd[2, :, 0], c.gprm)  # complex 0-d g: no cast
                else:  # heading-aware reference: θ_d, ω_d of step k
                    vc, wc, sg, xe = ground_tsmc_complex(self.pc, self.h, self.v, pd, Dd[1, :, 0],
                                                         c.gc * Dd[2, :, 0], c.gprm, heading_d=self._HW[0][k],
                                                         omega_d=self._HW[1][k])
            if self.avoidance is not None:
                if pd is None:
                    pd = (Z[0, m:] - E[0, m:] * invg_g).view(complex)[:, 0]
                dv, dw = self._avoid(pd - (self._L * self.h if c.use_hand else 0.0))
                vc = vc + dv
                wc = wc + dw
            vs = np.minimum(np.maximum(vc, c.nvmax), c.vmax)
            ws = np.minimum(np.maximum(wc, c.nwmax), c.wmax)
            chk = chk + (_dot(vs, vs) + _dot(ws, ws))
        if not math.isfinite(chk):
            self._reject(vc, wc)
        if k % self._rec_every == 0:  # the state at t_k with the command applied over [t_k, t_k+1)
            self._record(Z, vc, wc, R)
        # ---- plants
        if m:
            Zq = self._Zq
            Zq[3] = u.reshape(-1)
            Xn = c.Phi_aug @ Zq  # exact ZOH: [p, v, θ]⁺ = Φ [p, v, θ] + Γ_u u, all quadrotors and axes at once
            if self._dist is not None:
                Xn += c.Gd * self._dist[k]
            Zq[0:3] = Xn
            if self._alt_active:
                self._altitude(self.config.dt)
        if kg:
            # exact arc for (v, ω) held over dt (the sinc series while |ω dt / 2| < 0.05)
            pc, h = arc_complex(self.pc, self.h, vs, ws, c.dt, series=c.series_ok, half_dt=c.halfdt)
            if k & 63 == 63:
                h = h / np.abs(h)
            self.pc, self.h, self.v, self.w = pc, h, vs, ws
            if c.use_hand:
                L = c.L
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
        self._heights_changed()  # the collision pair set (.stops)
        if np.all(np.abs(self.zq_cmd - self.zq) < 1e-9) and np.all(np.abs(self.zq_dot) < 1e-9):
            self._alt_active = False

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

def simulate(team: Team, controller: ControllerConfig | str = "tsmc", reference=None, **kwargs) -> SimResult:
    """Build a :class:`Simulation` and run it (keyword arguments as for :class:`Simulation`, plus ``progress``)."""
    progress = kwargs.pop("progress", None)
    return Simulation(team, controller, reference, **kwargs).run(progress=progress)
