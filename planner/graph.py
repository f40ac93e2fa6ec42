"""Build the joint GPMP2 factor graph and its initial values.

One graph for all planned agents (any number, one common position dimension
``dim`` ∈ {2, 3}).  Per agent: start/goal priors, a GP prior per interval,
obstacle hinges at every support state and ``check_inter`` GP-interpolated
points per interval, optional speed limits.  Between agents: formation
factors (listed edges, interior support states) and separation hinges
(every pair, at the same check points as the obstacle cost).

**Factor modes** (``PlannerParams.factor_mode``) — same cost, different speed:

``"batched"`` (default)
    One ``CustomFactor`` per *group* of consecutive intervals carrying every
    obstacle check (support states, interpolated points, all spheres) of
    every agent, every pair's separation checks and the speed limits in
    those intervals; the callbacks share a cache that evaluates *all* checks
    of the graph in one vectorised numpy pass (:class:`BatchEvaluator`)
    whenever GTSAM asks for states it has not seen, so a callback is a
    lookup.  Linear factors (GP prior, priors, formation) are native GTSAM
    factors (no Python at all).  Why groups: GTSAM's Python binding copies
    the whole ``Values`` into every CustomFactor callback (measured: ~0.3 µs
    per stored state, so O(agents·N) per callback), so the number of
    callbacks — not the numpy work — dominates; grouping trades that against
    denser Jacobian blocks (:func:`auto_group`).  Merging the GP prior into
    the Python factor was not done: it is already native, merging would only
    add Python work.
``"interval"``
    The same factor layout, each callback evaluating its own interval.
``"naive"``
    One Python ``CustomFactor`` per check point and every factor (linear
    ones too) as a Python callback: the straightforward port of GPMP2 to
    Python, kept only as the benchmark baseline.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from . import keys as K
from .factors import base
from .factors.formation import formation_factor
from .factors.gp_prior import gp_prior_blocks, gp_prior_factor, gp_prior_linear_factor
from .factors.obstacle import check_coefficients, hinge, interpolate_positions, obstacle_error
from .factors.priors import state_prior_factor, state_prior_linear_factor
from .factors.separation import separation_error, separation_hinge
from .factors.velocity_limit import velocity_limit_error

__all__ = ["FACTOR_MODES", "INITIALISATIONS", "Layout", "BuiltGraph", "BatchEvaluator", "build_graph", "straight_line",
           "gp_mean_line", "initial_states", "values_to_states"]

FACTOR_MODES = ("batched", "interval", "naive")
INITIALISATIONS = ("route", "gp_mean", "constant_velocity")
_INACTIVE_RADIUS = -1e6  # padding sphere: clearance huge, hinge never active


@dataclass(frozen=True)
class Layout:
    """Index bookkeeping shared by the graph, the batch evaluator and the dense check."""

    n_agents: int
    n_support: int
    dim: int
    dt: float
    keys: np.ndarray
    """(A, n_support) int GTSAM keys."""
    check_interval: np.ndarray
    """(C,) interval index k of each check point of one agent (the last interval also checks t_N)."""
    check_start: np.ndarray
    """(n_support,) check points of interval k are ``check_start[k]:check_start[k+1]``."""
    coef: np.ndarray
    """(C, 4) interpolation coefficients of each check point (see planner.factors.obstacle)."""
    tau: np.ndarray
    """(C,) time of each check point within its interval [s]."""

    @property
    def D(self) -> int:
        return 2 * self.dim

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.n_support) * self.dt


def make_layout(n_agents: int, n_support: int, dim: int, dt: float, check_inter: int) -> Layout:
    n_int = n_support - 1
    tau_i, c_i = check_coefficients(dt, check_inter)
    tau_e, c_e = check_coefficients(dt, check_inter, include_end=True)
    T = len(tau_i)
    coef = np.concatenate([np.tile(c_i, (n_int - 1, 1)), c_e])
    tau = np.concatenate([np.tile(tau_i, n_int - 1), tau_e])
    interval = np.concatenate([np.repeat(np.arange(n_int - 1), T), np.full(T + 1, n_int - 1)])
    start = np.append(np.arange(n_int) * T, n_int * T + 1)
    keys = np.array([[K.state_key(a, k) for k in range(n_support)] for a in range(n_agents)], dtype=np.int64)
    for arr in (coef, tau, interval, start, keys):
        arr.setflags(write=False)
    return Layout(n_agents=n_agents, n_support=n_support, dim=dim, dt=dt, keys=keys, check_interval=interval,
                  check_start=start, coef=coef, tau=tau)


def _spheres(agents, dim):
    """Padded (A, S, 2) offsets, (A, S) radii and the per-agent real counts."""
    offs = [np.asarray(a.sphere_offsets, dtype=float).reshape(-1, 2) for a in agents]
    rads = [np.asarray(a.sphere_radii, dtype=float).reshape(-1) for a in agents]
    S = max(len(r) for r in rads)
    O = np.zeros((len(agents), S, 2))
    R = np.full((len(agents), S), _INACTIVE_RADIUS)
    for i, (o, r) in enumerate(zip(offs, rads)):
        O[i, :len(r)] = o
        R[i, :len(r)] = r
    return O, R, np.array([len(r) for r in rads])


class BatchEvaluator:
    """All obstacle and separation checks of the graph in one vectorised evaluation, served per time slice.

    ``batched`` mode puts one ``CustomFactor`` on each interval ``k`` that
    carries *every* agent's obstacle checks in that interval (support state
    + interpolated points, all body spheres) and every pair's separation
    checks; the last interval also carries the checks at the final support
    states.  Keys of slice k: ``[x_{0,k}, x_{0,k+1}, x_{1,k}, x_{1,k+1}, …]``.

    When a callback sees states that differ from the cached ones, the whole
    cache is recomputed from the ``gtsam.Values`` GTSAM is evaluating
    (``utilities.extractVectors`` — keys sort agent-major, see
    :mod:`planner.keys`) in one numpy pass over all agents, intervals,
    check points and spheres; the other callbacks of that sweep are then
    slice lookups.  A slice is served only when the exact bytes of its
    states match the cache, so any evaluation order is correct.  Jacobians
    are computed with the errors (LM linearises at the point it has just
    evaluated and accepted).  Result buffers are preallocated; their zero
    pattern (blocks of states a row does not depend on) never changes.
    """

    def __init__(self, layout: Layout, sdf, offsets, radii, n_spheres, eps_obs, pairs, radius_sum, eps_sep, coef,
                 v_max=None, group: int = 1):
        self.L = layout
        A, N, D, dim = layout.n_agents, layout.n_support - 1, layout.D, layout.dim
        self.sdf = sdf
        self.offsets = offsets[:, None]            # (A, 1, S, 2): broadcasts over (N, A, T)
        self.radii = radii[:, None]                # (A, 1, S)
        self.off_end, self.rad_end = offsets, radii
        self.eps_obs = float(eps_obs)
        self.pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        P = len(self.pairs)
        self.rsum = np.asarray(radius_sum, dtype=float).reshape(P, 1)
        self.eps_sep = float(eps_sep)
        self.coef = coef                           # (T, 4) one interval's check coefficients
        T = len(coef)
        S = offsets.shape[1]
        self.T, self.N, self.A, self.P, self.D, self.dim = T, N, A, P, D, dim
        # obstacle rows: agent-major, then check point, then (real) sphere
        real = np.arange(S)[None, :] < np.asarray(n_spheres)[:, None]            # (A, S)
        self.obs_sel = np.flatnonzero(np.broadcast_to(real[:, None, :], (A, T, S)).reshape(-1))
        ag = np.broadcast_to(np.arange(A)[:, None, None], (A, T, S)).reshape(-1)[self.obs_sel]
        tt = np.broadcast_to(np.arange(T)[None, :, None], (A, T, S)).reshape(-1)[self.obs_sel]
        self.obs_agent, self.obs_coef = ag, coef[tt][:, :, None]                  # (Ro, 4, 1)
        Ro = len(ag)
        self.end_sel = np.flatnonzero(real.reshape(-1))
        self.end_agent = np.broadcast_to(np.arange(A)[:, None], (A, S)).reshape(-1)[self.end_sel]
        Re = len(self.end_agent)
        self.sep_a = np.repeat(self.pairs[:, 0], T)
        self.sep_b = np.repeat(self.pairs[:, 1], T)
        self.sep_coef = np.tile(coef, (P, 1))[:, :, None]                         # (P·T, 4, 1)
        # speed-limit rows (agents with a finite v_max): state x_{a,k} in slice k, and x_{a,N} in the last
        vm = np.full(A, np.inf) if v_max is None else np.asarray(v_max, dtype=float)
        self.vel_agent = np.flatnonzero(np.isfinite(vm))
        self.vel_max = vm[self.vel_agent]
        Av = len(self.vel_agent)
        self.Ro, self.Rs = Ro, Ro + P * T
        self.R = self.Rs + Av
        self.rows_last = self.R + Re + P + Av
        self.e = np.zeros((N, self.R))
        self.J = np.zeros((N, 2 * A, self.R, D))
        self.e_last = np.zeros(self.rows_last)
        self.J_last = np.zeros((2 * A, self.rows_last, D))
        self._ro = np.arange(Ro)
        self._rs = Ro + np.arange(P * T)
        self._re = self.R + np.arange(Re)
        self._rp = self.R + Re + np.arange(P)
        self._rv = self.Rs + np.arange(Av)
        self._rv_end = self.R + Re + P + np.arange(Av)
        self._bytes = None
        self.refreshes = 0
        # groups of `group` consecutive intervals form one factor (keys time-major: x_{0,k}, …, x_{A-1,k}, x_{0,k+1}, …)
        M = max(1, min(int(group), N))
        starts = list(range(0, N, M))
        self.groups = [(k0, min(k0 + M, N)) for k0 in starts]
        self.M = M
        self.n_full = len(self.groups) - 1              # all but the last group have exactly M intervals
        self.GJ = np.zeros((self.n_full, M + 1, A, M, self.R, D))
        self.Ge = np.zeros((self.n_full, M * self.R))
        k0L, k1L = self.groups[-1]
        ML = k1L - k0L
        self.ML = ML
        self.rows_group_last = (ML - 1) * self.R + self.rows_last
        self.GJL = np.zeros((ML + 1, A, self.rows_group_last, D))
        self.GeL = np.zeros(self.rows_group_last)
        self._state_bytes = A * D * 8                    # bytes of one time step (all agents)

    def refresh(self, values) -> None:
        A, N, P, D, dim = self.A, self.N, self.P, self.D, self.dim
        X = gtsam.utilities.extractVectors(values, K.STATE_CHAR).reshape(A, N + 1, D).transpose(1, 0, 2)
        X0 = X[:-1, :, None, :]                    # (N, A, 1, D)
        X1 = X[1:, :, None, :]
        J = self.J
        # obstacles at all (interval, agent, check point, sphere)
        p = interpolate_positions(X0, X1, self.coef)                 # (N, A, T, dim)
        e, G = hinge(p[..., :2], self.sdf, self.offsets, self.radii, self.eps_obs)
        Ro, ro, ag, c = self.Ro, self._ro, self.obs_agent, self.obs_coef
        self.e[:, :Ro] = e.reshape(N, -1)[:, self.obs_sel]
        G = G.reshape(N, -1, 2)[:, self.obs_sel]                      # (N, Ro, 2)
        J[:, 2 * ag, ro, 0:2] = c[:, 0] * G
        J[:, 2 * ag, ro, dim:dim + 2] = c[:, 1] * G
        J[:, 2 * ag + 1, ro, 0:2] = c[:, 2] * G
        J[:, 2 * ag + 1, ro, dim:dim + 2] = c[:, 3] * G
        # obstacles at the final support states
        xN = X[N]
        ee, Ge = hinge(xN[:, :2], self.sdf, self.off_end, self.rad_end, self.eps_obs)   # (A, S), (A, S, 2)
        if P:
            ia, ib = self.pairs[:, 0], self.pairs[:, 1]
            diff = interpolate_positions(X0[:, ia] - X0[:, ib], X1[:, ia] - X1[:, ib], self.coef)   # (N, P, T, dim)
            es, Gs = separation_hinge(diff, self.rsum, self.eps_sep)
            rs, sa, sb, c = self._rs, self.sep_a, self.sep_b, self.sep_coef
            self.e[:, Ro:self.Rs] = es.reshape(N, -1)
            Gs = Gs.reshape(N, -1, dim)
            for col, sign in ((2 * sa, 1.0), (2 * sb, -1.0)):
                J[:, col, rs, :dim] = sign * c[:, 0] * Gs
                J[:, col, rs, dim:] = sign * c[:, 1] * Gs
                J[:, col + 1, rs, :dim] = sign * c[:, 2] * Gs
                J[:, col + 1, rs, dim:] = sign * c[:, 3] * Gs
            ep, Gp = separation_hinge(xN[ia, :dim] - xN[ib, :dim], self.rsum[:, 0], self.eps_sep)
        # speed limits at support states
        if len(self.vel_agent):
            va = self.vel_agent
            V = X[:, va, dim:]                                         # (N+1, Av, dim)
            sp = np.sqrt((V * V).sum(axis=-1))
            act = sp > self.vel_max
            ev = np.where(act, sp - self.vel_max, 0.0)
            Gv = V * (np.where(act, 1.0, 0.0) / np.where(sp > 0, sp, 1.0))[..., None]
            self.e[:, self._rv] = ev[:-1]
            J[:, 2 * va, self._rv, dim:] = Gv[:-1]
        # the last slice: its interval rows, then the final-state rows
        R = self.R
        self.e_last[:R] = self.e[-1]
        self.J_last[:, :R] = J[-1]
        self.e_last[self._re] = ee.reshape(-1)[self.end_sel]
        self.J_last[2 * self.end_agent + 1, self._re, 0:2] = Ge.reshape(-1, 2)[self.end_sel]
        if P:
            self.e_last[self._rp] = ep
            self.J_last[2 * ia + 1, self._rp, :dim] = Gp
            self.J_last[2 * ib + 1, self._rp, :dim] = -Gp
        if len(self.vel_agent):
            self.e_last[self._rv_end] = ev[-1]
            self.J_last[2 * self.vel_agent + 1, self._rv_end, dim:] = Gv[-1]
        # regroup the slices into the group factors' Jacobians
        M, G, R = self.M, self.n_full, self.R
        if G:
            Jr = J[:G * M].reshape(G, M, 2 * A, R, D)
            s = np.arange(M)
            self.GJ[:, s, :, s] = np.moveaxis(Jr[:, :, 0::2], 1, 0)
            self.GJ[:, s + 1, :, s] = np.moveaxis(Jr[:, :, 1::2], 1, 0)
            self.Ge[:] = self.e[:G * M].reshape(G, -1)
        k0L = self.groups[-1][0]
        for s in range(self.ML - 1):
            k = k0L + s
            self.GJL[s, :, s * R:(s + 1) * R] = J[k, 0::2]
            self.GJL[s + 1, :, s * R:(s + 1) * R] = J[k, 1::2]
            self.GeL[s * R:(s + 1) * R] = self.e[k]
        r0 = (self.ML - 1) * R
        self.GJL[self.ML - 1, :, r0:] = self.J_last[0::2]
        self.GJL[self.ML, :, r0:] = self.J_last[1::2]
        self.GeL[r0:] = self.e_last
        # all states in callback key order (time-major), as one byte string
        self._bytes = X.tobytes()
        self.refreshes += 1

    def group_keys(self, g: int) -> list[int]:
        k0, k1 = self.groups[g]
        return [int(self.L.keys[a, j]) for j in range(k0, k1 + 1) for a in range(self.A)]

    def group(self, values, g: int, state_bytes: bytes):
        """(e, [J per key]) of group factor ``g``; refreshes the cache when its states are not the cached ones."""
        k0, k1 = self.groups[g]
        n = self._state_bytes
        b = self._bytes
        if b is None or b[k0 * n:(k1 + 1) * n] != state_bytes:
            self.refresh(values)
        if g == len(self.groups) - 1:
            return self.GeL, self.GJL
        return self.Ge[g], self.GJ[g]


@dataclass
class BuiltGraph:
    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    layout: Layout
    batch: BatchEvaluator | None = None
    counts: dict = field(default_factory=dict)
    """Number of factors of each kind (for reports and benchmarks)."""


def straight_line(start, goal, n_support: int, total_time: float) -> np.ndarray:
    """(n_support, 2·dim) constant-velocity states from ``start`` to ``goal`` (GPMP2's initialisation)."""
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    s = np.linspace(0.0, 1.0, n_support)[:, None]
    p = start + s * (goal - start)
    v = np.broadcast_to((goal - start) / total_time, p.shape)
    return np.hstack([p, v])


def gp_mean_line(start, v_start, goal, v_goal, n_support: int, total_time: float) -> np.ndarray:
    """(n_support, 2·dim) GP prior mean between the states (start, v_start) and (goal, v_goal).

    The constant-velocity GP's posterior mean given only the two end states
    is the cubic Hermite curve through them; sampled at the support times it
    is the obstacle-free optimum of the GP prior + end priors.  With
    ``v_start = v_goal = (goal - start)/T`` it is :func:`straight_line`; with
    zero end velocities it is the straight segment travelled rest-to-rest.
    """
    p0, p1 = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
    v0, v1 = np.asarray(v_start, dtype=float), np.asarray(v_goal, dtype=float)
    T = float(total_time)
    s = np.linspace(0.0, 1.0, n_support)[:, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
    p = h00 * p0 + h10 * T * v0 + h01 * p1 + h11 * T * v1
    v = (d00 * p0 + d01 * p1) / T + d10 * v0 + d11 * v1
    return np.hstack([p, v])


def initial_states(problem, params, total_time: float) -> np.ndarray:
    """(A, n_support, 2·dim) initialisation per ``params.initialisation`` (warm starts from ``problem.initial``)."""
    out = []
    for a in problem.agents:
        if problem.initial and a.id in problem.initial:
            out.append(np.asarray(problem.initial[a.id], dtype=float))
            continue
        if params.initialisation == "constant_velocity":
            out.append(straight_line(a.start, a.goal, params.n_support, total_time))
            continue
        vc = (a.goal - a.start) / total_time   # a free end velocity: the constant-velocity value
        v0 = a.start_velocity if params.sigma_start_velocity is not None else vc
        v1 = a.goal_velocity if params.sigma_goal_velocity is not None else vc
        out.append(gp_mean_line(a.start, v0, a.goal, v1, params.n_support, total_time))
    return np.stack(out)


def auto_group(n_agents: int, n_intervals: int) -> int:
    """Intervals per batched factor when ``slice_intervals`` is None.

    Empirical (bench/bench_planner.py, 2-core Xeon): GTSAM's binding copies
    the whole Values into every callback (cost ∝ agents × support states per
    callback), so one or two agents group 4 intervals (8 beyond 100
    intervals); with three or more agents the all-pairs separation rows make
    the dense blocks of a grouped factor the larger cost, so every interval
    is its own factor."""
    if n_agents >= 3:
        return 1
    return int(min(n_intervals, 4 if n_intervals <= 100 else 8))


def values_to_states(values: gtsam.Values, layout: Layout) -> np.ndarray:
    """(A, n_support, 2·dim) states from a solution."""
    return gtsam.utilities.extractVectors(values, K.STATE_CHAR).reshape(layout.n_agents, layout.n_support, layout.D)


def _group_cb(batch: BatchEvaluator, g: int, keys):
    A = batch.A
    idx = [(i // A, i % A) for i in range(len(keys))]
    last = g == len(batch.groups) - 1

    def cb(this, values, H):
        xs = [values.atVector(key) for key in keys]
        e, J = batch.group(values, g, b"".join([x.tobytes() for x in xs]))
        if H is not None:
            if last:
                for i, (j, a) in enumerate(idx):
                    H[i] = J[j, a]
            else:
                for i, (j, a) in enumerate(idx):
                    H[i] = J[j, a].reshape(-1, J.shape[-1])
        return e
    return cb


def _local_obstacle_fn(coef, sdf, off, rad, eps):
    def fn(x0, x1, jac):
        e, J0, J1 = obstacle_error(x0, x1, coef, sdf, off, rad, eps, jac=jac)
        if not jac:
            return e.reshape(-1), [None, None]
        D = x0.shape[-1]
        return e.reshape(-1), [J0.reshape(-1, D), J1.reshape(-1, D)]
    return fn


def _local_separation_fn(coef, rsum, eps):
    def fn(xa0, xa1, xb0, xb1, jac):
        return separation_error(xa0, xa1, xb0, xb1, coef, rsum, eps, jac=jac)
    return fn


def build_graph(problem, params, *, total_time: float, init_states: np.ndarray | None = None,
                use_formation: bool = True) -> BuiltGraph:
    """Factor graph + initial values for a validated :class:`planner.PlanProblem`.

    ``init_states`` (A, n_support, 2·dim) overrides :func:`initial_states`.  ``use_formation`` false drops the formation factors.
    """
    mode = params.factor_mode
    if mode not in FACTOR_MODES:
        raise ValueError(f"factor_mode must be one of {FACTOR_MODES}, got {mode!r}")
    agents = problem.agents
    A, N1, dim = len(agents), params.n_support, problem.dim
    D = 2 * dim
    dt = total_time / (N1 - 1)
    L = make_layout(A, N1, dim, dt, params.check_inter)
    sdf = problem.sdf
    native = mode != "naive"
    g = gtsam.NonlinearFactorGraph()
    counts = dict(gp_prior=0, prior=0, obstacle=0, separation=0, formation=0, velocity_limit=0)
    qc = params.qc
    offsets, radii, n_sph = _spheres(agents, dim)
    gp_blocks = gp_prior_blocks(dt, qc, dim)

    # ---- separation pairs
    pairs, rsum = [], []
    if params.use_separation:
        for a in range(A):
            for b in range(a + 1, A):
                pairs.append((a, b))
                if params.separation_radius is not None:
                    rsum.append(2.0 * params.separation_radius)
                else:
                    rsum.append(agents[a].radius + agents[b].radius)
    batch = None
    if mode == "batched":
        _, coef1 = check_coefficients(dt, params.check_inter)
        vmax = [ag.v_max if (params.velocity_limit and ag.v_max is not None) else np.inf for ag in agents]
        group = params.slice_intervals if params.slice_intervals is not None else auto_group(A, N1 - 1)
        batch = BatchEvaluator(L, sdf, offsets, radii, n_sph, params.epsilon, pairs, rsum, params.separation_epsilon,
                               coef1, vmax, group=group)

    obs_noise = {}
    def noise(rows, sigma):
        key = (rows, sigma)
        if key not in obs_noise:
            obs_noise[key] = gtsam.noiseModel.Isotropic.Sigma(rows, sigma)
        return obs_noise[key]

    for a, ag in enumerate(agents):
        kk = L.keys[a]
        # priors
        prior = state_prior_linear_factor if native else state_prior_factor
        g.add(prior(int(kk[0]), ag.start, ag.start_velocity, params.sigma_start, params.sigma_start_velocity, dim))
        g.add(prior(int(kk[-1]), ag.goal, ag.goal_velocity, params.sigma_goal, params.sigma_goal_velocity, dim))
        counts["prior"] += 2
        # GP priors
        for k in range(N1 - 1):
            if native:
                g.add(gp_prior_linear_factor(int(kk[k]), int(kk[k + 1]), dt, qc, dim, blocks=gp_blocks))
            else:
                g.add(gp_prior_factor(int(kk[k]), int(kk[k + 1]), dt, qc, dim))
        counts["gp_prior"] += N1 - 1
        # obstacles
        nS = int(n_sph[a])
        off, rad = offsets[a, :nS], radii[a, :nS]
        for k in range(N1 - 1):
            s, t = L.check_start[k], L.check_start[k + 1]
            k0, k1 = int(kk[k]), int(kk[k + 1])
            if mode == "batched":
                break  # one time-slice factor per interval for all agents, added below
            if mode == "interval":
                fn = _local_obstacle_fn(L.coef[s:t], sdf, off, rad, params.epsilon)
                g.add(base.custom(noise((t - s) * nS, params.sigma_obs), [k0, k1], fn))
                counts["obstacle"] += 1
            else:
                for c in range(s, t):
                    fn = _local_obstacle_fn(L.coef[c:c + 1], sdf, off, rad, params.epsilon)
                    if L.tau[c] == 0.0:  # the support state itself: unary, as GPMP2's ObstacleSDFFactor
                        g.add(base.custom(noise(nS, params.sigma_obs), [k0],
                                          lambda x, jac, fn=fn: (lambda r: (r[0], r[1][:1]))(fn(x, x, jac))))
                    elif L.tau[c] == dt:
                        g.add(base.custom(noise(nS, params.sigma_obs), [k1],
                                          lambda x, jac, fn=fn: (lambda r: (r[0], r[1][1:]))(fn(x, x, jac))))
                    else:
                        g.add(base.custom(noise(nS, params.sigma_obs), [k0, k1], fn))
                    counts["obstacle"] += 1
        # speed limit
        if params.velocity_limit and ag.v_max is not None and mode != "batched":  # batched: in the slice factors
            vm = float(ag.v_max)
            vn = gtsam.noiseModel.Isotropic.Sigma(1, params.sigma_velocity)
            for k in range(N1):
                g.add(base.custom(vn, [int(kk[k])], lambda x, jac, vm=vm: velocity_limit_error(x, vm, jac=jac)))
                counts["velocity_limit"] += 1

    # ---- separation factors
    for p, (a, b) in enumerate(pairs):
        for k in range(N1 - 1):
            s, t = L.check_start[k], L.check_start[k + 1]
            ks = [int(L.keys[a, k]), int(L.keys[a, k + 1]), int(L.keys[b, k]), int(L.keys[b, k + 1])]
            if mode == "batched":
                break
            if mode == "interval":
                fn = _local_separation_fn(L.coef[s:t], rsum[p], params.separation_epsilon)
                g.add(base.custom(noise(t - s, params.sigma_separation), ks, fn))
                counts["separation"] += 1
            else:
                for c in range(s, t):
                    fn = _local_separation_fn(L.coef[c:c + 1], rsum[p], params.separation_epsilon)
                    g.add(base.custom(noise(1, params.sigma_separation), ks, fn))
                    counts["separation"] += 1

    # ---- batched: one time-slice factor per interval (obstacles of all agents + separation of all pairs)
    if mode == "batched":
        nv = len(batch.vel_agent)
        sig = np.concatenate([np.full(batch.Ro, params.sigma_obs), np.full(batch.Rs - batch.Ro, params.sigma_separation),
                              np.full(nv, params.sigma_velocity)])
        sig_last = np.concatenate([sig, np.full(len(batch._re), params.sigma_obs), np.full(len(batch._rp), params.sigma_separation),
                                   np.full(nv, params.sigma_velocity)])
        n_full = gtsam.noiseModel.Diagonal.Sigmas(np.tile(sig, batch.M))
        n_last = gtsam.noiseModel.Diagonal.Sigmas(np.concatenate([np.tile(sig, batch.ML - 1), sig_last]))
        for gi in range(len(batch.groups)):
            ks = batch.group_keys(gi)
            g.add(gtsam.CustomFactor(n_last if gi == len(batch.groups) - 1 else n_full, ks, _group_cb(batch, gi, ks)))
            counts["slice_group"] = counts.get("slice_group", 0) + 1

    # ---- formation factors (interior support states; the ends are fixed by the priors)
    if use_formation:
        ids = {ag.id: i for i, ag in enumerate(agents)}
        for edge in problem.formation:
            a, b = ids[edge.a], ids[edge.b]
            if native:  # whitened blocks once per edge
                Sel = np.eye(dim, D) / params.sigma_formation
                blocks, wb = [Sel, -Sel], edge.delta / params.sigma_formation
            for k in range(1, N1 - 1):
                if native:
                    g.add(base.linear([int(L.keys[a, k]), int(L.keys[b, k])], blocks, wb, whitened=True))
                else:
                    g.add(formation_factor(int(L.keys[a, k]), int(L.keys[b, k]), edge.delta, params.sigma_formation))
                counts["formation"] += 1

    # ---- initial values
    X0 = initial_states(problem, params, total_time) if init_states is None else init_states
    init = gtsam.Values()
    for a in range(A):
        for k in range(N1):
            init.insert(int(L.keys[a, k]), np.array(X0[a, k], dtype=float))
    return BuiltGraph(graph=g, initial=init, layout=L, batch=batch, counts=counts)
