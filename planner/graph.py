"""Build the joint GPMP2 factor graph and its initial values; cull the separation factors between iterations.

One graph for all planned agents (any number, one common position dimension
``dim`` ∈ {2, 3}).  Per agent: start/goal priors, a GP prior per interval,
obstacle hinges at every support state and ``check_inter`` GP-interpolated
points per interval, optional speed limits.  Between agents: formation
factors (listed edges, interior support states; the displacement may be one
``δ_ab`` or one per support state) and separation hinges (every pair that
can come within reach, at the same check points as the obstacle cost).

**Factor modes** (``PlannerParams.factor_mode``) — same cost, different speed:

``"batched"`` (default)
    *Per-agent group factors*: one ``CustomFactor`` per agent and group of
    ``M`` consecutive intervals (keys: that agent's ``M+1`` states only)
    carrying the agent's obstacle checks (support states, interpolated
    points, all spheres) and speed limits in those intervals.  *Per-pair
    window factors*: one ``CustomFactor`` per agent pair and window of
    ``M_p`` intervals (keys: the two agents' states in the window) carrying
    that pair's separation checks — only for *active* (pair, window)s, see
    culling below.  All callbacks share a cache that evaluates every check of
    the graph in one vectorised numpy pass (:class:`BatchEvaluator`) whenever
    GTSAM asks for states it has not seen, so a callback is a lookup.
    Linear factors (GP prior, priors, formation) are native GTSAM factors.
``"interval"``
    One self-evaluating CustomFactor per agent-interval (obstacles), per
    support state (speed limit) and per pair-interval (separation).
``"naive"``
    One Python ``CustomFactor`` per check point and every factor (linear
    ones too) as a Python callback: the straightforward port of GPMP2 to
    Python, kept only as the benchmark baseline.

Culling applies to every mode with the same (pair, window) partition, so the
three modes give the same cost for the same active set.

**Why this layout (measured, bench/bench_planner.py).**  The previous layout
put every agent and every pair into one factor per group of intervals, so a
factor had ``2·A·(M+1)`` keys and rows for all pairs: GTSAM forms ``JᵀJ`` of
every factor densely (``rows × cols²``) and eliminates cliques of all its
keys, so the linear solve, not Python, grew with agents² and, through the
group size, with N.  Keys of one agent (or one pair) per factor keep the
cliques small: the Hessian has the sparsity of the real couplings (the GP
chain of each agent, formation edges, active pairs) and COLAMD orders it
well.  Callbacks: GTSAM's binding hands a callback the ``Values`` by
reference when Python owns it (``graph.error(v)`` from Python) but copies it
into every callback when a C++ optimiser evaluates its internal iterates
(~0.25 µs per stored state per callback: quadratic in the problem size), so
:mod:`planner.solve` iterates LM in Python on Python-owned ``Values``; a
callback then costs ~2 µs + ~1.5 µs per key whatever the problem size, and
:meth:`BatchEvaluator.prepare` spares it reading its states.  Group
sizes: :func:`auto_group`, :func:`auto_pair_group`.

**Spatial culling of separation factors (conservative).**  Pair (a, b) in
window w is *active* when, at the current values, the smallest distance
between the two agents' centres over the window's check points (the points
the separation hinge evaluates) is below the reach

    ρ_ab = r_a + r_b + ε_sep + m_ab,   m_ab = max(m, μ_a + μ_b)

where ``m`` is the culling margin (:data:`CULL_MARGIN`) and ``μ_a`` the
largest movement of any of agent a's check points since the previous update
(a step of the same size cannot bring a culled pair into its hinge band).
An active window is dropped only beyond ``ρ_ab + m`` (hysteresis).  An
inactive window's hinge is exactly zero (its distance exceeds ``r_a + r_b +
ε_sep``), so the culled graph has the full cost and gradient at the values it
was culled at.  :meth:`BuiltGraph.update_pairs` recomputes the set (bounding
boxes of each agent's check points per window first, then the exact
synchronous distances for the candidate pairs, all vectorised);
:func:`planner.solve.optimize` calls it before the first and after every
iteration and, when the set changed, continues from the current values on
the new graph (same LM λ) and does not declare convergence on an iteration
whose cost the change altered.  So at the returned values every pair with a
non-zero separation cost is in the graph.  ``build_graph`` without
``cull_pairs`` starts with every window active (the exact full cost at any
values); the dense check in ``plan()`` remains the final arbiter.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import gtsam
import numpy as np

from . import keys as K
from .factors import base
from .factors.formation import formation_factor
from .factors.gp_prior import gp_prior_blocks, gp_prior_factor, gp_prior_linear_factor
from .factors.obstacle import check_coefficients, check_times, hinge, interpolate_positions, obstacle_error
from .factors.priors import state_prior_factor, state_prior_linear_factor
from .factors.separation import separation_error, separation_hinge
from .errors import InvalidProblemError
from .factors.velocity_limit import velocity_limit_error

__all__ = ["FACTOR_MODES", "INITIALISATIONS", "CULL_MARGIN", "Layout", "BuiltGraph", "BatchEvaluator", "build_graph",
           "interval_obstacle_factor",
           "straight_line", "gp_mean_line", "initial_states", "values_to_states", "auto_group", "auto_pair_group",
           "windows", "pair_window_distances"]

FACTOR_MODES = ("batched", "interval", "naive")
INITIALISATIONS = ("route", "gp_mean", "constant_velocity")
CULL_MARGIN = 0.25
"""[m] default separation-culling margin m (see the module doc): pairs farther apart than r_a + r_b + ε_sep + m
at every check point of a window carry no separation factor there.  Larger keeps more pairs (more work per
iteration, fewer graph rebuilds); the per-update movement term makes it safe for any value ≥ 0."""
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
    keys = K.state_keys(n_agents, n_support)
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


def windows(n_intervals: int, size: int) -> np.ndarray:
    """(W, 2) ``[k0, k1)`` interval ranges of ``size`` consecutive intervals (the last may be shorter)."""
    size = max(1, min(int(size), int(n_intervals)))
    k0 = np.arange(0, n_intervals, size)
    return np.stack([k0, np.minimum(k0 + size, n_intervals)], axis=1)


def auto_group(n_agents: int, n_intervals: int) -> int:
    """Intervals per agent group factor (batched mode) when ``slice_intervals`` is None.

    Empirical (bench/bench_planner.py, 2-core Xeon; a group factor has the
    keys of one agent only, so the choice no longer depends on the number of
    agents): a callback costs ~2 µs + ~1.5 µs per key and GTSAM's dense
    ``JᵀJ`` of a factor costs rows × (keys·2·dim)²; 4 intervals per factor
    (5 keys) is the minimum of the sum up to 100 intervals, 8 beyond (fewer
    callbacks, the dense blocks still small)."""
    del n_agents  # kept for the signature; per-agent factors make the optimum independent of it
    return int(max(1, min(n_intervals, 4 if n_intervals <= 100 else 8)))


def auto_pair_group(n_intervals: int) -> int:
    """Intervals per pair window (separation factor and culling unit): 4 (a pair factor has 2·(4+1) keys)."""
    return int(max(1, min(n_intervals, 4)))


class _PairBlock:
    """Separation rows of a set of (pair, window)s: flat Jacobian / error buffers and their scatter indices.

    Factor q (pair ``p``, window ``w`` = intervals ``[k0, k1)``) has keys
    ``x_{a,k0..k1}, x_{b,k0..k1}`` and ``(k1-k0)·T`` rows (check point t of
    interval k0+s is row ``s·T + t``), plus one row for the final support
    states when w is the last window.  Its (whitened) Jacobian is stored key
    after key, each ``(rows, D)``, from ``off[q]`` in :attr:`J`; its errors
    from ``eoff[q]`` in :attr:`e`.  The zero pattern never changes for one set.
    """

    def __init__(self, ev: "BatchEvaluator", mask: np.ndarray):
        T, D, W = ev.T, ev.D, len(ev.pair_windows)
        q = np.argwhere(mask)
        pq, wq = q[:, 0], q[:, 1]
        Q = len(pq)
        w0, w1 = ev.pair_windows[wq, 0], ev.pair_windows[wq, 1]
        n_int = w1 - w0
        last = wq == W - 1
        nA = n_int + 1
        rows = n_int * T + last.astype(int)
        size = 2 * nA * rows
        self.off = np.concatenate([[0], np.cumsum(size)])[:-1].astype(np.int64)
        self.eoff = np.concatenate([[0], np.cumsum(rows)])[:-1].astype(np.int64)
        self.J = np.zeros((int(size.sum()), D))
        self.e = np.zeros(int(rows.sum()))
        self.slot = {(int(p), int(w)): i for i, (p, w) in enumerate(zip(pq, wq))}
        self._shape = [(int(o), int(eo), int(r), 2 * int(n)) for o, eo, r, n in zip(self.off, self.eoff, rows, nA)]
        self._views = [None] * Q
        # every interval of every factor: (Qi,) factor index, offset s in the window, agents, interval k
        qi = np.repeat(np.arange(Q), n_int)
        s = np.arange(len(qi)) - np.repeat(np.cumsum(n_int) - n_int, n_int)
        self.ia = ev.pairs[pq[qi], 0]
        self.ib = ev.pairs[pq[qi], 1]
        self.k = w0[qi] + s
        self.rsum = ev.rsum[pq[qi]][:, None]
        t = np.arange(T)[None, :]
        b, r, n, s = self.off[qi][:, None], rows[qi][:, None], nA[qi][:, None], s[:, None]
        row = s * T + t
        self.dA0, self.dA1 = b + s * r + row, b + (s + 1) * r + row
        self.dB0, self.dB1 = b + (n + s) * r + row, b + (n + s + 1) * r + row
        self.de = self.eoff[qi][:, None] + row
        qe = np.flatnonzero(last)
        self.ea, self.eb = ev.pairs[pq[qe], 0], ev.pairs[pq[qe], 1]
        self.ersum = ev.rsum[pq[qe]]
        re = n_int[qe] * T
        self.dEA = self.off[qe] + (nA[qe] - 1) * rows[qe] + re
        self.dEB = self.off[qe] + (2 * nA[qe] - 1) * rows[qe] + re
        self.dEe = self.eoff[qe] + re
        self.Q = Q

    def fill(self, X: np.ndarray, coef: np.ndarray, eps: float, dim: int, w: float) -> None:
        """Evaluate at states ``X`` (A, N+1, D); ``w`` = 1/σ_sep whitens the rows."""
        if len(self.k):
            k, ia, ib = self.k, self.ia, self.ib
            d0 = (X[ia, k] - X[ib, k])[:, None, :]
            d1 = (X[ia, k + 1] - X[ib, k + 1])[:, None, :]
            diff = interpolate_positions(d0, d1, coef)                     # (Qi, T, dim)
            es, Gs = separation_hinge(diff, self.rsum, eps)
            Gs *= w
            c = coef[None, :, :, None]                                      # (1, T, 4, 1)
            Ja0 = np.concatenate([c[:, :, 0] * Gs, c[:, :, 1] * Gs], axis=-1)
            Ja1 = np.concatenate([c[:, :, 2] * Gs, c[:, :, 3] * Gs], axis=-1)
            J = self.J
            J[self.dA0] = Ja0
            J[self.dA1] = Ja1
            J[self.dB0] = -Ja0
            J[self.dB1] = -Ja1
            self.e[self.de] = es * w
        if len(self.ea):
            N = X.shape[1] - 1
            ep, Gp = separation_hinge(X[self.ea, N, :dim] - X[self.eb, N, :dim], self.ersum, eps)
            self.J[self.dEA, :dim] = w * Gp
            self.J[self.dEB, :dim] = -w * Gp
            self.e[self.dEe] = w * ep

    def factor(self, q: int):
        """(e, [J per key]) views of factor slot q (made once per block)."""
        v = self._views[q]
        if v is None:
            o, eo, r, n = self._shape[q]
            v = self._views[q] = (self.e[eo:eo + r], [self.J[o + i * r:o + (i + 1) * r] for i in range(n)])
        return v


class BatchEvaluator:
    """All obstacle, speed-limit and (active) separation checks of the graph in one vectorised evaluation.

    Serves two kinds of ``CustomFactor`` (batched mode), both returning
    *whitened* rows (``e/σ``, ``J/σ``) with a unit noise model, so GTSAM does
    no per-factor whitening:

    * agent group ``(a, g)``: keys ``x_{a,k0..k1}`` of agent a over the
      intervals ``[k0, k1)`` of group g; per interval ``R = T·S + V`` rows
      (check point t, sphere s at row ``t·S + s``; the speed limit of
      ``x_{a,k}`` at row ``T·S`` when any agent has a ``v_max``, V = 1), and
      in the last group ``S + V`` rows for ``x_{a,N}``.  Agents with fewer
      spheres than the most get padding spheres that never activate, agents
      without a ``v_max`` a speed row that is always 0 (rows of zeros add no
      cost and no gradient);
    * pair window ``(p, w)``: see :class:`_PairBlock` (only the active ones
      are evaluated in the shared pass; an inactive one asked for anyway is
      evaluated on its own).

    When a callback sees states that differ from the cached ones, everything
    is recomputed from the ``gtsam.Values`` GTSAM is evaluating
    (``utilities.extractVectors`` — keys sort agent-major, see
    :mod:`planner.keys`) in one numpy pass over agents, intervals, check
    points and spheres, then scattered into the factors' preallocated
    Jacobian buffers with precomputed indices; the other callbacks of the
    sweep are slice lookups.  A factor is served only when the exact bytes of
    its states match the cache, so any evaluation order is correct —
    except for a ``Values`` handed to :meth:`prepare` (the optimiser's own
    iterates, which it never mutates): callbacks given that very object are
    served without reading its states (reading them costs ~1.5 µs a key).
    Jacobians are computed with the errors (LM linearises at the point it has
    just evaluated and accepted).
    """

    def __init__(self, layout: Layout, sdf, offsets, radii, eps_obs: float, coef, *, v_max=None, group: int = 4,
                 pairs=(), radius_sum=(), eps_sep: float = 0.0, pair_windows=None, active=None,
                 sigma_obs: float = 1.0, sigma_velocity: float = 1.0, sigma_separation: float = 1.0, movers=()):
        self.L = layout
        self.movers = tuple(movers)  # maps.moving.PredictedDisc, on the plan's clock (support k at k·dt)
        A, N, D, dim = layout.n_agents, layout.n_support - 1, layout.D, layout.dim
        self.sdf = sdf
        self.eps_obs = float(eps_obs)
        self.w_obs, self.w_vel, self.w_sep = 1.0 / sigma_obs, 1.0 / sigma_velocity, 1.0 / sigma_separation
        self.coef = np.asarray(coef, dtype=float)            # (T, 4) one interval's check coefficients
        T, S = len(self.coef), offsets.shape[1]
        self.A, self.N, self.D, self.dim, self.T, self.S = A, N, D, dim, T, S
        self._off = offsets[:, None, None]                    # (A, 1, 1, S, 2): broadcasts over (A, N, T, S)
        self._rad = radii[:, None, None]
        self._off_end, self._rad_end = offsets, radii
        self._c = [self.w_obs * self.coef[:, i][:, None, None] for i in range(4)]   # (T, 1, 1) each, whitened
        if self.movers:  # check point j of interval k at k·Δt + jΔt/T
            self._t_checks = check_times(0.0, layout.dt, 0, N, T)[None]
            self._t_end = np.full(A, N * layout.dt)
        vm = np.full(A, np.inf) if v_max is None else np.asarray(v_max, dtype=float).reshape(A)
        self.vel_agent = np.flatnonzero(np.isfinite(vm))
        self.v_max = vm
        V = 1 if len(self.vel_agent) else 0
        self.V = V
        R, Re = T * S + V, S + V
        self.R, self.Re = R, Re
        # ---- agent groups
        self.groups = windows(N, group)
        G = len(self.groups)
        self.M = int(self.groups[0, 1] - self.groups[0, 0])
        n_int = self.groups[:, 1] - self.groups[:, 0]
        rows = n_int * R
        rows[-1] += Re
        size = (n_int + 1) * rows
        self.group_rows = rows
        self.goff = np.concatenate([[0], np.cumsum(size)])[:-1].astype(np.int64)
        self.geoff = np.concatenate([[0], np.cumsum(rows)])[:-1].astype(np.int64)
        per, per_e = int(size.sum()), int(rows.sum())
        self._per, self._per_e = per, per_e
        self.J = np.zeros((A * per, D))
        self.e = np.zeros(A * per_e)
        k = np.arange(N)
        g = k // self.M
        s = k - self.groups[g, 0]
        rg = rows[g]
        ag = np.arange(A)[:, None]
        base = ag * per + self.goff[g][None, :]                          # (A, N)
        ebase = ag * per_e + self.geoff[g][None, :]
        ro = (np.arange(T)[:, None] * S + np.arange(S)[None, :])        # (T, S) row of check t, sphere s
        x4 = (slice(None), slice(None), None, None)
        self._d0 = base[x4] + (s * rg + s * R)[None, :, None, None] + ro    # (A, N, T, S)
        self._d1 = base[x4] + ((s + 1) * rg + s * R)[None, :, None, None] + ro
        self._de = ebase[x4] + (s * R)[None, :, None, None] + ro
        gl = G - 1
        bl = np.arange(A) * per + self.goff[gl] + int(n_int[gl]) * rows[gl] + int(n_int[gl]) * R   # x_N is the last key
        ebl = np.arange(A) * per_e + self.geoff[gl] + int(n_int[gl]) * R
        self._dEo = bl[:, None] + np.arange(S)[None, :]                  # (A, S)
        self._dEeo = ebl[:, None] + np.arange(S)[None, :]
        if V:
            self._dv = base + s * rg + s * R + T * S                     # (A, N): speed row, key x_{a,k} (slot s)
            self._dev = ebase + s * R + T * S
            self._dEv = bl + S
            self._dEev = ebl + S
        self._Jo0 = np.zeros((A, N, T, S, D))
        self._Jo1 = np.zeros((A, N, T, S, D))
        # ---- pairs
        self.pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        self.rsum = np.asarray(radius_sum, dtype=float).reshape(-1)
        self.eps_sep = float(eps_sep)
        self.pair_windows = windows(N, 4) if pair_windows is None else np.asarray(pair_windows, dtype=np.int64)
        self._bytes = None
        self._X = None
        self._trusted = None
        self._nbytes = D * 8                                             # one state
        self.refreshes = 0
        self.block = None
        self.set_active(np.ones((len(self.pairs), len(self.pair_windows)), dtype=bool) if active is None else active)

    # ------------------------------------------------------------------ active pair windows
    def set_active(self, mask: np.ndarray) -> None:
        """Evaluate exactly the (pair, window)s of ``mask`` (P, W) in the shared pass from now on."""
        self.block = _PairBlock(self, np.asarray(mask, dtype=bool))
        if self._X is not None:
            self.block.fill(self._X, self.coef, self.eps_sep, self.dim, self.w_sep)

    # ------------------------------------------------------------------ evaluation
    def prepare(self, values) -> None:
        """Evaluate at ``values`` now and serve callbacks given this very object without checking its states.

        For an optimiser's own iterates: the caller must not mutate ``values`` afterwards (a reference is kept).
        ``None`` drops the trust (the next callbacks check their states again).
        """
        if values is None:
            self._trusted = None
        elif values is not self._trusted:
            self.refresh(values)
            self._trusted = values

    def refresh(self, values) -> None:
        A, N, D = self.A, self.N, self.D
        self._compute(gtsam.utilities.extractVectors(values, K.STATE_CHAR).reshape(A, N + 1, D))
        self._trusted = None

    def _compute(self, X: np.ndarray) -> None:
        N, dim = self.N, self.dim
        # obstacles at all (agent, interval, check point, sphere)
        p = interpolate_positions(X[:, :-1, None, :], X[:, 1:, None, :], self.coef)   # (A, N, T, dim)
        self._P = p
        mv = self.movers
        e, G = hinge(p[..., :2], self.sdf, self._off, self._rad, self.eps_obs,      # (A, N, T, S), (..., 2)
                     times=self._t_checks if mv else None, movers=mv)
        c0, c1, c2, c3 = self._c
        J0, J1 = self._Jo0, self._Jo1
        J0[..., 0:2] = c0 * G
        J0[..., dim:dim + 2] = c1 * G
        J1[..., 0:2] = c2 * G
        J1[..., dim:dim + 2] = c3 * G
        J = self.J
        J[self._d0] = J0
        J[self._d1] = J1
        self.e[self._de] = self.w_obs * e
        # obstacles at the final support states
        ee, Ge = hinge(X[:, N, :2], self.sdf, self._off_end, self._rad_end, self.eps_obs,   # (A, S), (A, S, 2)
                       times=self._t_end if mv else None, movers=mv)
        J[self._dEo, 0:2] = self.w_obs * Ge
        self.e[self._dEeo] = self.w_obs * ee
        # speed limits at the support states
        if self.V:
            Vv = X[:, :, dim:]
            sp = np.sqrt((Vv * Vv).sum(axis=-1))                                      # (A, N+1)
            act = sp > self.v_max[:, None]
            ev = self.w_vel * np.where(act, sp - np.where(act, self.v_max[:, None], 0.0), 0.0)
            Gv = Vv * (self.w_vel * act / np.where(sp > 0, sp, 1.0))[..., None]
            J[self._dv, dim:] = Gv[:, :-1]
            self.e[self._dev] = ev[:, :-1]
            J[self._dEv, dim:] = Gv[:, -1]
            self.e[self._dEev] = ev[:, -1]
        self._X = X
        self.block.fill(X, self.coef, self.eps_sep, dim, self.w_sep)
        self._bytes = X.tobytes()
        self.refreshes += 1

    def agent_group_keys(self, a: int, g: int) -> list[int]:
        k0, k1 = self.groups[g]
        return [int(k) for k in self.L.keys[a, k0:k1 + 1]]

    def pair_window_keys(self, p: int, w: int) -> list[int]:
        a, b = self.pairs[p]
        k0, k1 = self.pair_windows[w]
        return [int(k) for k in self.L.keys[a, k0:k1 + 1]] + [int(k) for k in self.L.keys[b, k0:k1 + 1]]

    def agent_group_views(self, a: int, g: int):
        """(e, [J per key]) views of agent a's group factor g into the shared buffers (valid for the evaluator's life)."""
        k0, k1 = (int(x) for x in self.groups[g])
        r = int(self.group_rows[g])
        o = a * self._per + int(self.goff[g])
        eo = a * self._per_e + int(self.geoff[g])
        return self.e[eo:eo + r], [self.J[o + i * r:o + (i + 1) * r] for i in range(k1 - k0 + 1)]

    def agent_group(self, values, a: int, g: int):
        """(e, [J per key]) of agent a's group factor g at ``values`` (whitened)."""
        if values is not self._trusted:
            k0, k1 = (int(x) for x in self.groups[g])
            keys = self.L.keys[a, k0:k1 + 1]
            n = self._nbytes
            i0 = (a * (self.N + 1) + k0) * n
            b = self._bytes
            if b is None or b[i0:i0 + len(keys) * n] != b"".join([values.atVector(int(k)).tobytes() for k in keys]):
                self.refresh(values)
        return self.agent_group_views(a, g)

    def pair_window(self, values, p: int, w: int):
        """(e, [J per key]) of pair p's window factor w at ``values`` (evaluated alone when the window is not active)."""
        q = self.block.slot.get((p, w))
        if q is None:  # not in the shared pass (someone evaluates a graph with a factor culled since)
            mask = np.zeros((len(self.pairs), len(self.pair_windows)), dtype=bool)
            mask[p, w] = True
            blk = _PairBlock(self, mask)
            X = gtsam.utilities.extractVectors(values, K.STATE_CHAR).reshape(self.A, self.N + 1, self.D)
            blk.fill(X, self.coef, self.eps_sep, self.dim, self.w_sep)
            e, J = blk.factor(0)
            return e.copy(), [j.copy() for j in J]
        if values is not self._trusted:
            a, b = (int(x) for x in self.pairs[p])
            k0, k1 = (int(x) for x in self.pair_windows[w])
            n, N1 = self._nbytes, self.N + 1
            m = (k1 - k0 + 1) * n
            c = self._bytes
            ka, kb = self.L.keys[a, k0:k1 + 1], self.L.keys[b, k0:k1 + 1]
            ia, ib = (a * N1 + k0) * n, (b * N1 + k0) * n
            if (c is None or c[ia:ia + m] != b"".join([values.atVector(int(k)).tobytes() for k in ka])
                    or c[ib:ib + m] != b"".join([values.atVector(int(k)).tobytes() for k in kb])):
                self.refresh(values)
            q = self.block.slot[(p, w)]
        return self.block.factor(q)


def _agent_group_cb(batch: BatchEvaluator, a: int, g: int):
    e, J = batch.agent_group_views(a, g)
    n = len(J)

    def cb(this, values, H):
        if values is not batch._trusted:
            batch.agent_group(values, a, g)
        if H is not None:
            for i in range(n):
                H[i] = J[i]
        return e
    return cb


def _pair_window_cb(batch: BatchEvaluator, p: int, w: int):
    key = (p, w)

    def cb(this, values, H):
        if values is batch._trusted and key in batch.block.slot:
            e, J = batch.block.factor(batch.block.slot[key])
        else:
            e, J = batch.pair_window(values, p, w)
        if H is not None:
            for i, Ji in enumerate(J):
                H[i] = Ji
        return e
    return cb


def check_positions(X: np.ndarray, coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre positions at the separation check points: ``(A, N, T, dim)`` in the intervals and ``(A, dim)`` at t_N."""
    dim = X.shape[-1] // 2
    return interpolate_positions(X[:, :-1, None, :], X[:, 1:, None, :], coef), X[:, -1, :dim]


def pair_window_distances(P: np.ndarray, P_end: np.ndarray, pairs: np.ndarray, wins: np.ndarray,
                          threshold: np.ndarray | float = np.inf) -> np.ndarray:
    """(npairs, W) smallest synchronous centre distance of each pair over each window's check points.

    ``P`` (A, N, T, dim) and ``P_end`` (A, dim) from :func:`check_positions`;
    the last window also holds t_N.  Spatial culling in two vectorised
    stages: per agent and window the bounding box of its check points; a
    pair-window whose boxes are ``threshold`` (scalar or per pair) or more
    apart gets that box distance (a lower bound of the true distance, which
    is all a comparison against the threshold needs); the exact distances are
    computed only for pairs with a window below it.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    nP, W = len(pairs), len(wins)
    if nP == 0:
        return np.zeros((0, W))
    k0 = wins[:, 0]
    lo = np.minimum.reduceat(P.min(axis=2), k0, axis=1)                  # (A, W, dim)
    hi = np.maximum.reduceat(P.max(axis=2), k0, axis=1)
    lo[:, -1] = np.minimum(lo[:, -1], P_end)
    hi[:, -1] = np.maximum(hi[:, -1], P_end)
    a, b = pairs[:, 0], pairs[:, 1]
    gap = np.maximum(np.maximum(lo[a] - hi[b], lo[b] - hi[a]), 0.0)
    out = np.sqrt((gap * gap).sum(axis=-1))                               # (nP, W) lower bound
    thr = np.broadcast_to(np.asarray(threshold, dtype=float), (nP,))
    cand = np.flatnonzero((out < thr[:, None]).any(axis=1))
    if len(cand):
        ca, cb = a[cand], b[cand]
        d = P[ca] - P[cb]
        d = np.sqrt((d * d).sum(axis=-1)).min(axis=2)                     # (nc, N)
        m = np.minimum.reduceat(d, k0, axis=1)                           # (nc, W)
        de = P_end[ca] - P_end[cb]
        m[:, -1] = np.minimum(m[:, -1], np.sqrt((de * de).sum(axis=-1)))
        out[cand] = m
    return out


@dataclass
class BuiltGraph:
    """The graph of a problem, its initial values and the culled separation factors (:meth:`update_pairs`).

    ``graph`` is replaced (a new ``NonlinearFactorGraph``: the fixed factors
    plus the active pair factors, which are made once and reused) whenever
    the active set changes; pass the whole object to
    :func:`planner.solve.optimize_built` to keep it current while solving.
    """

    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    layout: Layout
    batch: BatchEvaluator | None = None
    counts: dict = field(default_factory=dict)
    """Number of factors of each kind (for reports and benchmarks); ``separation`` / ``pair_window`` follow the active set."""
    pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    """(P, 2) agent indices of every pair with a separation hinge."""
    pair_windows: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    """(W, 2) ``[k0, k1)`` interval ranges of the culling windows (one pair factor per active window in batched mode)."""
    active: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    """(P, W) which (pair, window)s carry separation factors now."""
    radius_sum: np.ndarray = field(default_factory=lambda: np.zeros(0))
    separation_epsilon: float = 0.0
    cull_margin: float = CULL_MARGIN
    """[m] culling margin m (module doc)."""
    rebuilds: int = 0
    """Times :meth:`update_pairs` changed the graph."""
    _base: gtsam.NonlinearFactorGraph | None = field(default=None, repr=False)
    _make_pair: Callable | None = field(default=None, repr=False)
    _pair_factors: dict = field(default_factory=dict, repr=False)
    _last_pos: np.ndarray | None = field(default=None, repr=False)
    _check_coef: np.ndarray | None = field(default=None, repr=False)
    _base_tags: list = field(default_factory=list, repr=False)
    _pair_tags: list = field(default_factory=list, repr=False)

    @property
    def tags(self) -> list:
        """One tag per factor of :attr:`graph`, in graph order: ``(kind, i, k)`` with kind ``prior`` (agent,
        support index), ``gp`` / ``obstacle`` / ``velocity_limit`` (agent, interval or support index),
        ``agent_group`` (agent, group), ``formation`` (edge, support index) and ``separation`` (pair, window) —
        what an incremental solver needs to remove and replace factors (:mod:`planner.replan`)."""
        return self._base_tags + self._pair_tags

    @property
    def active_pairs(self) -> list[tuple[int, int]]:
        """Agent index pairs with at least one active window."""
        return [tuple(int(x) for x in self.pairs[p]) for p in np.flatnonzero(self.active.any(axis=1))] \
            if self.active.size else []

    def pair_distances(self, values) -> np.ndarray:
        """(P, W) smallest check-point distance of each pair per window at ``values`` (exact for all pairs)."""
        Pc, Pe = check_positions(self._states(values), self._coef())
        return pair_window_distances(Pc, Pe, self.pairs, self.pair_windows)

    def _states(self, values) -> np.ndarray:
        if isinstance(values, np.ndarray):
            return values.reshape(self.layout.n_agents, self.layout.n_support, self.layout.D)
        return values_to_states(values, self.layout)

    def _coef(self) -> np.ndarray:
        return self._check_coef

    def cull(self, values) -> np.ndarray:
        """The active set the culling rule gives at ``values`` (states or ``gtsam.Values``), without applying it."""
        return self._cull(values)[0]

    def _check_positions(self, values):
        b = self.batch
        if b is not None and values is b._trusted:  # the evaluator has just interpolated them
            return b._P, b._X[:, -1, :self.layout.dim]
        return check_positions(self._states(values), self._coef())

    def _cull(self, values):
        Pc, Pe = self._check_positions(values)
        pos = np.concatenate([Pc.reshape(len(Pc), -1, Pc.shape[-1]), Pe[:, None]], axis=1)   # (A, C, dim)
        if not len(self.pairs):
            return self.active.copy(), pos
        if self._last_pos is None:
            move = np.zeros(len(pos))
        else:
            dm = pos - self._last_pos
            move = np.sqrt((dm * dm).sum(axis=-1)).max(axis=1)
        a, b = self.pairs[:, 0], self.pairs[:, 1]
        m = np.maximum(self.cull_margin, move[a] + move[b])
        add = self.radius_sum + self.separation_epsilon + m                  # (P,)
        drop = add + self.cull_margin
        d = pair_window_distances(Pc, Pe, self.pairs, self.pair_windows, drop)
        new = self.active | (d < add[:, None])
        new &= ~(d > drop[:, None])
        return new, pos

    def update_pairs(self, values) -> bool:
        """Recompute the active (pair, window)s at ``values``; rebuild :attr:`graph` when they changed.

        Returns True when the graph changed (the optimiser must then continue
        on the new :attr:`graph`).  See the module doc for the rule.
        """
        if not len(self.pairs) or self._make_pair is None:
            return False
        new, self._last_pos = self._cull(values)
        if np.array_equal(new, self.active):
            return False
        self._apply(new)
        self.rebuilds += 1
        return True

    def prepare(self, values) -> None:
        """Hook for :func:`planner.solve.optimize`: evaluate the batched factors at an optimiser iterate now and
        serve callbacks given this very (never to be mutated) ``Values`` without re-reading its states; ``None``
        ends that."""
        if self.batch is not None:
            self.batch.prepare(values)

    def rebuild(self, values):
        """Hook for :func:`planner.solve.optimize`: the new graph if :meth:`update_pairs` changed it, else None."""
        return self.graph if self.update_pairs(values) else None

    def _apply(self, mask: np.ndarray) -> None:
        self.active = np.asarray(mask, dtype=bool)
        if self.batch is not None:
            self.batch.set_active(self.active)
        g = gtsam.NonlinearFactorGraph()
        g.push_back(self._base)
        n = 0
        self._pair_tags = []
        for p, w in np.argwhere(self.active):
            key = (int(p), int(w))
            fs = self._pair_factors.get(key)
            if fs is None:
                fs = self._pair_factors[key] = self._make_pair(*key)
            for f in fs:
                g.add(f)
                self._pair_tags.append(("separation", key[0], key[1]))
            n += len(fs)
        self.graph = g
        self.counts["pair_window"] = int(self.active.sum())
        self.counts["separation"] = n if self.batch is None else 0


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


def values_to_states(values: gtsam.Values, layout: Layout) -> np.ndarray:
    """(A, n_support, 2·dim) states from a solution."""
    return gtsam.utilities.extractVectors(values, K.STATE_CHAR).reshape(layout.n_agents, layout.n_support, layout.D)


def _local_obstacle_fn(coef, sdf, off, rad, eps):
    def fn(x0, x1, jac):
        e, J0, J1 = obstacle_error(x0, x1, coef, sdf, off, rad, eps, jac=jac)
        if not jac:
            return e.reshape(-1), [None, None]
        D = x0.shape[-1]
        return e.reshape(-1), [J0.reshape(-1, D), J1.reshape(-1, D)]
    return fn


def interval_obstacle_factor(layout: Layout, a: int, k: int, sdf, off, rad, eps: float, noise) -> gtsam.CustomFactor:
    """The obstacle hinges of agent ``a``'s interval ``k`` (its check points, spheres ``off`` / ``rad``) against
    ``sdf``: one self-evaluating factor on the interval's two states (``"interval"`` mode)."""
    s, t = layout.check_start[k], layout.check_start[k + 1]
    kk = layout.keys[a]
    return base.custom(noise, [int(kk[k]), int(kk[k + 1])], _local_obstacle_fn(layout.coef[s:t], sdf, off, rad, eps))


def _local_separation_fn(coef, rsum, eps):
    def fn(xa0, xa1, xb0, xb1, jac):
        return separation_error(xa0, xa1, xb0, xb1, coef, rsum, eps, jac=jac)
    return fn




def _edge_deltas(edge, n_support: int, dim: int) -> np.ndarray:
    """(n_support, dim) displacement δ_ab per support state from ``edge.delta``.

    Accepted: one displacement (dim,), one per support state (n_support, dim),
    or the latter flattened row by row (n_support·dim,) — unambiguous since
    n_support ≥ 2 (``FormationEdge`` validation flattens arrays today).
    """
    d = np.asarray(edge.delta, dtype=float)
    if d.shape == (dim,):
        return np.broadcast_to(d, (n_support, dim))
    if d.shape == (n_support, dim):
        return d
    if d.shape == (n_support * dim,):
        return d.reshape(n_support, dim)
    raise ValueError(f"formation delta {edge.a}-{edge.b} must be ({dim},) or (n_support={n_support}, {dim}), "
                     f"got shape {d.shape}")


def separation_pairs(agents, params) -> tuple[np.ndarray, np.ndarray]:
    """``(pairs (P, 2), radius sums (P,))``: every agent pair with a separation hinge (none when the problem's
    ``use_separation`` is off) and its r_a + r_b (or 2·``separation_radius``)."""
    pairs, rsum = [], []
    if params.use_separation:
        for a in range(len(agents)):
            for b in range(a + 1, len(agents)):
                pairs.append((a, b))
                rsum.append(2.0 * params.separation_radius if params.separation_radius is not None
                            else agents[a].radius + agents[b].radius)
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2), np.asarray(rsum, dtype=float)


def formation_blocks(dim: int, delta, sigma: float, weight=1.0) -> tuple:
    """``(S, b)``: the formation rows ``S p_a - S p_b - b`` (``p_a - p_b - δ`` whitened by σ / ``weight``) — ``S``
    (..., dim, 2·dim) on agent a's state (agent b's is ``-S``), ``b`` (..., dim); ``delta`` (..., dim) and
    ``weight`` (...) for one support or many at once."""
    s = np.asarray(weight, dtype=float) / sigma
    return np.eye(dim, 2 * dim) * s[..., None, None], np.asarray(delta, dtype=float) * s[..., None]


def formation_rows_at(layout: Layout, a: int, b: int, k: int, delta, sigma: float, weight: float = 1.0) -> tuple:
    """``(keys, [A_a, A_b], b)`` of the formation factor of agents ``a``, ``b`` at support ``k``
    (:func:`formation_blocks`; the rows of :func:`formation_linear_at`, for :func:`planner.factors.base.linear_graph`)."""
    S, rhs = formation_blocks(layout.dim, delta, sigma, weight)
    return [int(layout.keys[a, k]), int(layout.keys[b, k])], [S, -S], rhs


def formation_linear_at(layout: Layout, a: int, b: int, k: int, delta, sigma: float, weight: float = 1.0):
    """The native formation factor of agents ``a``, ``b`` at support ``k``: ``p_a - p_b - δ`` whitened by
    σ / ``weight``."""
    return base.linear(*formation_rows_at(layout, a, b, k, delta, sigma, weight), whitened=True)


def separation_errors(layout: Layout, S: np.ndarray, rsum: np.ndarray, last: np.ndarray, j: np.ndarray, eps: float,
                      *, jac: bool):
    """``(indices, errors, Jacobians)`` of the interval separation hinges ``j`` of the ``"interval"`` mode, at their
    states ``S`` (n, 4, D) (``x_a,k, x_a,k+1, x_b,k, x_b,k+1``), per kind of interval — ``last`` (n,): the last
    one, which checks t_N too, one row more; ``rsum`` (n,) the pairs' radius sums (:func:`separation_error`, the
    factors' own function, unwhitened)."""
    T = int(layout.check_start[1] - layout.check_start[0])
    for m, coef in ((~last, layout.coef[:T]), (last, layout.coef[int(layout.check_start[-2]):])):
        jj = j[m[j]]
        if len(jj):
            e, Js = separation_error(S[jj, 0, None], S[jj, 1, None], S[jj, 2, None], S[jj, 3, None], coef,
                                     rsum[jj, None], eps, jac=jac)
            yield jj, e, Js


def interval_separation_factors(layout: Layout, a: int, b: int, k0: int, k1: int, rsum: float, eps: float,
                                noise) -> list:
    """The ``"interval"`` mode's separation hinges of agents ``a``, ``b`` over intervals ``[k0, k1)``: one
    self-evaluating factor per interval on its four states; ``noise(rows)`` gives the noise model."""
    out = []
    for k in range(k0, k1):
        s, t = layout.check_start[k], layout.check_start[k + 1]
        ks = [int(layout.keys[a, k]), int(layout.keys[a, k + 1]), int(layout.keys[b, k]), int(layout.keys[b, k + 1])]
        out.append(base.custom(noise(int(t - s)), ks, _local_separation_fn(layout.coef[s:t], rsum, eps)))
    return out


def build_graph(problem, params, *, total_time: float, init_states: np.ndarray | None = None,
                use_formation: bool = True, cull_pairs: bool = False, cull_margin: float = CULL_MARGIN,
                pair_intervals: int | None = None, hinges: bool = True) -> BuiltGraph:
    """Factor graph + initial values for a validated :class:`planner.PlanProblem`.

    ``init_states`` (A, n_support, 2·dim) overrides :func:`initial_states`.
    ``use_formation`` false drops the formation factors.  ``cull_pairs``:
    start with the separation windows culled at the initial values (else
    every window is active: the full cost at any values); either way
    :meth:`BuiltGraph.update_pairs` / :func:`planner.solve.optimize_built`
    keep the set up to date.  ``cull_margin`` [m]: the margin m of the
    culling rule.  ``pair_intervals``: intervals per culling window
    (default :func:`auto_pair_group`).  A formation edge's ``delta`` is one
    displacement (dim,) or one per support state (n_support, dim).
    ``hinges`` false leaves out the obstacle and speed-limit factors of the
    ``"interval"`` mode (for a caller that linearises them itself:
    :class:`planner.hinge_terms.HingeTerms`).
    """
    mode = params.factor_mode
    if mode not in FACTOR_MODES:
        raise ValueError(f"factor_mode must be one of {FACTOR_MODES}, got {mode!r}")
    agents = problem.agents
    A, N1, dim = len(agents), params.n_support, problem.dim
    N = N1 - 1
    D = 2 * dim
    dt = total_time / N
    L = make_layout(A, N1, dim, dt, params.check_inter)
    sdf = problem.sdf
    native = mode != "naive"
    g = gtsam.NonlinearFactorGraph()
    counts = dict(gp_prior=0, prior=0, obstacle=0, separation=0, formation=0, velocity_limit=0)
    qc = params.qc
    offsets, radii, n_sph = _spheres(agents, dim)
    gp_blocks = gp_prior_blocks(dt, qc, dim)
    _, coef1 = check_coefficients(dt, params.check_inter)

    # ---- separation pairs and their culling windows
    pairs, rsum = separation_pairs(agents, params)
    pwins = windows(N, pair_intervals if pair_intervals is not None else auto_pair_group(N))
    X0 = initial_states(problem, params, total_time) if init_states is None else np.asarray(init_states, dtype=float)

    obs_noise = {}
    def noise(rows, sigma):
        key = (rows, sigma)
        if key not in obs_noise:
            obs_noise[key] = gtsam.noiseModel.Isotropic.Sigma(rows, sigma)
        return obs_noise[key]

    def unit(rows):  # the batched factors return whitened rows
        key = (rows, None)
        if key not in obs_noise:
            obs_noise[key] = gtsam.noiseModel.Unit.Create(rows)
        return obs_noise[key]

    tags = []  # one tag per factor of the fixed graph, in graph order (BuiltGraph.tags)

    def add(tag, f):
        tags.append(tag)
        g.add(f)

    batch = None
    if mode == "batched":
        vmax = [ag.v_max if (params.velocity_limit and ag.v_max is not None) else np.inf for ag in agents]
        group = params.slice_intervals if params.slice_intervals is not None else auto_group(A, N)
        batch = BatchEvaluator(L, sdf, offsets, radii, params.epsilon, coef1, v_max=vmax, group=group, pairs=pairs,
                               radius_sum=rsum, eps_sep=params.separation_epsilon, pair_windows=pwins,
                               active=np.zeros((len(pairs), len(pwins)), dtype=bool), sigma_obs=params.sigma_obs,
                               sigma_velocity=params.sigma_velocity, sigma_separation=params.sigma_separation,
                               movers=problem.movers)
        for a in range(A):
            for gi in range(len(batch.groups)):
                ks = batch.agent_group_keys(a, gi)
                add(("agent_group", a, gi),
                    gtsam.CustomFactor(unit(int(batch.group_rows[gi])), ks, _agent_group_cb(batch, a, gi)))
                counts["agent_group"] = counts.get("agent_group", 0) + 1

    for a, ag in enumerate(agents):
        kk = L.keys[a]
        # priors
        prior = state_prior_linear_factor if native else state_prior_factor
        add(("prior", a, 0), prior(int(kk[0]), ag.start, ag.start_velocity, params.sigma_start,
                                   params.sigma_start_velocity, dim))
        add(("prior", a, N), prior(int(kk[-1]), ag.goal, ag.goal_velocity, params.sigma_goal,
                                   params.sigma_goal_velocity, dim))
        counts["prior"] += 2
        # GP priors
        for k in range(N):
            if native:
                add(("gp", a, k), gp_prior_linear_factor(int(kk[k]), int(kk[k + 1]), dt, qc, dim, blocks=gp_blocks))
            else:
                add(("gp", a, k), gp_prior_factor(int(kk[k]), int(kk[k + 1]), dt, qc, dim))
        counts["gp_prior"] += N
        if mode == "batched" or (mode == "interval" and not hinges):
            continue  # obstacles and speed limits: in the agent group factors above / linearised by the caller
        if problem.movers:
            raise InvalidProblemError(f"movers (space-time obstacles) need factor_mode 'batched', got {mode!r}")
        # obstacles
        nS = int(n_sph[a])
        off, rad = offsets[a, :nS], radii[a, :nS]
        for k in range(N):
            s, t = L.check_start[k], L.check_start[k + 1]
            k0, k1 = int(kk[k]), int(kk[k + 1])
            if mode == "interval":
                add(("obstacle", a, k), interval_obstacle_factor(L, a, k, sdf, off, rad, params.epsilon,
                                                                 noise((t - s) * nS, params.sigma_obs)))
                counts["obstacle"] += 1
            else:
                for c in range(s, t):
                    fn = _local_obstacle_fn(L.coef[c:c + 1], sdf, off, rad, params.epsilon)
                    if L.tau[c] == 0.0:  # the support state itself: unary, as GPMP2's ObstacleSDFFactor
                        add(("obstacle", a, k), base.custom(noise(nS, params.sigma_obs), [k0],
                                          lambda x, jac, fn=fn: (lambda r: (r[0], r[1][:1]))(fn(x, x, jac))))
                    elif L.tau[c] == dt:
                        add(("obstacle", a, k), base.custom(noise(nS, params.sigma_obs), [k1],
                                          lambda x, jac, fn=fn: (lambda r: (r[0], r[1][1:]))(fn(x, x, jac))))
                    else:
                        add(("obstacle", a, k), base.custom(noise(nS, params.sigma_obs), [k0, k1], fn))
                    counts["obstacle"] += 1
        # speed limit
        if params.velocity_limit and ag.v_max is not None:
            vm = float(ag.v_max)
            vn = gtsam.noiseModel.Isotropic.Sigma(1, params.sigma_velocity)
            for k in range(N1):
                add(("velocity_limit", a, k),
                    base.custom(vn, [int(kk[k])], lambda x, jac, vm=vm: velocity_limit_error(x, vm, jac=jac)))
                counts["velocity_limit"] += 1

    # ---- formation factors (interior support states; the ends are fixed by the priors)
    if use_formation:
        ids = {ag.id: i for i, ag in enumerate(agents)}
        for ei, edge in enumerate(problem.formation):
            a, b = ids[edge.a], ids[edge.b]
            delta = _edge_deltas(edge, N1, dim)
            wt = getattr(edge, "weight", None)
            wt = np.ones(N1) if wt is None else np.asarray(wt, dtype=float)
            for k in range(1, N1 - 1):
                if wt[k] < 1e-3:
                    continue  # the formation is released here (a passage narrower than the formation)
                if native:
                    add(("formation", ei, k), formation_linear_at(L, a, b, k, delta[k], params.sigma_formation, wt[k]))
                else:
                    add(("formation", ei, k), formation_factor(int(L.keys[a, k]), int(L.keys[b, k]), delta[k],
                                           params.sigma_formation / wt[k]))
                counts["formation"] += 1

    # ---- separation: one factor (batched) or the interval / check-point factors per (pair, window), made on demand
    eps_sep, sig_sep = params.separation_epsilon, params.sigma_separation

    def make_pair(p: int, w: int) -> list:
        a, b = (int(x) for x in pairs[p])
        k0, k1 = (int(x) for x in pwins[w])
        if mode == "batched":
            ks = batch.pair_window_keys(p, w)
            rows = (k1 - k0) * batch.T + (1 if k1 == N else 0)
            return [gtsam.CustomFactor(unit(rows), ks, _pair_window_cb(batch, p, w))]
        if mode == "interval":
            return interval_separation_factors(L, a, b, k0, k1, float(rsum[p]), eps_sep, lambda r: noise(r, sig_sep))
        out = []
        for k in range(k0, k1):
            s, t = L.check_start[k], L.check_start[k + 1]
            ks = [int(L.keys[a, k]), int(L.keys[a, k + 1]), int(L.keys[b, k]), int(L.keys[b, k + 1])]
            for c in range(s, t):  # "naive": one factor per check point
                out.append(base.custom(noise(1, sig_sep), ks, _local_separation_fn(L.coef[c:c + 1], rsum[p], eps_sep)))
        return out

    built = BuiltGraph(graph=g, initial=gtsam.Values(), layout=L, batch=batch, counts=counts, pairs=pairs,
                       pair_windows=pwins, active=np.zeros((len(pairs), len(pwins)), dtype=bool), radius_sum=rsum,
                       separation_epsilon=eps_sep, cull_margin=float(cull_margin), _base=g, _make_pair=make_pair,
                       _check_coef=coef1, _base_tags=tags)
    counts["pair_window_total"] = int(len(pairs) * len(pwins))
    if len(pairs):
        if cull_pairs:
            mask, built._last_pos = built._cull(X0)
        else:
            mask = np.ones((len(pairs), len(pwins)), dtype=bool)
        built._apply(mask)
    else:
        counts["pair_window"] = 0

    # ---- initial values
    init = built.initial
    for a in range(A):
        for k in range(N1):
            init.insert(int(L.keys[a, k]), np.array(X0[a, k], dtype=float))
    return built
