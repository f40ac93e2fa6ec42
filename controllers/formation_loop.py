"""Time-varying formations in closed loop: formation hooks for :class:`controllers.simulate.Simulation`.

The pure formation logic (:mod:`controllers.formation`) says *what* the team
should look like; the hooks here connect it to the simulator's formation
protocol (see :mod:`controllers.simulate`): once per control step they get
the agents' positions and headings (and on every new LiDAR scan the merged
world-frame point cloud of the 2WMRs) and return a
:class:`~controllers.simulate.FormationUpdate` — offsets, topology,
reference, quadrotor heights, ``done`` / ``impassable``.

:class:`SupervisedFormation` (SPEC §5–§6: Chapter 5 and 6 scenarios)
    wraps :class:`~controllers.formation.FormationSupervisor` (leader
    selection at the start and at every reached goal, topology, shaping
    through gaps or the continuously variable formation), called on every
    new scan (5 Hz).  Between supervisor calls the offsets move linearly to
    the latest command over one scan period, and the rate is handed to the
    loop as the velocity feed-forward (``offset_rates``), so the followers
    are not jerked by 5 Hz steps.  The reference is either

    * the scenario's own reference (``reference`` mode: a line, a circle —
      the simulator's precomputed virtual leader; the supervisor heads along
      its velocity, its centre is the reference point), or
    * a **virtual leader** the hook drives itself (``vl`` mode, a scenario
      with goals and no reference): it starts at the team's centre and moves
      towards the current goal at ``LoopParams.speed`` with a bounded
      acceleration and turn rate; while the shaper passes a gap it heads
      along the line through the gap's centre (``ShapeCommand.gap_centre``
      and the travel heading frozen at detection), a ``gap_lookahead`` ahead
      of its own projection on that line (pure pursuit); it slows down
      linearly to a stop at the goal.  A **leash** keeps it with the team:
      its speed scales from full at a formation tracking error (largest
      ``|x_i - (p_VL + δ_i)|`` over the members) of ``leash_full`` down to
      zero at ``leash_stop``, so the VL waits while the team forms up at the
      start or squeezes through a gap.

    Leaders are pinned to the reference (SPEC §5.1); agents that are not
    formation members (the quadrotor of ``ch6_hetero``) track the members'
    centre: they receive from every member with a zero offset, so their
    target is ``mean_j(x_j - δ_j)``, and with a formation set they get the
    commanded height of ζ (SPEC §6).

    **Decentralised centre** (``decentralised=True``, SPEC §5.3): every
    member runs :class:`~controllers.formation.CentreEstimator` on a fixed
    ring (each receives from its two nearest slots, random bounded delays up
    to ``delay_max``), stepped every control step; at each goal the leaders
    come from :class:`~controllers.formation.LeaderConsensus` on the
    members' own choices (from their own estimates); the centre the
    supervisor uses for the goal test is the mean of the members' estimates
    and the VL starts at it.

:class:`PlannedLeadersFormation` (GP cases, Figs 5.12–5.19)
    Leaders are pinned to their *own* planned trajectories (one reference row
    per agent, no leader–leader edges); followers receive from the leaders
    and their nearest neighbours (:func:`~controllers.formation.build_topology`)
    and keep the formation with the TSMC.  The followers' offsets follow the
    planned leaders' spacing (:func:`leader_shaped_offsets`): where the
    planner squeezes the leaders through a gap or spreads them around a
    block, the followers do the same when they get there.

Metrics (:func:`formation_metrics`)
    ``formation_rms_m`` is the RMS over the formation members and the
    recorded samples after the **forming phase** of the *shape error*
    ``|x_i - x̄ - δ_i(t)|``, ``x̄ = mean_j(x_j - δ_j(t))`` (the team's own
    centre), i.e. how far the team is from the desired — possibly shaped —
    formation wherever it is, independently of how far it lags the
    reference.  The forming phase ends at the first sample at which every
    member's shape error is below ``form_tolerance`` (0.15 m; the teams
    start in a line or scattered).  ``min_agent_distance_m`` is the
    smallest centre-to-centre distance of two agents that can collide
    (2WMR–2WMR, quadrotor–quadrotor); a collision needs it below the sum of
    the body radii (``min_agent_gap_m`` = that margin, the simulator's
    minimum separation).
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace

import numpy as np

from maps.params import params_from_mapping
from maps.topology import topology_adjacency

from .errors import ControllerValueError
from .formation import (CentreEstimator, FormationParams, FormationSupervisor, GapShaper, LeaderConsensus,
                        build_topology, decentralised_choices)
from .formation.shapes import formation_from_scenario
from .graph import CommGraph
from .reference import sample_reference
from .simulate import FormationUpdate

__all__ = ["LoopParams", "SupervisedFormation", "PlannedLeadersFormation", "leader_shaped_offsets",
           "formation_hook_from_scenario", "formation_metrics", "shape_errors", "wants_formation_hook"]


@dataclass(frozen=True, kw_only=True)
class LoopParams:
    """How the closed loop drives the formation (virtual leader, leash, offset interpolation)."""

    speed: float | None = None
    """[m/s] cruise speed of the virtual leader; None = 0.7 × the slowest member's v_max (0.154 m/s for
    burgers at 0.22 m/s). Faster arrives sooner but leaves less speed for the followers to catch up."""
    accel: float = 0.1
    """[m/s²] largest change of the VL speed per second; 0.05–0.5. Smaller starts and stops more gently."""
    turn_rate: float = 0.5
    """[rad/s] largest turn rate of the VL heading; 0.2–2. Smaller rounds the corners at goals more widely."""
    leash_full: float = 0.2
    """[m] formation tracking error (worst member) up to which the VL moves at full speed; 0.05–0.5."""
    leash_stop: float = 0.6
    """[m] tracking error at which the VL stops and waits for the team; > leash_full."""
    gap_lookahead: float = 1.0
    """[m] pure-pursuit lookahead along the line through a gap's centre while the gap is passed; 0.3–2.
    Smaller joins the line more sharply."""
    arrive_radius: float = 0.5
    """[m] the VL slows down linearly within this distance of the goal and stops on it; 0.1–2."""
    update_period: float = 0.2
    """[s] supervisor period when no LiDAR cloud is needed (with scans: every new scan)."""
    form_tolerance: float = 0.15
    """[m] (metrics) shape error every member must be below for the forming phase to end."""
    width_tolerance: float = 0.01
    """[m] with a formation set, a measured passage up to this much narrower than the narrowest formation's
    M_n still counts as passable (it then takes F_n): a gap exactly M_n wide measures a fraction of a mm
    narrower from the LiDAR returns on its edges, which would otherwise report it impassable."""

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "speed" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)) or float(v) <= 0:
                raise ControllerValueError(f"LoopParams.{f.name} must be a positive finite number, got {v!r}")
            object.__setattr__(self, f.name, float(v))
        if self.leash_stop <= self.leash_full:
            raise ControllerValueError(f"LoopParams.leash_stop ({self.leash_stop} m) must exceed leash_full "
                                       f"({self.leash_full} m)")

    @classmethod
    def from_mapping(cls, values: Mapping | None, *, where: str = "") -> "LoopParams":
        """Build from a mapping; unknown names are an error (:func:`maps.params.params_from_mapping`)."""
        return params_from_mapping(cls, values, where=where, error=ControllerValueError, noun="loop parameter")


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _ring_adjacency(offsets: np.ndarray, k: int = 2) -> np.ndarray:
    """Each slot receives from its k nearest slots, made symmetric (strongly connected for polygons)."""
    n = len(offsets)
    D = np.hypot(*(offsets[:, None, :] - offsets[None, :, :]).transpose(2, 0, 1))
    D[np.diag_indices(n)] = np.inf
    A = np.zeros((n, n))
    near = np.argsort(D, axis=1, kind="stable")[:, :min(k, n - 1)]
    A[np.repeat(np.arange(n), near.shape[1]), near.ravel()] = 1.0
    A = np.maximum(A, A.T)
    np.fill_diagonal(A, 0.0)
    return A


class SupervisedFormation:
    """Formation hook around :class:`~controllers.formation.FormationSupervisor` (module docstring).

    Parameters
    ----------
    shape, formation_set : the members' formation (rows in ``members`` order); with a set, ``shape`` is its
        widest formation.
    members : team indices of the formation members (rows of the offsets); the other agents track the
        members' centre.
    params : :class:`~controllers.formation.FormationParams`.
    goals : goals of the formation centre (may be empty with ``mode="reference"``).
    mode : ``"vl"`` (the hook drives a virtual leader to the goals) or ``"reference"`` (the simulator's
        reference is the formation reference).
    loop : :class:`LoopParams`.
    adjacency, pinning : a fixed members' topology (e.g. the scenario's explicit one); None = leader
        selection.
    decentralised : estimate the centre decentrally and agree on leaders by consensus (SPEC §5.3).
    seed : seed of the estimator's random delays.
    """

    needs_points = True

    def __init__(self, shape, members, *, params: FormationParams = FormationParams(), goals=(),
                 formation_set=None, mode: str = "vl", loop: LoopParams = LoopParams(), adjacency=None,
                 pinning=None, decentralised: bool = False, seed: int = 0, scan_period: float = 0.2):
        if mode not in ("vl", "reference"):
            raise ControllerValueError(f"mode must be 'vl' or 'reference', got {mode!r}")
        if mode == "vl" and not len(goals):
            raise ControllerValueError("a virtual leader needs goals to drive to; give goals or use mode='reference'")
        self.shape = shape
        self.set = formation_set
        self.members = np.asarray(members, dtype=np.int64).reshape(-1)
        if len(self.members) != shape.n or len(np.unique(self.members)) != len(self.members):
            raise ControllerValueError(f"members must be {shape.n} distinct team indices (one per formation row)")
        self.params = params
        self.goals = tuple(np.asarray(g, dtype=float).reshape(2) for g in goals)
        self.mode = mode
        self.loop = loop
        self.adjacency_fixed = None if adjacency is None else np.asarray(adjacency, dtype=float)
        self.pinning_fixed = None if pinning is None else np.asarray(pinning, dtype=float)
        self.decentralised = bool(decentralised)
        self.seed = int(seed)
        self.scan_period = float(scan_period)

    # ------------------------------------------------------------------ setup
    def reset(self, sim) -> None:
        team = sim.team
        self.ids = team.ids
        self.n = team.n
        if self.members.max() >= self.n:
            raise ControllerValueError(f"member index {int(self.members.max())} outside the team of {self.n}")
        self.others = np.setdiff1d(np.arange(self.n), self.members)
        self.quad = np.array([not a.is_ground for a in team.agents])
        self.dt = sim.config.dt
        tol = max(float(sim.config.goal_tolerance), 0.05)  # the centre's goal test: the run's tolerance, >= 5 cm
        self.nominal = self.set.shapes[0].offsets if self.set is not None else self.shape.offsets
        X0 = np.array([a.start[:2] for a in team.agents], dtype=float)
        Xm = X0[self.members]
        leader_fn = None
        self.estimator = None
        if self.decentralised:
            A = _ring_adjacency(self.nominal)
            self.estimator = CentreEstimator(self.nominal, A, dt=self.dt, params=self.params, rng=self.seed,
                                             positions=Xm)
            self._consensus = LeaderConsensus(A, delay_steps=self.estimator.delay_steps, rng=self.seed + 1)

            def leader_fn(centre, goal):
                masks, C = decentralised_choices(self.nominal, self.estimator.estimates, goal)
                self._consensus.reset(masks, C)
                steps = self._consensus.run(2000)
                self._consensus_steps.append(steps)
                return np.flatnonzero(self._consensus.held_choices()[0])

        self._consensus_steps = []
        self.sup = FormationSupervisor(self.shape, self.params, goals=self.goals, formation_set=self.set,
                                       goal_tolerance=tol, adjacency=self.adjacency_fixed, pinning=self.pinning_fixed,
                                       leader_fn=leader_fn)
        # reference mode: the simulator's reference, sampled on its grid
        self._ref = None
        if self.mode == "reference":
            ts = np.arange(sim.n_steps + 1) * self.dt
            P, V, A, _ = sample_reference(sim.reference, ts)
            self._ref = (P, V)
        # virtual leader
        vmax = [team.agents[i].v_max for i in self.members if team.agents[i].is_ground] or \
            [team.agents[i].v_max for i in self.members]
        self.v_cruise = self.loop.speed if self.loop.speed is not None else 0.7 * min(vmax)
        c0 = (Xm - self.nominal).mean(axis=0)
        self.vl = c0.copy()
        self.vl_speed = 0.0
        g0 = self.goals[0] if self.goals else c0 + [1.0, 0.0]
        d = g0 - c0
        self.vl_heading = math.atan2(d[1], d[0]) if np.hypot(*d) > 1e-9 else 0.0
        self.vl_vel = np.zeros(2)
        self.vl_acc = np.zeros(2)
        # offsets interpolation
        self.off = np.zeros((self.n, 2))
        self.off[self.members] = self.nominal
        self._off_from = self.off.copy()
        self._off_to = self.off.copy()
        self._t_cmd = 0.0
        self._ramp = self.scan_period
        self.rate = np.zeros((self.n, 2))
        self._zero_rate = np.zeros((self.n, 2))
        self._ramping = False
        self._height_sent = None
        self.impassable = False
        self._t_sup = None
        self.st = None
        self.graph = None
        self.height = None
        self.leader_events: list = []
        self.trace = {k: [] for k in ("t", "W", "scale", "state", "zeta", "zeta_total", "height", "centre_error")}

    # ------------------------------------------------------------------ graph
    def _graph(self, st) -> CommGraph:
        n, mem = self.n, self.members
        A = np.zeros((n, n))
        b = np.zeros(n)
        A[np.ix_(mem, mem)] = st.adjacency
        b[mem] = st.pinning
        for i in self.others:  # non-members track the members' centre
            A[i, mem] = 1.0
        return CommGraph(ids=self.ids, adjacency=A, pinning=b)

    # ------------------------------------------------------------------ step
    def _centre(self, X, t):
        if self.mode == "reference":
            k = min(int(round(t / self.dt)), len(self._ref[0]) - 1)
            return self._ref[0][k]
        if self.estimator is not None:
            return self.estimator.estimates.mean(axis=0)
        return (X - self.off[self.members]).mean(axis=0)

    def _heading(self, t):
        if self.mode != "reference":
            return None
        k = min(int(round(t / self.dt)), len(self._ref[1]) - 1)
        v = self._ref[1][k]
        if np.hypot(*v) < 1e-9:
            return None if self.goals else (self.st.heading if self.st is not None else 0.0)
        return math.atan2(v[1], v[0])

    def _supervise(self, t, X, points):
        dt = self.scan_period if self._t_sup is None else max(t - self._t_sup, 0.0)
        self._t_sup = t
        pts = np.zeros((0, 2)) if points is None else points
        st = self.sup.step(X, pts, dt=dt, centre=self._centre(X, t), heading=self._heading(t))
        self.st = st
        if st.leaders_changed and self.set is not None:
            # the supervisor's new shaper, with the impassable limit relaxed by the width tolerance
            M = self.set.min_widths
            self.sup.shaper = GapShaper(self.set.shapes[0].offsets, st.leaders, replace(self.params, expand_after_all=True),
                                        required_width=float(M[0]),
                                        impassable_width=max(float(M[-1]) - self.loop.width_tolerance, 0.0))
        imp = bool(st.shape.impassable)
        if st.variable is not None and st.variable.impassable:
            imp = imp or st.variable.W < float(self.set.min_widths[-1]) - self.loop.width_tolerance
        self.impassable = imp
        graph = None
        if st.leaders_changed or self.graph is None:
            graph = self.graph = self._graph(st)
            self.leader_events.append({"t": round(float(t), 4), "goal_index": int(st.goal_index),
                                       "leaders": [self.ids[self.members[i]] for i in st.leaders]})
        target = self.off.copy()
        target[self.members] = st.offsets
        if len(self.trace["t"]) == 0:  # first command: no ramp
            self._off_from = target.copy()
        else:
            self._off_from = self.off.copy()
        self._off_to = target
        self._t_cmd = t
        self.rate = (self._off_to - self._off_from) / self._ramp
        vc = st.variable
        self.height = st.height if self.set is not None else None
        tr = self.trace
        tr["t"].append(round(float(t), 4))
        tr["W"].append(_finite_or_none(st.shape.W))
        tr["scale"].append(float(st.shape.scale_leader))
        tr["state"].append(st.shape.state)
        tr["zeta"].append(None if vc is None else float(vc.zeta))
        tr["zeta_total"].append(None if vc is None else float(vc.zeta_total))
        tr["height"].append(float(st.height))
        return graph

    def _drive_vl(self, X, t):
        """Advance the virtual leader by one control step (module docstring); scalar maths, it runs every step."""
        st, lp, dt = self.st, self.loop, self.dt
        g = st.goal if st.goal is not None else self.goals[-1]
        vx, vy = float(self.vl[0]), float(self.vl[1])
        gx, gy = float(g[0]), float(g[1])
        ax, ay = gx, gy
        on_goal = True
        sh = st.shape
        if sh.state == "shaping" and sh.gap_centre is not None:
            ux, uy = math.cos(sh.heading), math.sin(sh.heading)
            cx, cy = float(sh.gap_centre[0]), float(sh.gap_centre[1])
            a_goal = (gx - cx) * ux + (gy - cy) * uy
            if a_goal > 0.0:  # the goal lies beyond the gap: pass it along its line ...
                scan = getattr(self.sup.shaper, "last_scan", None)
                depth = max(float(getattr(scan, "depth", 0.0) or 0.0), 0.0) if scan is not None else 0.0
                om = self.off[self.members]
                rear = float(np.max(-(om[:, 0] * ux + om[:, 1] * uy)))
                # ... until the whole formation is past the obstruction's back (or level with the goal)
                a_pass = min(depth + rear + self.params.body_radius + self.params.pass_margin, a_goal)
                a = (vx - cx) * ux + (vy - cy) * uy
                if a < a_pass - 0.05:
                    s_ = min(max(a, 0.0) + lp.gap_lookahead, a_pass)
                    ax, ay, on_goal = cx + s_ * ux, cy + s_ * uy, False
        dx, dy = ax - vx, ay - vy
        dist_goal = math.hypot(gx - vx, gy - vy)
        err = 0.0
        if math.hypot(dx, dy) > 1e-9:
            want = math.atan2(dy, dx)
            err = math.remainder(want - self.vl_heading, 2 * math.pi)
            if self.vl_speed < 1e-3:  # at rest the VL turns on the spot
                self.vl_heading, err = want, 0.0
            else:
                self.vl_heading += max(-lp.turn_rate * dt, min(lp.turn_rate * dt, err))
        # leash: the worst member's tracking error
        E = X - self.off[self.members]
        E -= self.vl
        e = math.sqrt(float((E * E).sum(axis=1).max()))
        k_leash = min(1.0, max(0.0, (lp.leash_stop - e) / (lp.leash_stop - lp.leash_full)))
        v_goal = self.v_cruise * min(1.0, dist_goal / lp.arrive_radius)
        v_want = min(self.v_cruise * k_leash, v_goal, math.sqrt(2.0 * lp.accel * dist_goal)) * max(0.0, math.cos(err))
        v_new = self.vl_speed + max(-lp.accel * dt, min(lp.accel * dt, v_want - self.vl_speed))
        hx, hy = math.cos(self.vl_heading), math.sin(self.vl_heading)
        step = v_new * dt
        if st.done or dist_goal <= 1e-9:
            step, v_new = 0.0, 0.0
        elif step >= dist_goal and on_goal:
            step, v_new = dist_goal, 0.0
            hx, hy = (gx - vx) / dist_goal, (gy - vy) / dist_goal
        wx, wy = v_new * hx, v_new * hy
        self.vl_acc = np.array([(wx - self.vl_vel[0]) / dt, (wy - self.vl_vel[1]) / dt])
        self.vl_vel = np.array([wx, wy])
        self.vl_speed = v_new
        self.vl = np.array([vx + step * hx, vy + step * hy])

    def __call__(self, t, positions, headings, points):
        X = np.asarray(positions, dtype=float)[self.members]
        if self.estimator is not None:
            self.estimator.step(X)
        graph = None
        if self.st is None or points is not None or (t - self._t_sup) >= self.loop.update_period - 1e-9:
            graph = self._supervise(t, X, points)
            if self.estimator is not None:
                true = (X - self.off[self.members]).mean(axis=0)
                self.trace["centre_error"].append(float(np.hypot(*(self.estimator.estimates.mean(axis=0) - true))))
        # offsets: linear ramp towards the last command over one scan period (sent only while they change)
        off = rate = None
        if graph is not None or self._ramping or not np.array_equal(self._off_to, self.off):
            a = min(1.0, (t - self._t_cmd) / self._ramp) if self._ramp > 0 else 1.0
            if a >= 1.0:
                self.off = self._off_to.copy()
                rate = self._zero_rate
                self._ramping = False
            else:
                self.off = self._off_from + a * (self._off_to - self._off_from)
                rate = self.rate
                self._ramping = True
            off = self.off
        ref = None
        if self.mode == "vl":
            self._drive_vl(X, t)
            ref = (self.vl, self.vl_vel, self.vl_acc)  # fresh arrays every step
        heights = None
        if self.height is not None and self.quad.any() and self.height != self._height_sent:
            heights = np.where(self.quad, self.height, 0.0)
            self._height_sent = self.height
        return FormationUpdate(offsets=off, offset_rates=rate, graph=graph, reference=ref, heights=heights,
                               done=self.st.done, impassable=self.impassable)

    # ------------------------------------------------------------------ report
    def leader_changes(self) -> int:
        """Number of leader re-selections after the start at which the leader set changed."""
        sets = [tuple(e["leaders"]) for e in self.leader_events]
        return sum(1 for a, b in zip(sets, sets[1:]) if a != b)

    def report(self) -> dict:
        out = {"kind": "supervised", "mode": self.mode, "decentralised": self.decentralised,
               "members": [self.ids[i] for i in self.members], "leader_events": list(self.leader_events),
               "leader_selections": len(self.leader_events), "leader_changes": self.leader_changes(),
               "goals_reached": int(self.sup.goal_index), "n_goals": len(self.goals),
               "trace": {k: list(v) for k, v in self.trace.items() if v}}
        if self.estimator is not None:
            ce = np.array(self.trace["centre_error"])
            out["centre_error_final_m"] = float(ce[-1]) if len(ce) else None
            out["centre_error_max_after_10s_m"] = float(ce[np.array(self.trace["t"]) >= 10.0].max()) \
                if len(ce) and np.any(np.array(self.trace["t"]) >= 10.0) else None
            out["consensus_steps"] = list(self._consensus_steps)
        return out


# ---------------------------------------------------------------------- planned leaders
def leader_shaped_offsets(offsets, a: int, b: int, PA, PB, VA, VB, dt: float, *, forward=None, delay: bool = True,
                          s_min: float = 0.1, s_max: float = 3.0, max_delay: float = 20.0) -> np.ndarray:
    """(T, n, 2) offsets that follow two planned leaders' spacing, on a time grid of step ``dt``.

    With the leaders' static offsets δ_a, δ_b: ``u0 = (δ_a - δ_b)/|δ_a - δ_b|``, ``c0`` their mean, and for
    each slot ``lat = (δ - c0)·u0`` and ``lon`` its signed distance along ``n0`` (u0 turned by -90°, flipped
    so that it points along ``forward`` when given).  At time t, with ``u(t)`` the direction and
    ``s(t) = |p_a - p_b| / |δ_a - δ_b|`` (clamped to [s_min, s_max]) the relative size of the planned
    leader pair, ``δ(t) = c0 + s·lat·u + lon·n(t)``: the lateral spacing scales and the shape turns with the
    leader line, the longitudinal spacing is kept.  With ``delay`` a slot ``lon`` metres ahead (negative:
    behind) takes the frame of time ``t + lon / v_c(t)`` (``v_c`` the planned speed of the leaders'
    midpoint, ``|lon / v_c| <= max_delay``), i.e. it reshapes where the leaders reshaped.  The leaders'
    own rows are exactly ``c0 ± (p_a - p_b)/2``, so ``δ_a - δ_b = p_a - p_b`` at every time.
    """
    off = np.asarray(offsets, dtype=float)
    PA, PB, VA, VB = (np.asarray(x, dtype=float).reshape(-1, 2) for x in (PA, PB, VA, VB))
    T = len(PA)
    dab = off[a] - off[b]
    n0norm = float(np.hypot(*dab))
    if n0norm < 1e-9:
        raise ControllerValueError("the two leader offsets coincide; no shape can be derived from them")
    u0 = dab / n0norm
    hand = 1.0
    if forward is not None and (u0[1] * forward[0] - u0[0] * forward[1]) < 0:
        hand = -1.0
    c0 = 0.5 * (off[a] + off[b])
    rel = off - c0
    lat = rel @ u0
    lon = hand * (rel[:, 0] * u0[1] - rel[:, 1] * u0[0])
    d = PA - PB
    dn = np.hypot(d[:, 0], d[:, 1])
    ok = dn > 1e-9
    ux = np.where(ok, d[:, 0] / np.where(ok, dn, 1.0), u0[0])
    uy = np.where(ok, d[:, 1] / np.where(ok, dn, 1.0), u0[1])
    s = np.where(ok, np.clip(dn / n0norm, s_min, s_max), 1.0)
    vc = 0.5 * np.hypot(*(VA + VB).T)
    ts = np.arange(T) * dt
    out = np.empty((T, len(off), 2))
    for i in range(len(off)):  # per slot (a handful), vectorised over time
        if delay and lon[i] != 0.0:
            lag = np.where(vc > 1e-3, np.clip(lon[i] / np.maximum(vc, 1e-3), -max_delay, max_delay), 0.0)
            te = np.clip(ts + lag, 0.0, ts[-1])
            si, uxi, uyi = np.interp(te, ts, s), np.interp(te, ts, ux), np.interp(te, ts, uy)
            nrm = np.hypot(uxi, uyi)
            uxi, uyi = uxi / nrm, uyi / nrm
        else:
            si, uxi, uyi = s, ux, uy
        out[:, i, 0] = c0[0] + si * lat[i] * uxi + hand * lon[i] * uyi
        out[:, i, 1] = c0[1] + si * lat[i] * uyi - hand * lon[i] * uxi
    return out


class PlannedLeadersFormation:
    """Formation hook for leaders that track planned trajectories (module docstring, GP cases).

    Parameters
    ----------
    offsets : (n, 2) static desired offsets of the whole team (team order).
    trajectories : ``{team index: reference}`` for the leaders (anything ``sample_reference`` accepts:
        ``sample(t) -> (p, v, a)``, also vectorised, e.g. ``planner.Trajectory``).
    shape_leaders : ``(a, b)`` team indices of the two leaders whose planned spacing shapes the
        followers' offsets (None: static offsets).
    forward : travel direction in the offsets' frame (orients "ahead" for the delay).
    n_neighbours : neighbours of each follower in the topology.
    """

    needs_points = False
    scan_period = 0.0

    def __init__(self, offsets, trajectories: Mapping, *, shape_leaders=None, forward=None, n_neighbours: int = 2,
                 delay: bool = True):
        self.offsets = np.asarray(offsets, dtype=float)
        if self.offsets.ndim != 2 or self.offsets.shape[1] != 2 or not np.all(np.isfinite(self.offsets)):
            raise ControllerValueError("offsets must be a finite (n, 2) array")
        if not trajectories:
            raise ControllerValueError("PlannedLeadersFormation needs at least one leader trajectory")
        self.trajectories = dict(trajectories)
        self.leaders = np.array(sorted(self.trajectories), dtype=np.int64)
        self.shape_leaders = shape_leaders
        self.forward = forward
        self.n_neighbours = int(n_neighbours)
        self.delay = bool(delay)

    def reset(self, sim) -> None:
        n = sim.team.n
        if len(self.offsets) != n or self.leaders.max() >= n:
            raise ControllerValueError(f"offsets and leader indices must match the team of {n}")
        self.ids = sim.team.ids
        self.dt = sim.config.dt
        self._n_steps = sim.n_steps
        self._arrays()
        A, b = build_topology(self.offsets, self.leaders, n_neighbours=self.n_neighbours, leader_links=False)
        self.graph = CommGraph(ids=self.ids, adjacency=A, pinning=b)
        self._first = True

    def set_trajectories(self, trajectories: Mapping) -> None:
        """Replace the leaders' trajectories (same leaders) from now on: a replanned leg.  The references are
        recomputed over the whole horizon; rows before a switch do not change when the new trajectories equal
        the old ones up to it (planner.replan's are)."""
        tr = dict(trajectories)
        if sorted(tr) != self.leaders.tolist():
            raise ControllerValueError(f"set_trajectories needs the same leaders {self.leaders.tolist()}, got {sorted(tr)}")
        self.trajectories = tr
        self._arrays()

    def _arrays(self) -> None:
        n = len(self.offsets)
        dt = self.dt
        T = self._n_steps + 1
        ts = np.arange(T) * dt
        P = np.zeros((T, n, 2))
        V = np.zeros((T, n, 2))
        Acc = np.zeros((T, n, 2))
        end = 0.0
        for i, ref in self.trajectories.items():
            Pi, Vi, Ai, _ = sample_reference(ref, ts)
            P[:, i], V[:, i], Acc[:, i] = Pi, Vi, Ai
            e = getattr(ref, "end_time", getattr(ref, "duration", None))
            end = max(end, float(e) if e is not None else ts[-1])
        self.end_time = end
        if self.shape_leaders is not None:
            a, b = self.shape_leaders
            D = leader_shaped_offsets(self.offsets, a, b, P[:, a], P[:, b], V[:, a], V[:, b], dt,
                                      forward=self.forward, delay=self.delay)
        else:
            D = np.broadcast_to(self.offsets, (T, n, 2)).copy()
        Dr = np.gradient(D, dt, axis=0) if T > 1 else np.zeros_like(D)
        self.D, self.Dr = D, Dr
        # reference rows: a leader tracks its own trajectory minus its offset; the others get the leaders' mean
        L = self.leaders
        R = np.zeros((T, n, 2))
        Rv = np.zeros((T, n, 2))
        Ra = np.zeros((T, n, 2))
        common = (P[:, L] - D[:, L]).mean(axis=1)
        common_v = (V[:, L] - Dr[:, L]).mean(axis=1)
        common_a = Acc[:, L].mean(axis=1)
        R[:], Rv[:], Ra[:] = common[:, None], common_v[:, None], common_a[:, None]
        R[:, L], Rv[:, L], Ra[:, L] = P[:, L] - D[:, L], V[:, L] - Dr[:, L], Acc[:, L]
        self.R, self.Rv, self.Ra = R, Rv, Ra

    def __call__(self, t, positions, headings, points):
        k = min(int(round(t / self.dt)), len(self.D) - 1)
        graph = None
        if self._first:
            graph, self._first = self.graph, False
        return FormationUpdate(offsets=self.D[k], offset_rates=self.Dr[k], graph=graph,
                               reference=(self.R[k], self.Rv[k], self.Ra[k]), done=t >= self.end_time - 1e-9)

    def report(self) -> dict:
        return {"kind": "planned_leaders", "leaders": [self.ids[i] for i in self.leaders],
                "leader_events": [{"t": 0.0, "goal_index": 0, "leaders": [self.ids[i] for i in self.leaders]}],
                "leader_selections": 1, "leader_changes": 0, "end_time_s": float(self.end_time),
                "min_lateral_scale": float(self._min_scale()) if self.shape_leaders is not None else 1.0}

    def _min_scale(self) -> float:
        a, b = self.shape_leaders
        d = self.D[:, a] - self.D[:, b]
        return float(np.hypot(d[:, 0], d[:, 1]).min() / np.hypot(*(self.offsets[a] - self.offsets[b])))


# ---------------------------------------------------------------------- scenarios
def wants_formation_hook(scenario) -> bool:
    """True when a scenario asks for the time-varying formation logic: a formation set, or a formation
    with team goals and the automatic topology (leader selection)."""
    if scenario.formation is None:
        return False
    if scenario.formation_set:
        return True
    return bool(scenario.goals) and not isinstance(scenario.topology, Mapping)


def formation_hook_from_scenario(scenario, *, loop: LoopParams | Mapping | None = None, decentralised: bool | None = None,
                                 params_overrides: Mapping | None = None, seed: int = 0) -> SupervisedFormation:
    """A :class:`SupervisedFormation` for a :class:`maps.scenario.Scenario`.

    * members, shape and formation set from the scenario's formation entries (members in team order);
    * ``FormationParams`` from its ``formation`` section (then ``params_overrides``);
    * ``mode="reference"`` when the scenario has a ``reference``, else a virtual leader to its ``goals``;
    * an explicit ``topology`` mapping (with ``pinned``) fixes the members' graph, ``auto`` selects leaders;
    * ``decentralised`` None = True when the formation section sets ``delay_max`` (the scenario asks for
      the centre to be estimated under communication delays, ``ch5_decentralised``).
    """
    ids = scenario.ids
    mids, shape, fset = formation_from_scenario(scenario)
    if shape is None:
        raise ControllerValueError(f"scenario {scenario.name!r} has no formation: nothing for a formation hook to do")
    members = [ids.index(i) for i in mids]
    section = dict(scenario.section("formation"))
    prm = FormationParams.from_section(section, **dict(params_overrides or {}))
    lp = loop if isinstance(loop, LoopParams) else LoopParams.from_mapping(loop)
    if decentralised is None:
        decentralised = "delay_max" in section
    adjacency = pinning = None
    if isinstance(scenario.topology, Mapping):
        A, pinning = topology_adjacency(mids, scenario.topology, scenario.pinned)
        if not pinning.any():
            raise ControllerValueError(f"scenario {scenario.name!r}: an explicit topology needs pinned members")
        adjacency = A
    mode = "reference" if scenario.reference is not None else "vl"
    return SupervisedFormation(shape, members, params=prm, goals=scenario.goals, formation_set=fset, mode=mode,
                               loop=lp, adjacency=adjacency, pinning=pinning, decentralised=bool(decentralised),
                               seed=seed)


# ---------------------------------------------------------------------- metrics
def shape_errors(positions, offsets, members) -> np.ndarray:
    """[m] (T, m) shape error ``|x_i - x̄ - δ_i|`` of the members, ``x̄ = mean_j(x_j - δ_j)`` (module docstring)."""
    X = np.asarray(positions, dtype=float)[:, members]
    D = np.asarray(offsets, dtype=float)[:, members]
    Xt = X - D
    c = Xt.mean(axis=1, keepdims=True)
    e = Xt - c
    return np.hypot(e[..., 0], e[..., 1])


def formation_metrics(result, members=None, *, form_tolerance: float = 0.15, radii=None) -> dict:
    """The formation run's row values (module docstring): reached, collisions, time_s, formation_rms_m,
    min_agent_distance_m, min_agent_gap_m, min_clearance_m, leader_changes, formed_at_s."""
    n = len(result.ids)
    mem = np.arange(n) if members is None else np.asarray(members, dtype=np.int64)
    offsets = result.offsets if result.offsets is not None else np.zeros_like(result.positions)
    E = shape_errors(result.positions, offsets, mem)
    worst = E.max(axis=1)
    below = np.flatnonzero(worst < form_tolerance)
    t_form = float(result.times[below[0]]) if len(below) else None
    sel = slice(below[0], None) if len(below) else slice(None)
    rms = float(np.sqrt(np.mean(E[sel] ** 2))) if E.size else None
    quad = np.array([t == "crazyflie" for t in result.types])
    P = result.positions
    dmin = math.inf
    for group in (np.flatnonzero(~quad), np.flatnonzero(quad)):
        if len(group) > 1:
            i, j = np.triu_indices(len(group), 1)
            d = np.hypot(*(P[:, group[i]] - P[:, group[j]]).transpose(2, 0, 1))
            dmin = min(dmin, float(d.min()))
    rep = result.formation or {}
    m = result.metrics
    return {
        "reached": bool(result.ok),
        "status": result.status,
        "collisions": int(m.collisions),
        "time_s": round(float(result.t_end), 2),
        "formation_rms_m": None if rms is None else round(rms, 4),
        "formed_at_s": None if t_form is None else round(t_form, 2),
        "min_agent_distance_m": None if not math.isfinite(dmin) else round(dmin, 4),
        "min_agent_gap_m": None if m.min_separation_m is None else round(float(m.min_separation_m), 4),
        "min_clearance_m": None if m.min_clearance_m is None else round(float(m.min_clearance_m), 4),
        "leader_changes": int(rep.get("leader_changes", 0)),
        "leader_selections": int(rep.get("leader_selections", 0)),
    }
