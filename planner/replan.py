"""Incremental replanning of a team's GPMP2 plan with iSAM2 (iGPMP2, Mukadam et al., for a formation).

:class:`IncrementalPlanner` keeps the factor graph of the current plan — every planned agent, the GP priors,
the obstacle hinges per interval, the formation factors and the separation hinges — in GTSAM's ``ISAM2``.  When
the map changes (obstacles the static map did not have, seen by the team) :meth:`IncrementalPlanner.replan`

1. picks the **switch** support state ``k_s``: the first support time at or after the requested switch time
   (the trackers change trajectory there; everything before it is the past or being driven now);
2. **moves the start priors** to ``k_s``: tight priors put each agent's state at ``k_s`` — the current plan's
   state there, or the state a tracker reported when it left its tube — so the new trajectory leaves the old one
   at ``t_s`` with the same position and velocity (both trajectories share the support state ``x_{k_s}``: the
   Hermite pieces meet exactly); the old priors (the plan's start, or the previous switch) agree with the past,
   which the updates do not move, and :meth:`IncrementalPlanner.prepare` removes them, and the past's hinge
   factors, off the latency path (removed at once, they make iSAM2 re-eliminate the past's cliques too);
3. **replaces the affected obstacle factors**: those of intervals at or after ``k_s`` whose check points (at
   the current estimate) come within reach of a changed region of the map (``regions``: world boxes from the
   live map; reach = ε + the largest body sphere + :data:`REACH_MARGIN_M`) are removed and added again against
   the new SDF; the rest stay as they are (their hinge is zero before and after: beyond ε of every change);
4. runs iSAM2 updates — each one relinearises only the variables whose linear delta exceeds the threshold and
   re-eliminates only the cliques above the changed factors — until the estimate moves less than ``tol``;
5. checks the new trajectories densely against the new SDF (the planner's own criterion); when the incremental
   solution stays in collision (the old route's homotopy class is blocked: a closed gap, a wall) it
   **reroutes**: the global route search from the switch states seeds Gauss–Newton on the plan from the switch
   (:mod:`planner.reroute_solve`: the same rows, hinges and line search, each step one banded solve in numpy —
   a new homotopy class reuses nothing of the old factorisation), whose iSAM2 graph :meth:`IncrementalPlanner.prepare`
   builds off the latency path; when that fails too it **falls back to a batch replan** with :func:`planner.plan`
   from the switch states (global route search: a new homotopy class) and restarts the incremental graph on that
   plan.

The plan must have uniform support times (a single-leg plan; :mod:`planner.sequence` documents chain legs
separately).  Numbers are SI: metres, seconds.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import gtsam
import numpy as np
import scipy.sparse as _sparse

from maps.outcome import Outcome

from .errors import InvalidProblemError, PlannerError
from .factors.base import linear_graph
from .factors.gp_prior import gp_prior_blocks
from .graph import _spheres, build_graph, check_positions, separation_errors
from .hinge_terms import HingeTerms
from .reroute_solve import RerouteSolve
from .factors.priors import state_prior_rows
from .planner import PlanProblem, PlanResult, PlanStatus, _adaptive_check_inter, checked_movers, plan
from .trajectory import Trajectory, team_dense_positions

__all__ = ["IncrementalPlanner", "ReplanResult", "REACH_MARGIN_M", "switch_error"]

MOVER_CHECK_S = 5.0
"""[s] a replan's dense check holds the trajectories to the margin against the predicted movers over this long from
the switch (``PlannerParams.mover_check_s``; the window in which :class:`maps.mover_tracker.MoverWatch` triggers a
replan for a prediction).  Beyond it a prediction has grown 5 cm per second ahead and is too uncertain to refuse a
replan on: the hinges still keep the plan away from it, and the replan its trigger asks for once it comes within
the window deals with it.  Held over the whole 8 s prediction, a person crossing the team's path made both the
incremental and the batch solution fail in ``tvf demo --scenario replan_person`` (clearance −0.105 m and 0.000 m
against the margin 0.013 m, against the disc grown by 0.3–0.4 m): no new generation, and the APF alone carried a
leader past the person at 0.02–0.07 m."""
REACH_MARGIN_M = 0.3
"""[m] slack added to ε + body radius when selecting the intervals a changed region affects: covers the
estimate moving during the update (the intervals are chosen at the estimate before it)."""
REROUTE_SEARCH_CELL_M = 0.1
"""[m] the reroute's route search lattice (block-min coarsening, never optimistic; a lattice without a route
is searched again on the field's own, planner.route.iter_routes): its route only seeds the updates, and the
dense check decides.  At the planner's 5 cm the search is about a third of a reroute's time."""
SEED_PAD_M = 1.2
"""[m] path length either side of a colliding stretch that :meth:`IncrementalPlanner._local_seed` re-seeds with it
(at least 2 supports): the detour's bend spread over it costs the GP prior less than the collision costs.  On
replan_box, 2 supports (0.3 m) let the updates pull the path back into the box and 4 (0.6 m) cost 48 ms; 8 (1.2 m)
settle in 5 updates (27 ms)."""
SEED_ALONG_COS = 0.7
"""[-] an agent's colliding stretch is re-seeded only when, at its deepest support, the field's gradient is within
about 45° of the path (|cos| ≥ this): the hinges would push it back along the path.  A gradient across the path
pushes it round the obstacle by itself (a whole box seen off-centre: 4 updates either way, the seed only costing
its search and the relinearisation of the moved stretch)."""
SEED_RAMP_FRACTION = 0.2
"""[-] share of a reroute seed's duration spent reaching cruise speed from the switch, and again coming to rest
(:func:`_retimed_seed`): cruise = 1.25× the mean speed (the smoothstep's peak is 1.5×)."""
SEED_SPEED_FRACTION = 1.0
"""[-] a reroute seed's cruise speed is at most this share of the slowest planned agent's ``v_max``.  Lower leaves
room for the leaders off the centre line, which go faster than it in the turns, but stretches the reroute's
duration: 0.9 made replan_wall 58.3 s instead of 56.4 s (known map: 45.5 s), for the same 3 updates."""
SEED_WINDOW_M = 1.0
"""[m] how far beyond a colliding stretch the local detour's route search looks (:meth:`_local_seed`)."""
SETTLE_RELATIVE = 1e-2
"""[-] the updates have settled when a step lowers the cost by less than this share of it (or the planner's own
``relative_tolerance``, if larger), no term is newly active and the step is taken.  At 1 % a step moves the
states by 1–2 cm, below what the trackers follow to; a replan is on the latency path.  Measured on replan_wall's
reroute: the cost fell 0.3–0.6 % per update after the third, for six more updates (9 → 4 updates, same
clearance and time to goal); replan_person 6 → 4, replan_gap_closed 7 → 5."""
STUCK_UPDATES = 2
STUCK_PROGRESS_M = 0.01
"""An incremental solution whose deepest check point is still inside an obstacle and has not come out by
``STUCK_PROGRESS_M`` over ``STUCK_UPDATES`` updates is given up (the batch fallback takes over)."""
SIGMA_SWITCH = 1e-4
REANCHOR_FRACTION = 0.25
"""Default ``reanchor_fraction``: after an incremental replan whose switch support is at least this share of the
graph (and ``REANCHOR_MIN_SUPPORTS``), the graph starts anew from the switch (:meth:`IncrementalPlanner._reanchor`)."""
REANCHOR_MIN_SUPPORTS = 4
LINE_SEARCH_MIN = 1.0 / 16.0
"""Smallest step of the backtracking line search along an update's Gauss–Newton step (halving from 1)."""
"""[m, m/s] σ of the switch priors: the new trajectory starts at the switch state to ~0.1 mm, 0.1 mm/s."""


@dataclass(frozen=True, kw_only=True)
class ReplanResult(Outcome):
    """Outcome of :meth:`IncrementalPlanner.replan`; ``succeeded``: status SUCCEEDED (:class:`maps.outcome.Outcome`)."""

    success_status = PlanStatus.SUCCEEDED

    status: PlanStatus
    trajectories: dict
    """{agent id: Trajectory} over the whole horizon: the old plan up to ``t_switch``, the new one after."""
    mode: str
    """``incremental`` (iSAM2 from the current plan), ``rerouted`` (the old homotopy class was blocked: the plan
    from the switch seeded on the global route from the switch states, solved by Gauss–Newton in numpy; its graph
    built by ``prepare()``), ``batch`` (fallback:
    :func:`planner.plan` from the switch states) or ``none`` (nothing left to replan)."""
    t_switch: float
    """[s] plan time at which the trackers change to the new trajectories (a support time)."""
    k_switch: int
    updates: int = 0
    """iSAM2 updates run."""
    relinearized: int = 0
    """Variables iSAM2 relinearised over all updates (only the separation hinges are left to iSAM2's own
    relinearisation; the obstacle and speed hinges count in ``terms_relinearized``)."""
    terms_relinearized: int = 0
    """Hinge terms (an interval's obstacle hinges, a state's speed limit) linearised anew over all updates
    (:class:`planner.hinge_terms.HingeTerms`); a batch step relinearises every term every iteration."""
    reeliminated: int = 0
    """Variables re-eliminated over all updates."""
    factors_replaced: int = 0
    """Obstacle factors removed and added again against the new SDF."""
    variables: int = 0
    """Variables in the graph."""
    time_s: float = 0.0
    min_clearance_m: float = math.inf
    clearance_by_agent: dict = field(default_factory=dict)
    min_separation_m: float = math.inf
    switch_error_m: float = 0.0
    """Largest position difference between old and new trajectories at ``t_switch`` over the agents."""
    switch_error_m_s: float = 0.0
    """Largest velocity difference at ``t_switch``."""
    message: str = ""


def _retimed_seed(X0: np.ndarray, T0: float, v0: float, v_cap: float, dt: float,
                  max_n: int = 100_000) -> np.ndarray | None:
    """(A, n, 2·dim) a reroute's seed at support spacing ``dt``: the route states ``X0`` (A, m, 2·dim), timed
    rest to rest over ``T0`` (:func:`planner.route.time_route`'s smoothstep, whose peak speed is 1.5× its mean),
    re-timed along the same paths with a trapezoidal speed profile of the formation centre: from ``v0`` (the
    team's speed at the switch) over the first :data:`SEED_RAMP_FRACTION` of the time, cruise, to rest over the
    last; same duration, cruise ≤ ``v_cap`` (the duration stretched where it would exceed it).  A seed above the
    speed limit starts every speed hinge active (the updates spend two of their five pulling it back, measured
    on replan_gap_closed); one that leaves the switch at rest starts with a velocity jump against the switch
    prior.  ``v0`` counts up to the mean speed (faster, the seed would reach the goal early and wait).  None when
    the seed would need more than ``max_n`` supports."""
    A, m, D = X0.shape
    dim = D // 2
    P0 = X0[..., :dim]
    C = P0.mean(axis=0)
    L = float(np.sum(np.linalg.norm(np.diff(C, axis=0), axis=1)))
    f, T = SEED_RAMP_FRACTION, max(float(T0), 0.0)
    if L <= 1e-9 or T <= 0:  # nowhere to go: the start, at rest
        n = int(math.ceil(T / dt)) + 1
        if n > max_n:
            return None
        S = np.repeat(X0[:, :1], max(n, 1), axis=1)
        S[:, :, dim:] = 0.0
        return S
    v_cap = v_cap if v_cap > 0 else math.inf
    v0 = min(max(v0, 0.0), v_cap, L / T)
    vc = (L - 0.5 * v0 * f * T) / (T * (1.0 - f))                 # ≥ L/T ≥ v0: the ramp accelerates
    if vc > v_cap:
        vc = v_cap
        T = L / (0.5 * v0 * f + vc * (1.0 - f))
    if T / dt > max_n:
        return None
    n = int(math.ceil(T / dt - 1e-9)) + 1
    if n > max_n:
        return None
    t = np.minimum(np.arange(n) * dt, T)
    ta = f * T
    s = np.where(t < ta, v0 * t + (vc - v0) * t * t / (2.0 * ta),
                 np.where(t <= T - ta, 0.5 * (v0 + vc) * ta + vc * (t - ta),
                          L - vc * (T - t) ** 2 / (2.0 * ta)))
    frac = np.clip(s / L, 0.0, 1.0)
    tau = np.interp(frac, _SMOOTHSTEP, _TAU)                     # the smoothstep's progress inverted
    t_r = tau * (m - 1)                                          # index into X0's uniform time grid
    j = np.arange(m)
    P = np.stack([np.stack([np.interp(t_r, j, P0[a, :, d]) for d in range(dim)], axis=-1) for a in range(A)])
    V = np.gradient(P, np.arange(n) * dt, axis=1) if n > 1 else np.zeros_like(P)
    return np.concatenate([P, V], axis=-1)


_TAU = np.linspace(0.0, 1.0, 2001)
_SMOOTHSTEP = 3 * _TAU ** 2 - 2 * _TAU ** 3


def _graph_edges(formation, n_support: int) -> tuple:
    """The formation edges a graph of ``n_support`` supports is built with: per-support displacements (and weights)
    of another number of supports count as their mean (and no weights)."""
    edges = []
    for e in formation:
        d = np.asarray(e.delta, dtype=float)
        if d.ndim == 2 and d.shape[0] != n_support:
            d = d.mean(axis=0)
        w = getattr(e, "weight", None)
        if w is not None and np.asarray(w).shape[0] != n_support:
            w = None
        edges.append(dataclasses.replace(e, delta=d, weight=w))
    return tuple(edges)


def _uniform_times(trajs) -> np.ndarray:
    times = np.asarray(trajs[0].times, dtype=float)
    for tr in trajs[1:]:
        if tr.times.shape != times.shape or not np.allclose(tr.times, times, rtol=0, atol=1e-9):
            raise InvalidProblemError("incremental replanning needs every agent on the same support times")
    d = np.diff(times)
    if not np.allclose(d, d[0], rtol=1e-9, atol=1e-9):
        raise InvalidProblemError("incremental replanning needs uniform support times (one leg, not a chain of legs)")
    return times


def _box_distance(P: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(n,) distance from each point of ``P`` (n, 2) to the nearest axis-aligned box (B, 4: x0, y0, x1, y1)."""
    if not len(boxes):
        return np.full(len(P), np.inf)
    dx = np.maximum(np.maximum(boxes[None, :, 0] - P[:, None, 0], P[:, None, 0] - boxes[None, :, 2]), 0.0)
    dy = np.maximum(np.maximum(boxes[None, :, 1] - P[:, None, 1], P[:, None, 1] - boxes[None, :, 3]), 0.0)
    return np.sqrt((dx * dx + dy * dy).min(axis=1))  # the root of the smallest square (monotone): one per point


def _switch_index(times: np.ndarray, t_switch: float) -> int:
    """Index of the first support time at or after ``t_switch`` (``len(times)`` when the plan ends before)."""
    return int(np.searchsorted(times, float(t_switch) - 1e-9))


def _handed_rows(cur: list):
    """A ``CustomFactor`` error function returning the rows in ``cur[0]`` — ``(e, [J, ...])``, computed beforehand
    for the states it is linearised at — whatever the ``Values`` (only :meth:`IncrementalPlanner._relinearise_separation`
    calls it, right after setting them)."""
    def fn(this, values, H):
        e, Js = cur[0]
        if H is not None:
            for i, J in enumerate(Js):
                H[i] = J
        return e
    return fn


def _switch_support_time(times: np.ndarray, t_switch: float) -> float:
    """[s] the first support time at or after ``t_switch``; the last one when the plan ends before."""
    return float(times[min(_switch_index(times, t_switch), len(times) - 1)])


class IncrementalPlanner:
    """The current plan of a team in iSAM2 (module docstring).

    ``problem`` is the problem the plan was made for (its SDF: the map then), ``result`` the plan
    (:func:`planner.plan`'s result, uniform support times).  ``relinearize_threshold``: iSAM2's per-variable
    relinearisation threshold [m, m/s]: a hinge term is linearised anew when one of its states moved more than
    this since it was linearised (:class:`planner.hinge_terms.HingeTerms`), iSAM2 uses it for the separation
    hinges.  Each update is a Gauss–Newton step of iSAM2 followed by a backtracking line search on the true
    cost: full Gauss–Newton steps on the obstacle hinge oscillate (out of the obstacle beyond ε, where the hinge
    has no gradient, and back in: measured on a box dropped on a 2-leader route).

    After a batch fallback the graph of the new plan is built lazily, by :meth:`prepare` (the next
    :meth:`replan` calls it): the new trajectories go out first.  ``reanchor_fraction``: after an incremental
    replan whose switch support is at least this share of the graph, :meth:`prepare` also starts the graph anew
    from the switch (:meth:`_reanchor`; > 1: never).
    """

    def __init__(self, problem: PlanProblem, result: PlanResult, *, relinearize_threshold: float = 0.01,
                 reanchor_fraction: float = REANCHOR_FRACTION, t_offset: float = 0.0):
        self._threshold = float(relinearize_threshold)
        self._reanchor_fraction = float(reanchor_fraction)
        self._pending = None
        self._next_offset = float(t_offset)  # [s] plan time of the result's time 0
        t_first = float(next(iter(result.trajectories.values())).times[0])  # the start states' time, result clock
        self.movers = tuple(m.shifted(-(self._next_offset + t_first)) for m in problem.movers)
        """Predicted moving discs the hinges avoid (:class:`maps.moving.PredictedDisc`), on the plan's clock (the
        times of :meth:`trajectories`); :meth:`replan` ``movers=`` replaces them."""
        self._start(problem, result)

    def prepare(self) -> bool:
        """Build the incremental graph of the plan a batch fallback made, if one is waiting; returns whether it did
        (call it when idle: otherwise the next :meth:`replan` pays for it).  Also linearises the hinges at the last
        replan's solution and hands the factors to iSAM2 (:meth:`_iterate` stops as soon as it knows the solution is
        settled: those factors are for the next replan, not this one's result)."""
        carry, self._carry = self._carry, None
        old, self._superseded = self._superseded, []
        if self._pending is None and (carry is not None or old):
            rem = []
            for tag in old:  # the priors on the past that the last replan's switch priors superseded
                rem += self.index.pop(tag, [])
                self._fixed.pop(tag, None)
                self._prior_cost.pop(tag, None)
                self._prior_stack = None
            g, htags, stags = gtsam.NonlinearFactorGraph(), [], []
            if carry is not None:
                ev, near, k_from, forced = carry
                hg, htags, hrem, _ = self.terms.relinearise(ev, near, k_from=k_from, forced=forced)
                sg, stags, srem = self._relinearise_separation(ev.X)
                g.push_back(hg)
                g.push_back(sg)
                rem += hrem + srem
            idx = list(self.isam.update(g, gtsam.Values(), rem).getNewFactorsIndices())
            self.terms.placed(htags, idx[:len(htags)])
            self._placed_separation(stags, idx[len(htags):])
        if self._pending is None:
            return False
        problem, result, offset = self._pending
        self._pending = None
        if callable(problem):
            problem = problem()
        self._next_offset = offset
        self._start(problem, result)
        return True

    def shift(self, dt: float) -> None:
        """Move the plan ``dt`` [s] later on the plan's clock (a chained later leg whose earlier leg was replanned
        longer or shorter: :class:`planner.sequence_replan.SequenceReplanner`).  Nothing else changes: the graph's
        factors are on support indices, not times."""
        dt = float(dt)
        self.t_offset += dt
        self.terms.t0 += dt  # the movers stay where they are on the plan's clock
        if self._pending is not None:
            problem, result, offset = self._pending
            self._pending = (problem, result, offset + dt)

    # ------------------------------------------------------------------ graph
    def _start(self, problem: PlanProblem, result: PlanResult) -> None:
        trajs = [result.trajectories[a.id] for a in problem.agents]
        times = _uniform_times(trajs)
        X = np.stack([np.asarray(tr.states, dtype=float) for tr in trajs])
        N1 = len(times)
        p = dataclasses.replace(problem.params, factor_mode="interval", n_support=N1, mover_check_s=MOVER_CHECK_S)
        # the movers are this planner's (plan clock, self.movers), never its problem's: HingeTerms evaluates them
        prob = dataclasses.replace(problem, formation=_graph_edges(problem.formation, N1), params=p, movers=())
        p = dataclasses.replace(p, check_inter=_adaptive_check_inter(prob, X, p.check_inter))
        prob = dataclasses.replace(prob, params=p)
        built = build_graph(prob, p, total_time=float(times[-1] - times[0]), init_states=X, use_formation=p.use_formation,
                            cull_pairs=True,  # pair windows beyond reach carry no factor (the dense check decides)
                            hinges=False)     # obstacle and speed hinges: HingeTerms
        ip = gtsam.ISAM2Params()
        # every factor iSAM2 holds is linear: the GP, formation and prior factors are, and the hinges are linearised
        # here (HingeTerms; the separation hinges by _relinearise_separation), so iSAM2 never relinearises (its
        # linearisation point stays the first plan's states, self._theta)
        ip.enableRelinearization = False
        ip.enableDetailedResults = False
        ip.findUnusedFactorSlots = True
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(0.0)  # exact back-substitution: the line search evaluates the true cost at it
        ip.setOptimizationParams(gn)
        self.isam = gtsam.ISAM2(ip)
        self.problem = prob
        self.params = p
        self.layout = L = built.layout
        self.times = times
        self.states = X  # the current plan's support states (A, N1, D)
        self._offsets, self._radii, self._nsph = _spheres(prob.agents, prob.dim)
        self._rmax = float(np.max(self._radii)) + float(np.max(np.abs(self._offsets)))
        self._reach = p.epsilon + self._rmax + REACH_MARGIN_M
        self._near = p.epsilon + REACH_MARGIN_M  # the same reach, on the body spheres' clearance
        from . import route  # noqa: F401  (the fallbacks' route search: imported now, not on the latency path)
        from skimage.graph import MCP_Geometric  # noqa: F401  (which the route search imports on first use)
        from .factors.obstacle import check_coefficients

        self._coef = check_coefficients(L.dt, p.check_inter)[1]
        self._gp_blocks = gp_prior_blocks(float(L.dt), p.qc, prob.dim)  # the reroute solve's GP rows
        vmax = [ag.v_max if (p.velocity_limit and ag.v_max is not None) else np.inf for ag in prob.agents]
        self.terms = HingeTerms(L, self._offsets, self._radii, self._nsph, self._coef, eps=p.epsilon,
                                sigma_obs=p.sigma_obs, v_max=vmax, sigma_velocity=p.sigma_velocity,
                                threshold=self._threshold)
        self.terms.set_movers(getattr(self, "movers", ()), float(getattr(self, "_next_offset", 0.0)) + float(times[0]))
        # the fixed factors (everything but the hinges, which HingeTerms owns) in iSAM2 and in the cost graph the
        # line search evaluates (separation hinges included: Python-owned Values, no copies)
        g, tags = gtsam.NonlinearFactorGraph(), []
        self._fixed: dict = {}
        pos = {int(k): (a, i) for a, row in enumerate(L.keys) for i, k in enumerate(row)}
        self._sep = []  # _sep_item's
        self._sep_rows = [None]  # the rows _relinearise_separation hands GTSAM, one factor at a time
        self._sep_arrays = None  # _separation_cost's arrays, and the list they are of
        self._pairs, self._rsum, self._cull_margin = built.pairs, built.radius_sum, built.cull_margin
        for i, tag in enumerate(built.tags):
            if tag[0] in ("obstacle", "velocity_limit"):
                continue
            f = built.graph.at(i)
            self._fixed.setdefault(tag, []).append(f)
            if tag[0] == "separation":
                self._sep.append(self._sep_item(f, np.array([pos[int(k)] for k in f.keys()]), self._rsum[tag[1]]))
                continue
            g.add(f)
            tags.append(tag)
        self._theta = X
        ev = self.terms.evaluate(X, problem.sdf)
        hg, htags, _, _ = self.terms.relinearise(ev, ev.clear <= self._near, k_from=0)
        sg, stags, _ = self._relinearise_separation(X)
        g.push_back(hg)
        g.push_back(sg)
        res = self.isam.update(g, built.initial)
        idx = list(res.getNewFactorsIndices())
        self.index: dict = {}
        for tag, i in zip(tags, idx[:len(tags)]):
            self.index.setdefault(tag, []).append(int(i))
        n = len(tags)
        self.terms.placed(htags, idx[n:n + len(htags)])
        self._placed_separation(stags, idx[n + len(htags):])
        self._cost_graph = None
        self._carry = None  # the last replan's solution (evaluation, near, k_from, forced): prepare() linearises it
        # key -> its rank in the agent-major state vector (the order of X)
        self._key_index = {int(k): i for i, k in enumerate(L.keys.reshape(-1))}
        # per prior tag: its rows of the cost system (a replan replaces the switch priors only)
        self._prior_cost = {tag: self._prior_block_of(fs[0]) for tag, fs in self._fixed.items()
                            if tag[0] in ("prior", "switch")}
        self._prior_stack = None  # _prior_sum's stacked blocks of _prior_cost (made on first use)
        self._fixed_cost(X)  # the line search's cost system, built with the graph (off a replan's latency path)
        self.sdf = problem.sdf
        self.priors = {a: ("prior", a, 0) for a in range(len(prob.agents))}
        self._superseded: list = []  # prior tags a replan's switch priors superseded: prepare() drops them
        self._switch_states: dict = {}  # the state each current switch prior pins, by its tag
        self._trajs = None  # trajectories()'s, with the states, offset and times they are of
        self.variables = int(X.shape[0] * X.shape[1])
        self.t_offset = float(getattr(self, "_next_offset", 0.0))
        """[s] plan time of the graph's first support state (after a batch fallback: the switch time)."""

    def _relinearise_separation(self, X: np.ndarray):
        """Linear factors for the separation hinges whose states moved more than the threshold since they were
        linearised: ``(graph, slots, indices to remove)``.  Which moved, and their errors and Jacobians, in one
        numpy pass (:func:`planner.factors.separation.separation_error`, the factors' own function); GTSAM turns
        each into its whitened four-key factor at a Python-owned ``Values`` of its own four states through a
        factor that hands it the rows computed here (its Python API has no four-key ``JacobianFactor``)."""
        g, slots, remove = gtsam.NonlinearFactorGraph(), [], []
        sep = self._separation_cost()
        if sep is None:
            return g, slots, remove
        S = X[sep[0][..., 0], sep[0][..., 1]]                                  # (n, 4, D)
        lin = np.stack([np.full(S.shape[1:], np.nan) if it[3] is None else it[3] for it in self._sep])
        moved = np.flatnonzero(~(np.abs(S - lin).max(axis=(1, 2)) <= self._threshold))  # NaN: never linearised
        if not len(moved):
            return g, slots, remove
        rows = {}
        for j, e, Js in separation_errors(self.layout, S, sep[1], sep[2], moved, self.params.separation_epsilon,
                                          jac=True):
            for i, jj in enumerate(j):
                rows[int(jj)] = (e[i], [J[i] for J in Js])
        cur = self._sep_rows
        for j in moved:
            j = int(j)
            item = self._sep[j]
            f, fidx = item[0], item[2]
            v = gtsam.Values()
            for key, x in zip(f.keys(), S[j]):
                v.insert(int(key), x)
            if fidx >= 0:
                remove.append(fidx)
                item[2] = -1
            item[3] = S[j]
            cur[0] = rows[j]
            g.add(gtsam.LinearContainerFactor(item[5].linearize(v), v))
            slots.append(j)
        cur[0] = None
        return g, slots, remove

    def _placed_separation(self, slots, indices) -> None:
        for j, i in zip(slots, indices):
            self._sep[j][2] = int(i)

    def _fixed_cost(self, X: np.ndarray) -> float:
        """Error of the fixed factors (GP, formation, priors, separation) at ``X``.

        All but the separation hinges are linear with their linearisation point at 0, so their error is
        ``½‖A x - b‖²`` with GTSAM's sparse Jacobian of them (columns in key order = agent-major, the order of
        ``X``); the separation hinges (few: culled to the pairs within reach) are evaluated by GTSAM.  The start
        and switch priors (what a replan changes) are a second, small ``A x - b``: the rest is linearised once
        per graph."""
        if self._cost_graph is None:
            lin = [f for tag, fs in self._fixed.items() if tag[0] not in ("prior", "switch", "separation")
                   for f in fs]
            self._cost_graph = self._sparse_cost(lin) + (self._separation_cost(),)
        Am, bm, sep = self._cost_graph
        x = X.reshape(-1)
        r = Am @ x - bm
        c = 0.5 * float(r @ r) + self._prior_sum(x)
        if sep is not None:
            S = X[sep[0][..., 0], sep[0][..., 1]]                          # (n, 4, D): x_a,k, x_a,k+1, x_b,k, x_b,k+1
            for _, e, _ in separation_errors(self.layout, S, sep[1], sep[2], np.arange(len(S)),
                                             self.params.separation_epsilon, jac=False):
                c += 0.5 * float(np.sum(e * e)) / self.params.sigma_separation ** 2
        return c

    def _past_cost(self, X: np.ndarray, k_s: int) -> float:
        """The part of :meth:`_fixed_cost` at ``X`` from the linear rows and priors on supports ≤ ``k_s`` only (the
        past and the switch state, which the updates do not move); the separation hinges count as the future."""
        Am, bm, _ = self._cost_graph
        N1, D = self.layout.n_support, self.layout.D
        cached = getattr(self, "_row_kmax", None)
        if cached is None or cached[0] is not Am:
            kc = (np.arange(Am.shape[1]) // D) % N1                  # support index of each column (agent-major)
            kmax = np.full(Am.shape[0], N1, dtype=np.int64)
            nz = np.diff(Am.indptr) > 0
            if nz.any():
                kmax[nz] = np.maximum.reduceat(kc[Am.indices], Am.indptr[:-1][nz])
            cached = self._row_kmax = (Am, kmax)
        m = cached[1] <= k_s
        x = X.reshape(-1)
        r = (Am @ x - bm)[m]
        return 0.5 * float(r @ r) + self._prior_sum(x, k_s)

    def _separation_cost(self):
        """``(states (n, 4, 2) as (a, k), radius sums (n,), last interval (n,))`` of the separation hinges, for
        :meth:`_fixed_cost` and :meth:`_relinearise_separation` to evaluate in one numpy pass
        (:func:`planner.graph.separation_errors`: GTSAM calling each factor back into Python cost ~50 µs a factor, most of a
        close formation's replan), or None when there are none.  Made once per list of hinges."""
        if not self._sep:
            return None
        made = self._sep_arrays
        if made is None or made[0] is not self._sep or len(made[1][0]) != len(self._sep):
            ak = np.stack([item[1] for item in self._sep]).astype(np.int64)
            self._sep_arrays = (self._sep, (ak, np.array([item[4] for item in self._sep]),
                                            ak[:, 0, 1] == self.layout.n_support - 2))
        return self._sep_arrays[1]

    def _sep_item(self, f, ak: np.ndarray, rsum: float) -> list:
        """A separation hinge's bookkeeping: ``[its factor, its (a, k) states (4, 2), iSAM2 index or -1, the states
        it was linearised at (None: never), the pair's radius sum, the factor that hands GTSAM its rows]``."""
        return [f, ak, -1, None, float(rsum), gtsam.CustomFactor(f.noiseModel(), f.keys(), _handed_rows(self._sep_rows))]

    def _prior_sum(self, x: np.ndarray, k_max: int | None = None) -> float:
        """½ Σ of the priors' squared whitened rows at the state vector ``x`` (only those on supports ≤ ``k_max``,
        when given)."""
        D, N1 = self.layout.D, self.layout.n_support
        made = self._prior_stack
        if made is None or made[0] is not self._prior_cost or made[1] != len(self._prior_cost):
            # stacked once per set of priors (the line search asks at every trial step); a prior without its
            # velocity rows (σ_v None) is padded with zero rows, which add nothing
            blocks = list(self._prior_cost.values())
            c0 = np.array([c for c, _, _ in blocks], dtype=np.int64).reshape(-1)
            m = max((len(b) for _, _, b in blocks), default=D)
            Ap, bp = np.zeros((len(blocks), m, D)), np.zeros((len(blocks), m))
            for i, (_, a, b) in enumerate(blocks):
                Ap[i, :len(b)], bp[i, :len(b)] = a, b
            made = self._prior_stack = (self._prior_cost, len(blocks), c0[:, None] + np.arange(D), (c0 // D) % N1,
                                        Ap, bp)
        _, _, cols, k, Ap, bp = made
        if k_max is not None:
            m = k <= k_max
            cols, Ap, bp = cols[m], Ap[m], bp[m]
        r = np.einsum("pij,pj->pi", Ap, x[cols]) - bp
        return 0.5 * float(np.sum(r * r))

    def _prior_block(self, row) -> tuple:
        """``(c0, A, b)``: a one-key linear row ``(keys, [A], b)`` (a prior) on the state vector's ``[c0, c0 + D)``."""
        keys, As, b = row
        return self._key_index[int(keys[0])] * self.layout.D, np.asarray(As[0], dtype=float), np.asarray(b, dtype=float)

    def _prior_block_of(self, f) -> tuple:
        """:meth:`_prior_block` of a one-key linear factor, from GTSAM's Jacobian of it."""
        Am, bm = self._sparse_cost([f])
        c0 = self._key_index[int(f.keys()[0])] * self.layout.D
        return c0, Am[:, c0:c0 + self.layout.D].toarray(), bm

    def _sparse_cost(self, factors) -> tuple:
        """``(A, b)``: the linear ``factors`` (linearisation point 0) as one sparse system over the whole state
        vector (columns agent-major, the order of ``X``)."""
        D = self.layout.D
        n = int(self.layout.keys.size * D)
        g = gtsam.NonlinearFactorGraph()
        for f in factors:
            g.add(f)
        keys = sorted({int(k) for f in factors for k in f.keys()})
        if not keys:
            return _sparse.csr_matrix((0, n)), np.zeros(0)
        zero = gtsam.Values()
        for k in keys:
            zero.insert(k, np.zeros(D))
        T = g.linearize(zero).sparseJacobian_()
        i, j = T[0].astype(np.int64) - 1, T[1].astype(np.int64) - 1  # 1-based (MATLAB convention)
        m = int(i.max()) + 1 if len(i) else 0
        rhs = j == len(keys) * D  # columns: the graph's keys in sorted order, then b
        # a column of the sub-system (its key's rank among the sorted keys, the component) -> the whole vector's
        glob = np.array([self._key_index[k] for k in keys], dtype=np.int64)
        cols = glob[j[~rhs] // D] * D + j[~rhs] % D
        Am = _sparse.csr_matrix((T[2][~rhs], (i[~rhs], cols)), shape=(m, n))
        bm = np.zeros(m)
        np.add.at(bm, i[rhs], T[2][rhs])
        return Am, bm

    def trajectories(self) -> dict:
        """{agent id: Trajectory} of the current plan (the last successful replan's), on the plan's clock."""
        if self._pending is not None:
            _, r, offset = self._pending
            return {a: Trajectory(agent_id=a, times=tr.times - tr.times[0] + offset, states=tr.states, role=tr.role)
                    for a, tr in r.trajectories.items()}
        made = self._trajs
        if made is None or made[0] is not self.states or made[1] != self.t_offset or made[2] is not self.times:
            times = self.times + self.t_offset  # made again only when the plan or its clock changed
            made = self._trajs = (self.states, self.t_offset, self.times,
                                  {ag.id: Trajectory(agent_id=ag.id, times=times, states=self.states[i])
                                   for i, ag in enumerate(self.problem.agents)})
        return dict(made[3])

    def estimate(self) -> np.ndarray:
        """(A, N1, 2·dim) the current iSAM2 estimate of every support state: its (fixed) linearisation point plus
        the solved delta (keys sort agent-major: the order of the states)."""
        return self._theta + self.isam.getDelta().vector().reshape(self._theta.shape)

    def _affected_intervals(self, X: np.ndarray, k_s: int, regions) -> np.ndarray:
        """(A, N) bool: intervals from ``k_s`` on whose check points come within reach of a changed region."""
        L = self.layout
        A, N = L.n_agents, L.n_support - 1
        out = np.zeros((A, N), dtype=bool)
        if regions is None:
            out[:, k_s:] = True
            return out
        # each box once (a caller may pass the same changed window once per scan: 92 boxes, 3 of them different, on
        # replan_two_goals' second replan before maps.live_map.add_boxes); a dict keeps the order, np.unique is 4× dearer
        boxes = np.asarray(regions, dtype=float).reshape(-1, 4)
        boxes = np.array(list(dict.fromkeys(map(tuple, boxes.tolist()))), dtype=float).reshape(-1, 4)
        Pc, Pe = check_positions(X[:, k_s:], self._coef)              # the remaining horizon only
        # the boxes within reach of the remaining check points' bounding box: a scan changes tiles all round the
        # team, most of them far from its plan
        lo = np.minimum(Pc[..., :2].min(axis=(0, 1, 2)), Pe[:, :2].min(axis=0)) - self._reach  # t_N is checked too
        hi = np.maximum(Pc[..., :2].max(axis=(0, 1, 2)), Pe[:, :2].max(axis=0)) + self._reach
        boxes = boxes[(boxes[:, 0] <= hi[0]) & (boxes[:, 2] >= lo[0]) & (boxes[:, 1] <= hi[1]) & (boxes[:, 3] >= lo[1])]
        if not len(boxes):
            return out
        T = Pc.shape[2]
        d = _box_distance(Pc[..., :2].reshape(-1, 2), boxes).reshape(A, N - k_s, T).min(axis=2)
        d[:, -1] = np.minimum(d[:, -1], _box_distance(Pe[:, :2], boxes))
        out[:, k_s:] = d <= self._reach
        return out

    def _mover_intervals(self, X: np.ndarray, k_s: int, movers) -> np.ndarray:
        """(A, N) bool: intervals from ``k_s`` on whose check points come within reach of one of ``movers`` at
        the check points' own times."""
        L = self.layout
        A, N = L.n_agents, L.n_support - 1
        out = np.zeros((A, N), dtype=bool)
        if not movers:
            return out
        from maps.moving import predicted_distance

        from .factors.obstacle import check_times

        Pc, _ = check_positions(X[:, k_s:], self._coef)               # (A, N - k_s, T, dim): the remaining horizon
        T = Pc.shape[2]
        tc = np.broadcast_to(check_times(self.t_offset + float(self.times[0]), float(L.dt), k_s, N - k_s, T)[None],
                             (A, N - k_s, T))
        d, _ = predicted_distance(Pc[..., :2].reshape(-1, 2), tc.reshape(-1), movers)
        out[:, k_s:] = d.reshape(A, N - k_s, T).min(axis=2) <= self._reach
        return out

    # ------------------------------------------------------------------ replan
    def replan(self, sdf, *, t_switch: float, states: dict | None = None, regions=None, max_updates: int = 30,
               tol: float = 1e-4, fallback: bool = True, cancel=None, movers=None) -> ReplanResult:
        """Replan on ``sdf`` (the live map's field, same extent conventions as the plan's) from ``t_switch``.

        ``states``: {agent id: (2·dim,) state [p; v]} to start from at the switch (an agent off its tube);
        default the current plan's state there.  ``regions``: (B, 4) world boxes (x0, y0, x1, y1) where the map
        changed; None = everything may have changed (every obstacle term from the switch on is relinearised).
        ``movers``: the moving obstacles predicted now (:class:`maps.moving.PredictedDisc`, plan clock), replacing
        :attr:`movers` (None: keep them); the terms near the old and the new predictions are relinearised.
        """
        t0 = time.perf_counter()
        self.prepare()
        old_movers = self.movers
        if movers is not None:
            movers = checked_movers(movers)
            self.movers = movers
            self.terms.set_movers(movers, self.t_offset + float(self.times[0]))
        L, prob, p = self.layout, self.problem, self.params
        times = self.times + self.t_offset
        A, N1, dim = L.n_agents, L.n_support, prob.dim
        k_s = _switch_index(times, t_switch)
        old = self.trajectories()
        if k_s >= N1 - 1:
            return ReplanResult(status=PlanStatus.SUCCEEDED, trajectories=old, mode="none",
                                t_switch=float(times[-1]), k_switch=N1 - 1, variables=self.variables,
                                time_s=time.perf_counter() - t0, message="the plan ends before the switch time")
        X_old = self.states
        xs = X_old[:, k_s].copy()
        for i, ag in enumerate(prob.agents):
            if states and ag.id in states:
                v = np.asarray(states[ag.id], dtype=float).reshape(-1)
                if v.shape != (2 * dim,) or not np.all(np.isfinite(v)):
                    raise InvalidProblemError(f"switch state of {ag.id!r} must be {2 * dim} finite numbers [p; v]")
                xs[i] = v
        # the old plan's remaining path crosses a large obstacle of the new map (a wall, a closed gap): no local
        # deformation gets round it (plan()'s own rule for its straight line) — straight to the reroute, the old
        # graph untouched (it is replaced by the new plan's, or kept as it was when no new plan is found)
        if fallback and not self._crosses_only_small(sdf, k_s):
            why = "the remaining plan crosses a large obstacle of the live map"
            rr = self._reroute(sdf, old, xs, k_s, t0, why, max_updates, tol, cancel)
            if rr is not None:
                return rr
            return self._batch(sdf, old, xs, k_s, t0, 0, 0, 0, 0, cancel, why)
        # -- the factor changes: switch priors; hinges of the changed regions relinearised on the new field
        remove, tags = [], []
        rows = [state_prior_rows(int(L.keys[a, k_s]), xs[a, :dim], xs[a, dim:], SIGMA_SWITCH, SIGMA_SWITCH, dim)
                for a in range(A)]
        new = linear_graph(rows, self.terms._zero())
        for a in range(A):
            tag, was = ("switch", a, k_s), self.priors[a]
            pinned = self._switch_states.pop(was, None)
            if was[2] < k_s and (pinned is None or np.array_equal(pinned, X_old[a, was[2]])):
                # a prior on the past (the start's, or an earlier switch's whose state the plan has there) agrees
                # with the plan, which the updates do not move there: prepare() drops it off the latency path
                # (removed now, it and the past's hinge factors made the first update re-eliminate the past's
                # cliques too: 34 → 28 variables on replan_two_goals' second replan)
                self._superseded.append(was)
            else:
                # on the switch support or after it (a switch asked for earlier than the last), or a failed
                # replan's switch state the plan does not have (a tracker off its tube): goes now
                remove += self.index.pop(was, [])
                self._fixed.pop(was, None)
                self._prior_cost.pop(was, None)
            self._switch_states[tag] = xs[a].copy()
            tags.append(tag)
            self._fixed[tag] = [new.at(a)]
            self._prior_cost[tag] = self._prior_block(rows[a])
            self._prior_stack = None
            self.priors[a] = tag
        forced = self._affected_intervals(X_old, k_s, regions)
        if movers is not None:
            forced |= self._mover_intervals(X_old, k_s, old_movers + self.movers)
        X = X_old.copy()
        X[:, k_s] = xs
        X, seeded, ev0 = self._local_seed(sdf, X, k_s) if fallback else (X, 0, None)
        relin0 = self.terms.relinearised
        X, st = self._iterate(X, sdf, k_s, new, tags, remove, forced, max_updates, tol, cancel, ev0=ev0)
        self.sdf = sdf
        status, trajs, clear, sep, msg = self._stitch(sdf, old, X_old, X, xs, k_s, times)
        ok = status == PlanStatus.SUCCEEDED
        why = f"iSAM2 stayed in collision ({msg})"
        if not ok and fallback:
            # the old homotopy class is blocked: the global route from the switch states seeds this planner's own
            # Gauss–Newton solve (planner.reroute_solve), the batch planner if that fails too
            rr = self._reroute(sdf, old, xs, k_s, t0, why, max_updates, tol, cancel)
            if rr is not None:
                return rr
        if ok or not fallback:
            if ok:
                self.states = np.stack([trajs[ag.id].states for ag in prob.agents])
                self._reanchor(sdf, k_s)
            ep, evs = switch_error(old, trajs, float(times[k_s]))
            out = ReplanResult(status=status, trajectories=trajs, mode="incremental", t_switch=float(times[k_s]),
                               k_switch=k_s, updates=st["updates"], relinearized=st["relin"],
                               reeliminated=st["reelim"], factors_replaced=st["replaced"], variables=self.variables,
                               terms_relinearized=self.terms.relinearised - relin0,
                               time_s=time.perf_counter() - t0, min_clearance_m=min(clear.values()),
                               clearance_by_agent=clear, min_separation_m=sep, switch_error_m=ep, switch_error_m_s=evs,
                               message=(f"iSAM2: {st['updates']} updates, {st['replaced']} obstacle factors made"
                                        + (f", {seeded} agent(s) started on a local detour" if seeded else "")
                                        if ok else f"iSAM2: {msg}"))
            return out
        return self._batch(sdf, old, xs, k_s, t0, st["updates"], st["relin"], st["reelim"], st["replaced"], cancel,
                           why, terms=self.terms.relinearised - relin0)

    def switch_time(self, t_switch: float) -> float:
        """[s] the support time :meth:`replan` switches at when asked for ``t_switch``: the first support time at or
        after it (the plan's last one when it ends before), on the plan's clock."""
        if self._pending is not None:  # the times trajectories() gives, without making the trajectories
            _, r, offset = self._pending
            tr = next(iter(r.trajectories.values()))
            return _switch_support_time(tr.times - tr.times[0] + offset, t_switch)
        return _switch_support_time(self.times + self.t_offset, t_switch)

    def _switch_agents(self, xs: np.ndarray) -> tuple:
        """The problem's agents starting at the switch states ``xs`` (A, 2·dim) [p; v]."""
        dim = self.problem.dim
        return tuple(dataclasses.replace(ag, start=xs[i, :dim], start_velocity=xs[i, dim:])
                     for i, ag in enumerate(self.problem.agents))

    @staticmethod
    def _switch_prior(params):
        """``params`` with the start prior at the switch prior's σ (a graph that starts at the switch)."""
        return dataclasses.replace(params, sigma_start=SIGMA_SWITCH, sigma_start_velocity=SIGMA_SWITCH)

    @staticmethod
    def _pace(old: dict) -> float:
        """[m/s] the old plan's pace: its fastest agent's mean speed along its path."""
        return max(float(np.sum(np.linalg.norm(np.diff(tr.positions, axis=0), axis=1))) /
                   max(float(tr.times[-1] - tr.times[0]), 1e-9) for tr in old.values())

    def _reanchor(self, sdf, k_s: int) -> None:
        """After a successful incremental replan from support ``k_s``: when the past makes up at least
        ``reanchor_fraction`` of the graph, queue a graph of the plan from the switch on (its first support state the
        switch state), built by :meth:`prepare` off the latency path.  The past is never replanned, so dropping it
        loses nothing; later updates then cost what the remaining horizon costs (iSAM2, the fixed cost's
        Jacobian, the separation hinges' loop) — the graph's past "marginalised" by starting anew."""
        N1 = self.layout.n_support
        if k_s < max(REANCHOR_MIN_SUPPORTS, self._reanchor_fraction * N1) or N1 - k_s < 3:
            return
        t_rel = self.times[k_s:] - self.times[k_s]
        tail = {ag.id: Trajectory(agent_id=ag.id, times=t_rel, states=self.states[i, k_s:])
                for i, ag in enumerate(self.problem.agents)}
        problem, params, xs = self.problem, self.params, self.states[:, k_s].copy()

        def anchored():  # the problem from the switch on, made by prepare() (validation costs ~1 ms: off the latency)
            dim = problem.dim
            agents = tuple(dataclasses.replace(ag, start=xs[i, :dim], start_velocity=xs[i, dim:])
                           for i, ag in enumerate(problem.agents))
            edges = []
            for e in problem.formation:  # per-support displacements and weights: from the switch on (not their mean)
                d, w = np.asarray(e.delta, dtype=float), e.weight
                if d.ndim == 2 and d.shape[0] == N1:
                    d = d[k_s:]
                if w is not None and np.asarray(w).shape[0] == N1:
                    w = np.asarray(w, dtype=float)[k_s:]
                edges.append(dataclasses.replace(e, delta=d, weight=w))
            return dataclasses.replace(problem, sdf=sdf, agents=agents, formation=tuple(edges), initial=None,
                                       params=self._switch_prior(params))

        self._pending = (anchored, SimpleNamespace(trajectories=tail), float(self.t_offset + self.times[k_s]))

    def _local_seed(self, sdf, X: np.ndarray, k_s: int) -> tuple:
        """``(X, agents re-seeded, evaluation)``: each agent whose remaining path (from ``k_s`` on) runs into an obstacle of
        ``sdf`` gets its colliding stretch (plus :data:`SEED_PAD_M` of path either side) re-seeded on a
        detour: a route search (:func:`planner.route.iter_routes`) in a window of ``sdf`` round the stretch
        (:data:`SEED_WINDOW_M` beyond it), the stretch's supports spread evenly along the route at their old times.

        The updates then start beside the obstacle instead of through it.  Started through it, the hinges of a
        path straddling a new obstacle push the states back along the path, not round it (the observed obstacle
        is often only the faces the LiDAR saw), and the solution stays in collision: the reroute with the global
        route search and a new graph took over, at several times the cost.  Only the initial values change; the
        graph, its factors and the switch state are untouched.  An agent whose window has no route keeps its
        path (the reroute decides).  ``evaluation``: the hinges at the returned ``X`` when nothing was re-seeded
        (the first update's own), else None."""
        from .route import NoRoute, RouteParams, iter_routes

        L = self.layout
        N1, dim = L.n_support, self.problem.dim
        if dim != 2 or N1 - k_s < 3:
            return X, 0, None
        ev = self.terms.evaluate(X, sdf, k_from=k_s)
        # the stretches in an obstacle of the map: a detour round a predicted mover is not on it (its hinges move
        # the path in space-time; the route search knows only the map)
        static = ev if not self.terms.movers else self.terms.evaluate(X, sdf, k_from=k_s, movers=False)
        seeded = 0
        X = X.copy()
        rp = RouteParams(n_routes=1, margin=self.params.route_margin, search_cell=REROUTE_SEARCH_CELL_M,
                         smooth_iterations=0)  # a seed: the updates smooth it
        for a, ag in enumerate(self.problem.agents):
            bad = np.flatnonzero(static.clear[a, k_s:] < 0.0) + k_s
            if bad.size == 0:
                continue
            # where the path is deepest in the obstacle, does the field push the states back along the path (a face
            # across it: seed) or sideways (round it: the updates manage by themselves, and a seed only costs)?
            Pb = X[a, int(bad[0]):int(bad[-1]) + 2, :2]
            d, g = sdf.distance_and_gradient(Pb)
            j = int(np.argmin(d))
            tng = X[a, int(bad[0]) + j, dim:dim + 2]
            gn, tn = float(np.linalg.norm(g[j])), float(np.linalg.norm(tng))
            if gn > 1e-9 and tn > 1e-9 and abs(float(g[j] @ tng)) / (gn * tn) < SEED_ALONG_COS:
                continue
            seg = float(np.mean(np.linalg.norm(np.diff(X[a, k_s:, :2], axis=0), axis=1)))
            pad = max(2, int(math.ceil(SEED_PAD_M / max(seg, 1e-9))))
            ka = max(k_s, int(bad[0]) - pad)
            kb = min(N1 - 1, int(bad[-1]) + 1 + pad)
            if kb - ka < 2:
                continue
            P = X[a, ka:kb + 1, :2]
            r = float(np.max(ag.sphere_radii))
            lo = P.min(axis=0) - SEED_WINDOW_M - r
            hi = P.max(axis=0) + SEED_WINDOW_M + r
            win = sdf.window(lo, hi)
            if win is None:
                continue
            try:
                route = next(iter_routes(win, P[0], P[-1], r, rp, agent=ag.id))
            except (NoRoute, StopIteration, PlannerError):
                continue
            n = kb - ka + 1
            pts = np.asarray(route.points, dtype=float)
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            s_k = np.linspace(0.0, arc[-1], n)
            Q = np.column_stack([np.interp(s_k, arc, pts[:, 0]), np.interp(s_k, arc, pts[:, 1])])
            t = self.times[ka:kb + 1]
            Vq = np.gradient(Q, t, axis=0)
            X[a, ka + 1:kb, :2] = Q[1:-1]
            X[a, ka + 1:kb, dim:dim + 2] = Vq[1:-1]
            seeded += 1
        return X, seeded, (None if seeded else ev)

    def _crosses_only_small(self, sdf, k_s: int) -> bool:
        """The current plan from the switch on crosses only obstacles of ``sdf`` up to the planner's
        ``local_obstacle_size`` (:func:`planner.planner.crosses_only_small`)."""
        from .planner import crosses_only_small

        step = 0.5 * float(sdf.resolution)
        X, dim = self.states[:, k_s:], self.problem.dim
        # the team sampled alike, as densely as its longest interval asks (one interpolation for all)
        seg = float(np.max(np.linalg.norm(np.diff(X[..., :dim], axis=1), axis=2), initial=0.0))
        per = int(min(max(math.ceil(1.5 * seg / step), 1), 200))
        P = team_dense_positions(self.times[k_s:], X, per)[1]
        paths = [(P[i], float(np.max(ag.sphere_radii))) for i, ag in enumerate(self.problem.agents)]
        return crosses_only_small(sdf, paths, self.params.local_obstacle_size)

    def _stitch(self, sdf, old: dict, X_old, X, xs, k_s: int, times):
        """(status, trajectories, clearance, separation, message): the old plan up to the switch, ``X`` after it,
        densely checked from the switch on."""
        Xs = np.concatenate([X_old[:, :k_s + 1], X[:, k_s + 1:]], axis=1)
        Xs[:, k_s] = xs  # the switch state itself: both trajectories share it
        trajs = {ag.id: Trajectory(agent_id=ag.id, times=times, states=Xs[i], role=old[ag.id].role)
                 for i, ag in enumerate(self.problem.agents)}
        status, clear, sep, msg = self._check(sdf, trajs, k_s)
        return status, trajs, clear, sep, msg

    def _iterate(self, X, sdf, k_s: int, new, tags, remove, forced, max_updates: int, tol: float, cancel, *,
                 ev0=None):
        """iSAM2 updates from ``X`` until settled (module docstring): ``(X, {"updates", "relin", "reelim",
        "replaced"})``.  ``new`` / ``tags`` / ``remove``: factor changes to apply with the first update; ``ev0``: the
        hinges' evaluation at ``X`` from ``k_s`` on on ``sdf``, if the caller has it."""
        p = self.params
        relin = reelim = updates = replaced = 0
        depth: list[float] = []
        f_cur = None
        moved = f_drop = math.inf
        while True:
            ev = ev0 if ev0 is not None else self.terms.evaluate(X, sdf, k_from=k_s)
            ev0 = None
            near = ev.clear <= self._near
            depth.append(float(ev.clear[:, k_s:].min()))  # < 0: some body sphere inside an obstacle
            # settled: no term newly active, and the last step moved nothing or lowered the cost by less than
            # SETTLE_RELATIVE of it (the batch planner's relative tolerance when larger); terms relinearised
            # because they moved a little do not keep it going
            settled = (updates and not self.terms.fresh_at(ev, near, k_from=k_s)
                       and (moved < tol or f_drop <= max(p.relative_tolerance, SETTLE_RELATIVE) * (f_cur - f_past)))
            stop = (settled or updates >= max_updates
                    # still inside and not getting out: this homotopy class is blocked
                    or (len(depth) > STUCK_UPDATES and depth[-1] < 0
                        and depth[-1] <= depth[-1 - STUCK_UPDATES] + STUCK_PROGRESS_M)
                    or (cancel is not None and (cancel() if callable(cancel) else cancel.is_set())))
            if stop:
                # the factors at the solution are for the next replan: prepare() makes them and hands them to iSAM2,
                # off the latency path (and not at all when the graph is started anew from the switch first)
                self._carry = (ev, near, k_s, forced)
                if new.size() or remove:  # the first update's own changes (none yet applied)
                    res = self.isam.update(new, gtsam.Values(), remove)
                    for tag, i in zip(tags, res.getNewFactorsIndices()):
                        self.index.setdefault(tag, []).append(int(i))
                break
            # the past's factors stay until prepare() (the carry's relinearisation drops them, off the latency path)
            hg, htags, hrem, made = self.terms.relinearise(ev, near, k_from=k_s, forced=forced, drop_past=False)
            sg, stags, srem = self._relinearise_separation(X)
            forced = None
            replaced += made
            new.push_back(hg)
            new.push_back(sg)
            res = self.isam.update(new, gtsam.Values(), remove + hrem + srem)
            idx = list(res.getNewFactorsIndices())
            for tag, i in zip(tags, idx[:len(tags)]):
                self.index.setdefault(tag, []).append(int(i))
            n = len(tags)
            self.terms.placed(htags, idx[n:n + len(htags)])
            self._placed_separation(stags, idx[n + len(htags):])
            new, tags, remove = gtsam.NonlinearFactorGraph(), [], []
            updates += 1
            relin += int(res.getVariablesRelinearized())
            reelim += int(res.getVariablesReeliminated())
            # Gauss–Newton step of the linearised problem, damped by a backtracking line search on the true cost
            # (a full step on a hinge overshoots: out beyond ε, where it has no gradient, and back in)
            d = self.estimate() - X
            d[:, :k_s + 1] = 0.0  # the past is not replanned; the switch state is fixed
            if f_cur is None:
                f_cur = self._fixed_cost(X) + ev.cost(k_s)
                # the factors on the past and the switch state alone: a constant of these updates, left out of the
                # relative settle test (a graph that keeps its past would settle sooner than one from the switch)
                f_past = self._past_cost(X, k_s)
            step = 1.0
            while True:
                Xt = X + step * d
                # every trial with Jacobians: the accepted one is the next update's evaluation (a halved step's
                # errors-only evaluation, evaluated again with them, cost more than a rejected trial's Jacobians)
                ev_t = self.terms.evaluate(Xt, sdf, k_from=k_s)
                f_t = self._fixed_cost(Xt) + ev_t.cost(k_s)
                if f_t <= f_cur or step <= LINE_SEARCH_MIN:
                    break
                step *= 0.5
            ev0 = ev_t
            moved = float(np.max(np.abs(Xt - X)))
            f_drop = f_cur - f_t
            X, f_cur = Xt, f_t
        return X, {"updates": updates, "relin": relin, "reelim": reelim, "replaced": replaced}

    def _reroute(self, sdf, old: dict, xs: np.ndarray, k_s: int, t0: float, why: str, max_updates: int, tol: float,
                 cancel):
        """The replan on a new route (``mode="rerouted"``), or None.  The batch planner's global route search
        (the formation centre's route with the leaders' offsets, :func:`planner.planner._formation_centre_init`;
        one agent: its own route) from the switch states, re-timed (:func:`_retimed_seed`) at the old plan's pace
        and support spacing, seeds Gauss–Newton on the plan from the switch in numpy
        (:class:`planner.reroute_solve.RerouteSolve`: every hinge linearised on ``sdf`` at every step, each step one
        banded solve — a new homotopy class reuses nothing of the old factorisation, and building iSAM2's graph is
        most of the cost); the new plan's graph is built by :meth:`prepare`, off the latency path, as after a batch
        fallback.  None when there is no route, the route is outside the graph's limits or the solution is still in
        collision (then the batch planner takes over)."""
        from .planner import _formation_centre_init
        from .route import NoRoute, RouteParams, iter_routes, time_route

        prob, p, dim = self.problem, self.params, self.problem.dim
        if dim != 2:
            return None
        times = self.times + self.t_offset
        ts = float(times[k_s])
        speed = max(p.nominal_speed, min(self._pace(old), 100.0))
        agents = self._switch_agents(xs)
        pr = dataclasses.replace(p, total_time=None, nominal_speed=speed)
        sub = dataclasses.replace(prob, sdf=sdf, agents=agents, initial=None, params=pr)
        rp = RouteParams(n_routes=1, margin=p.route_margin, search_cell=REROUTE_SEARCH_CELL_M)
        try:
            if len(agents) > 1:
                init = _formation_centre_init(sub, pr, rp)
                if init is None:
                    return None
                X0, Tk, _ = init
            else:
                a = agents[0]
                route = next(iter_routes(sdf, a.start, a.goal, float(np.max(a.sphere_radii)), rp, agent=a.id))
                Tk = max(route.length / speed, p.min_total_time)
                m = int(min(max(p.n_support, math.ceil(route.length / p.route_spacing) + 1),
                            max(p.max_support, p.n_support)))           # plan()'s own rule for a route's states
                X0 = time_route(route.points, max(m, 2), Tk, a.start_velocity, a.goal_velocity)[None]
        except (NoRoute, StopIteration, PlannerError):
            return None
        dt = float(self.layout.dt)
        vm = [float(ag.v_max) for ag in agents if p.velocity_limit and ag.v_max is not None]
        S = _retimed_seed(X0, Tk, float(np.linalg.norm(xs[:, dim:].mean(axis=0))),
                          SEED_SPEED_FRACTION * min(vm) if vm else math.inf, dt, max(p.max_support, p.n_support))
        if S is None or S.shape[1] < 3:
            return None
        n = S.shape[1]                                       # the old support spacing over the route's duration
        t_new = np.arange(n) * dt
        X0 = S
        X0[:, 0] = xs
        X0[:, -1, dim:] = 0.0
        # the plan from the switch, as the graph prepare() builds of it will hold it (the switch prior; the
        # formation's per-support displacements of another number of supports as their mean, _graph_edges)
        sub = dataclasses.replace(prob, sdf=sdf, agents=agents, initial=None, params=self._switch_prior(prob.params))
        ci = _adaptive_check_inter(SimpleNamespace(agents=prob.agents, sdf=sdf), X0, p.check_inter)
        try:
            rs = RerouteSolve(dataclasses.replace(sub, formation=_graph_edges(prob.formation, n)), X0, dt, sdf,
                              spheres=(self._offsets, self._radii, self._nsph), gp_blocks=self._gp_blocks,
                              pairs=self._pairs, radius_sum=self._rsum, cull_margin=self._cull_margin,
                              threshold=self._threshold, check_inter=ci, movers=self.movers, t0=ts)
            X, st = rs.solve(X0, max_updates=max_updates, tol=tol, settle=max(p.relative_tolerance, SETTLE_RELATIVE),
                             stuck_updates=STUCK_UPDATES, stuck_progress=STUCK_PROGRESS_M,
                             line_search_min=LINE_SEARCH_MIN, cancel=cancel)
        except np.linalg.LinAlgError:  # normal equations not positive definite: nothing fixes some state
            return None
        mine = {ag.id: Trajectory(agent_id=ag.id, times=t_new, states=X[i], role=old[ag.id].role)
                for i, ag in enumerate(agents)}
        trajs = self._splice(old, mine, xs, k_s, ts)
        status, clear, sep, _ = self._check(sdf, trajs, k_s)
        if status != PlanStatus.SUCCEEDED:
            return None
        # the new plan's graph, from the switch: built by prepare() off the latency path (as after a batch fallback)
        self._pending = (sub, SimpleNamespace(trajectories=mine), ts)
        self._carry = None
        # factors_replaced / terms_relinearized: the hinge terms given rows, summed over the steps
        out = ReplanResult(status=status, trajectories=trajs, mode="rerouted", t_switch=ts, k_switch=k_s,
                           updates=st["updates"], factors_replaced=st["terms"], variables=int(len(agents) * n),
                           terms_relinearized=st["terms"], time_s=time.perf_counter() - t0,
                           min_clearance_m=min(clear.values()), clearance_by_agent=clear, min_separation_m=sep,
                           message=f"{why}; rerouted: {st['updates']} Gauss–Newton steps on the global route ({n} "
                                   f"supports at the old pace; its graph built after)")
        return self._with_switch_error(out, old)

    def _check(self, sdf, trajs: dict, k_s: int):
        """The planner's dense check of the trajectories from the switch on, against ``sdf`` and the predicted
        :attr:`movers` (plan clock: the trajectories' own)."""
        from .planner import check_samples, dense_samples

        step = self.params.dense_check_step
        step = step if step is not None else 0.5 * sdf.resolution
        tail = {a: Trajectory(agent_id=a, times=tr.times[k_s:], states=tr.states[k_s:]) for a, tr in trajs.items()}
        # dense_check on sdf with this planner's movers (dense_samples samples a team on one clock in one pass)
        clear, sep, _ = check_samples(sdf, self.problem.agents, self.movers, self.params,
                                      dense_samples(self.problem, tail, step))
        margin = self.params.collision_margin + float(getattr(sdf, "optimism_m", 0.0))
        worst = min(clear, key=clear.get)
        if clear[worst] < margin:
            return PlanStatus.IN_COLLISION, clear, sep, (f"dense check: agent {worst!r} clearance {clear[worst]:.3f} m "
                                                         f"(needs ≥ {margin:.3f} m)")
        if sep < 0:
            return PlanStatus.IN_COLLISION, clear, sep, f"dense check: agents come {-sep:.3f} m too close"
        return PlanStatus.SUCCEEDED, clear, sep, "clear"

    def _batch(self, sdf, old: dict, xs: np.ndarray, k_s: int, t0: float, updates, relin, reelim, nrep, cancel,
               why: str, *, terms: int = 0) -> ReplanResult:
        """The fallback: :func:`planner.plan` from the switch states on ``sdf`` (route search), stitched on."""
        prob, times = self.problem, self.times + self.t_offset
        agents = self._switch_agents(xs)
        # the route's horizon at the old plan's pace (its fastest agent's mean speed), not slower: the team keeps
        # its schedule as well as the detour allows; no time scaling (it would change the switch velocity)
        pace = self._pace(old)
        # local_obstacle_size 0: straight to the global routes — the incremental solution, a local deformation of
        # the old plan, has just failed, so GPMP2 from the straight line (what plan() tries first when the
        # obstacles it crosses are small) would repeat it
        p = dataclasses.replace(prob.params, factor_mode="batched", time_scaling=False, total_time=None,
                                nominal_speed=max(prob.params.nominal_speed, min(pace, 100.0)),
                                local_obstacle_size=0.0)
        ts = float(times[k_s])
        try:
            sub = dataclasses.replace(prob, sdf=sdf, agents=agents, params=p, initial=None,
                                      movers=tuple(m.shifted(ts) for m in self.movers))
            r = plan(sub, cancel=cancel)
        except PlannerError as exc:  # e.g. the switch state or a goal inside what the live map now shows
            return ReplanResult(status=PlanStatus.IN_COLLISION, trajectories=old, mode="batch", t_switch=ts,
                                k_switch=k_s, updates=updates, relinearized=relin, reeliminated=reelim,
                                factors_replaced=nrep, variables=self.variables, time_s=time.perf_counter() - t0,
                                message=f"{why}; batch replan refused: {exc}")
        trajs = self._splice(old, r.trajectories, xs, k_s, ts)
        status = r.status
        clear, sep = r.clearance_by_agent, r.min_separation_m
        if status == PlanStatus.SUCCEEDED:
            status, clear, sep, _ = self._check(sdf, trajs, k_s)
        out = ReplanResult(status=status, trajectories=trajs, mode="batch", t_switch=ts, k_switch=k_s, updates=updates,
                           relinearized=relin, reeliminated=reelim, factors_replaced=nrep, variables=self.variables,
                           terms_relinearized=terms,
                           time_s=time.perf_counter() - t0, min_clearance_m=min(clear.values()) if clear else math.inf,
                           clearance_by_agent=clear, min_separation_m=sep,
                           message=f"{why}; batch replan: {r.message}")
        out = self._with_switch_error(out, old)
        if status == PlanStatus.SUCCEEDED:  # the new plan becomes the incremental graph's (new homotopy class)
            self._pending = (dataclasses.replace(prob, sdf=sdf), r, ts)
        return out

    def _splice(self, old: dict, new: dict, xs: np.ndarray, k_s: int, ts: float) -> dict:
        """{agent id: Trajectory}: the old plan up to the switch support ``k_s``, then ``new`` (a plan that starts
        at the switch states ``xs``, on any clock: moved to start at ``ts``); both share the switch state."""
        out = {}
        for i, ag in enumerate(self.problem.agents):
            o, n = old[ag.id], new[ag.id]
            st = np.concatenate([o.states[:k_s + 1], n.states[1:]])
            st[k_s] = xs[i]
            out[ag.id] = Trajectory(agent_id=ag.id, times=np.concatenate([o.times[:k_s + 1], ts + n.times[1:] - n.times[0]]),
                                    states=st, role=o.role)
        return out

    @staticmethod
    def _with_switch_error(out: ReplanResult, old: dict) -> ReplanResult:
        """``out`` with the position / velocity differences of the old and new trajectories at the switch
        (:func:`switch_error`)."""
        ep, ev = switch_error(old, out.trajectories, out.t_switch)
        return dataclasses.replace(out, switch_error_m=ep, switch_error_m_s=ev)


def switch_error(old: dict, new: dict, t_s: float) -> tuple[float, float]:
    """[m, m/s] the largest position and velocity differences of the agents' ``old`` and ``new`` trajectories at
    ``t_s`` (agents of ``new`` that ``old`` has): the support states there when both have one at ``t_s`` (the
    trajectories interpolate their support states exactly), else sampled."""
    ep = ev = 0.0
    for a, tr in new.items():
        o = old.get(a)
        if o is None:
            continue
        i0 = _switch_index(o.times, t_s)
        i1 = _switch_index(tr.times, t_s)
        if (i0 < len(o.times) and i1 < len(tr.times) and abs(o.times[i0] - t_s) <= 1e-9
                and abs(tr.times[i1] - t_s) <= 1e-9):
            dim = o.states.shape[1] // 2
            p0, v0 = o.states[i0, :dim], o.states[i0, dim:]
            p1, v1 = tr.states[i1, :dim], tr.states[i1, dim:]
        else:
            p0, v0, _ = o.sample(t_s)
            p1, v1, _ = tr.sample(t_s)
        ep = max(ep, float(np.linalg.norm(np.asarray(p1) - np.asarray(p0))))
        ev = max(ev, float(np.linalg.norm(np.asarray(v1) - np.asarray(v0))))
    return ep, ev
