"""Chapters 5–6 in the tracker processes: a replica of the formation supervisor in every tracker.

What ``tvf sim`` does in one process for a scenario (:class:`controllers.formation_loop.SupervisedFormation`
around :class:`controllers.formation.FormationSupervisor`), the trackers do over Zenoh.  Every tracker of a
*supervised* scenario (``controllers.formation_loop.wants_formation_hook``: a formation set, or a formation with
team goals and the automatic topology, and no ``planner`` section — the GP cases keep the planned-leader
shaping of :mod:`server.tracker.formation`) holds a :class:`TeamFormation`:

Inputs — only what it receives
    * the robots' states ``<p>/robots/<j>/state`` (``tvf.robot_state/1``) for the team positions;
    * the ground robots' LiDAR scans ``<p>/robots/<j>/scan`` (``tvf.scan/1``: ranges with the pose they were
      taken at), merged into one world-frame cloud as the simulator merges the 2WMRs' scans — every fresh
      scan (team-clock age at most ``stale_s``) of every ground member, its own included;
    * the plan: the trajectories and roles as before, and the leg schedule ``<p>/teams/<team>/legs``
      (``tvf.legs/1``, built from the trajectory document's ``legs`` by :meth:`server.schema.TeamLegs.from_document`);
    * the decentralised centre estimates ``<p>/robots/<j>/centre`` (``tvf.centre_estimate/1``) when the
      scenario asks for them (its formation section sets ``delay_max``, ``ch5_decentralised``).

The replica (:class:`FormationReplica`, pure, no Zenoh)
    The scenario is parsed by :func:`controllers.formation_loop.formation_hook_from_scenario` (members, shape,
    formation set, :class:`~controllers.formation.FormationParams`, loop parameters, explicit topology, reference
    or goals — the same parameters ``tvf sim`` uses), and a :class:`~controllers.formation.FormationSupervisor`
    is stepped at the LiDAR period (5 Hz team time; ``LoopParams.update_period`` without obstacles) with the
    members' positions (slot order) and the merged cloud.  Like ``SupervisedFormation`` it uses the centre
    ``mean(x_i - δ_i(t))`` with the current offsets (or the reference point at the plan's clock in reference
    mode, or the mean of the agents' decentralised estimates), heads towards the goal (or along the
    reference), replaces the shaper of a formation set by one with the width tolerance, and reports
    impassable passages the same way.

Leaders and legs
    With a leg schedule, the leaders of the active leg lead: the replica's supervisor gets them as a fixed leader
    set (its goals: the remaining legs' goals), rebuilt only when the set or the goals change (the variable
    formation's ζ and the reference rotation carry over).  Leg leaders are the plan's agent ids; they are mapped
    to formation slots through ``legs[0].roles`` and :func:`server.tracker.formation.role_slots`, and back to the
    agents now holding those slots through the current roles message (so an E-CARGO reassignment moves the lead
    with the slot).  A leader tracks the planned trajectory of its slot (the trajectory whose ``role`` is the
    slot's leg-0 role): its planned piece in this leg.  Without a schedule the supervisor selects leaders itself
    at the start and at every reached goal (SPEC §5.1).

    *The leg clock.*  Leg k+1 begins at ``t0 + t_start(k+1)`` — but, for goal legs, not before the supervisor
    saw the team's centre reach leg k's goal (the thesis re-selects leaders "when a goal is reached"), and at
    most ``LEG_WAIT_S`` later.  The wait shifts the clock of the legs after it: leg k's pieces are sampled at
    ``t - Δ_k`` (Δ_k = how late leg k began), and past the leg's end, while the next leg waits, leaders hold
    the end at rest.  So a follower that lags behind through a gap is not made to lead a piece it cannot reach.
    The coordinator's ``leg`` and ``leg_start`` are the ones every tracker uses.  Reference legs run on the
    plan's clock (the reference's), and so does every leg of a *planned* formation.

Followers
    Followers keep their slot: their target is ``δ_i(t) + mean_j (p_j(t) - δ_j(t))`` over the agents they receive
    from (the supervisor's topology), with the supervisor's offsets ramped linearly over one supervisor period
    towards each new command (their rate is the velocity feed-forward).  While the team shapes through a gap
    (state ``shaping`` / ``expanding``) a follower behind a leader instead keeps its along-track distance along
    *that leader's planned path* (:class:`LeaderPath`; the leader laterally nearest in the heading frame), with its
    lateral offset along the path's normal: it passes the gap where the leader passed it rather than cutting the
    corner through the wall when the leaders turn behind the gap (``tvf sim`` gets this from its virtual leader,
    which runs along the gap's axis until the whole formation is through).  Agents that are not formation members
    (the quadrotor of ``ch6_hetero``) receive from every member with a zero offset: they track the members'
    centre, at the commanded height of ζ (SPEC §6), rate-limited to ``HEIGHT_RATE``.

Agreement: the coordinator
    Every replica runs on (nearly) the same inputs, so they agree closely; to agree *exactly* on the discrete
    decisions (leaders, gap detected / passed, blend segment, ζ) one tracker coordinates: the formation member
    with the lowest agent id (then the non-members, by id) among those publishing ``tvf.formation_state/1`` on
    ``<p>/teams/<team>/formation``.  The others use its decision (leaders, offsets per agent, topology, ζ, height)
    instead of their own.  A tracker publishes its own decision at every supervisor step while it has received no
    formation state of the same plan from a better-ranked tracker within ``max(stale_s / time_scale, 1 s)`` wall
    seconds (receipt time, so a coordinator whose loop runs late keeps coordinating).  All replicas keep running,
    so when the coordinator goes silent the next one takes over with a warm state.

Decentralised centre (SPEC §5.3) — :class:`DecentralisedCentre`
    Each member tracker runs (5.6) for itself on the ring of ``tvf sim`` (each slot receives from its two nearest
    slots, symmetric): ``x̃_i = (Σ_j x̃_j + ν_i) / (d_i + 1)`` over the neighbours whose estimate is fresh, with
    ``ν_i`` the (5.8)–(5.9)-weighted mean of ``x_j - δ_j`` (own position, neighbours' received positions), stepped
    every control step on the estimates the neighbours last published (the network's delays are the T_ij).  At
    each leg / goal a consensus round starts: every agent rates its own leader choice from its own estimate
    (``C = exp(-D)``) and adopts a neighbour's held choice of greater confidence (never its own echo).  The
    estimates' mean is the centre the replica uses; the agreed choice is reported (events ``consensus``) and,
    without a leg schedule, is the leader set at each goal.

Rates
    Scans are published when taken (5 Hz team time) but at most ``scan_max_hz`` per wall second; the replica
    steps at 5 Hz team time; the per-control-step work is the offset ramp, the follower target and (decentralised)
    one estimator update — scalar work on a handful of neighbours.
"""
from __future__ import annotations

import logging
import math
import time
from bisect import bisect_right
from dataclasses import dataclass, field, replace

import numpy as np

from ..compose import compose, plans_leaders
from ..schema import CentreEstimate, FormationState, LidarScan, TeamLegs
from .formation import role_number, role_slots

__all__ = ["Decision", "FormationReplica", "DecentralisedCentre", "TeamFormation", "formation_kind"]

log = logging.getLogger("tvf.track.team")
HEADING_HOLD_M = 0.5
"""[m] within this distance of its goal the centre keeps the travel heading it arrived with (the bearing to the
goal is ill-defined there)."""
LEG_WAIT_S = 30.0
"""[s, team time] a goal leg waits at most this long past its due time for the team to reach its goal."""
COORDINATOR_HOLD_S = 1.0
"""[s, wall] a coordinator's formation state counts as fresh at least this long after it was received."""
TRACE_MAX = 20000
"""[steps] bound on the own-decision trace kept for the run log."""
HEIGHT_RATE = 0.5
"""[m/s] largest change of a quadrotor's commanded height per second (the altitude PID's reference is rate-limited)."""


def _legs_rank(m: TeamLegs) -> tuple:
    """Order of leg schedules: the newer plan (stamp), then the higher replan generation of that plan (a replan that
    moved later legs; it keeps the plan's stamp), then the planner id — the trajectories' order
    (:func:`server.tracker.view._traj_rank`)."""
    return (m.stamp, m.plan_id, m.generation, m.planner_id)


def formation_kind(scenario, requested: str = "auto") -> str:
    """``supervised`` | ``planned`` | ``off`` for a scenario, as ``tvf sim --formation auto`` decides:
    supervised for a formation set or a formation with goals and ``topology: auto`` (no planner section and no
    obstacles the map lacks), planned for a scenario with a planner section or obstacles the map lacks
    (:func:`server.compose.plans_leaders`), goals and no set (and for everything else with a formation)."""
    if requested not in ("auto", "supervised", "planned", "off"):
        raise ValueError(f"formation must be auto, supervised, planned or off, got {requested!r}")
    if requested != "auto":
        if requested == "supervised":
            from controllers.formation_loop import wants_formation_hook

            if scenario.formation is None or not (wants_formation_hook(scenario) or scenario.reference is not None):
                raise ValueError(f"scenario {scenario.name!r} has no time-varying formation to supervise "
                                 f"(needs a formation set, or a formation with goals and topology auto)")
        return requested
    from controllers.formation_loop import wants_formation_hook

    if scenario.formation is None:
        return "off"
    if not wants_formation_hook(scenario):
        return "planned"
    if plans_leaders(scenario):
        return "planned"
    return "supervised"


# --------------------------------------------------------------------------- decision
@dataclass(frozen=True)
class Decision:
    """One supervisor step's outcome in agent terms (what followers need), own or received."""

    t: float
    seq: int
    source: str
    """Agent whose replica made it."""
    leg: int | None
    goal_index: int
    goal: tuple | None
    leaders: tuple
    """Agents that lead now."""
    offsets: dict
    """agent -> (dx, dy) target offset."""
    neighbours: dict
    """agent -> tuple of agents it receives from."""
    centre: tuple
    heading: float
    state: str = "clear"
    shape_heading: float | None = None
    """[rad] heading the shaped offsets' along/lateral split refers to (the shaper's, frozen while shaping)."""
    W: float | None = None
    scale: float = 1.0
    zeta: float | None = None
    zeta_total: float | None = None
    member: int | None = None
    member_name: str | None = None
    height: float | None = None
    impassable: bool = False
    done: bool = False
    plan_id: str | None = None
    leg_start: float | None = None
    """[s] team time at which the active leg began."""

    def to_message(self, *, team: str, stamp: float) -> FormationState:
        return FormationState(team=team, agent=self.source, plan_id=self.plan_id, stamp=stamp, t=self.t, seq=self.seq,
                              leg=self.leg, leg_start=self.leg_start, goal_index=self.goal_index, goal=self.goal, leaders=tuple(self.leaders),
                              offsets={a: (float(o[0]), float(o[1])) for a, o in self.offsets.items()},
                              neighbours={a: tuple(n) for a, n in self.neighbours.items()},
                              centre=tuple(float(c) for c in self.centre), heading=float(self.heading),
                              shape_heading=None if self.shape_heading is None else float(self.shape_heading),
                              state=self.state, W=self.W, scale=float(self.scale), zeta=self.zeta,
                              zeta_total=self.zeta_total, member=self.member, member_name=self.member_name,
                              height=self.height, impassable=bool(self.impassable), done=bool(self.done))

    @classmethod
    def from_message(cls, m: FormationState) -> "Decision":
        return cls(t=m.t, seq=m.seq, source=m.agent, leg=m.leg, goal_index=m.goal_index, goal=m.goal,
                   leaders=tuple(m.leaders), offsets={a: (o[0], o[1]) for a, o in m.offsets.items()},
                   neighbours={a: tuple(n) for a, n in m.neighbours.items()}, centre=tuple(m.centre),
                   heading=m.heading, shape_heading=m.shape_heading, state=m.state, W=m.W, scale=m.scale, zeta=m.zeta, zeta_total=m.zeta_total,
                   member=m.member, member_name=m.member_name, height=m.height, impassable=m.impassable, done=m.done,
                   plan_id=m.plan_id, leg_start=m.leg_start)


def _fin(x):
    x = float(x)
    return x if math.isfinite(x) else None


# --------------------------------------------------------------------------- replica (pure)
class FormationReplica:
    """The formation supervisor of ``tvf sim`` for one scenario, stepped by a tracker (module docstring).

    Works in slot space: ``slots`` are the formation's member ids (rows of every offset array).  ``configs``: the
    scenario's typed configs (:class:`server.compose.Composed`); the goal tolerance is their ``sim`` part's (composed
    here when they have none)."""

    def __init__(self, scenario, *, seed: int = 0, configs=None):
        from controllers.formation_loop import formation_hook_from_scenario

        hook = formation_hook_from_scenario(scenario, seed=seed)  # the scenario -> parameters code of tvf sim
        self.scenario = scenario
        self.hook = hook
        ids = scenario.ids
        self.slots = tuple(ids[i] for i in hook.members)
        self.index = {s: i for i, s in enumerate(self.slots)}
        self.others = tuple(a for a in ids if a not in self.index)
        self.shape, self.set, self.params, self.loop = hook.shape, hook.set, hook.params, hook.loop
        self.mode = hook.mode
        self.goals = tuple(np.asarray(g, dtype=float) for g in hook.goals)
        self.adjacency_fixed, self.pinning_fixed = hook.adjacency_fixed, hook.pinning_fixed
        self.decentralised = bool(hook.decentralised)
        self.nominal = self.set.shapes[0].offsets if self.set is not None else self.shape.offsets
        sim = getattr(configs, "sim", None)
        if sim is None:
            sim = compose(scenario, parts=("sim",)).sim
        self.goal_tolerance = max(float(sim.goal_tolerance), 0.05)
        self.ref = None
        if self.mode == "reference":
            from controllers.reference import reference_from_dict

            self.ref = reference_from_dict(dict(scenario.reference))
        self.sup = None
        self._key = None
        self._goal_base = 0
        self.seq = 0
        self._t_last = None
        self.offsets = self.nominal.copy()
        self.last = None
        self.rebuilds = 0

    @property
    def n(self) -> int:
        return len(self.slots)

    def _build(self, leaders, goals, goal_base):
        from controllers.formation import FormationSupervisor

        old = self.sup
        kw = {}
        if self.adjacency_fixed is not None:
            kw = dict(adjacency=self.adjacency_fixed, pinning=self.pinning_fixed)
        elif leaders is not None:
            kw = dict(leaders=np.asarray(sorted(leaders), dtype=np.int64))
        sup = FormationSupervisor(self.shape, self.params, goals=goals, formation_set=self.set,
                                  goal_tolerance=self.goal_tolerance, **kw)
        if old is not None:  # carry the continuous state over: ζ progress, the reference rotation's origin
            if old.vf is not None and sup.vf is not None:
                sup.vf = old.vf
            if getattr(old, "_h0", None) is not None:
                sup._h0 = old._h0
        self.sup = sup
        self._goal_base = goal_base
        self.rebuilds += 1

    def schedule(self, leaders, goals=None, goal_base: int = 0) -> None:
        """Use a fixed leader set (slot indices; None = the supervisor selects at goals) and these goals
        (None = the scenario's) from now on.  The supervisor is rebuilt when the set or the goals change (a new
        leg: the shaper restarts, as ``tvf sim``'s does at every goal); ζ and the reference rotation carry over."""
        if self.mode == "reference" or goals is None:
            goals = self.goals  # reference mode: the reference drives, goals only end the run (as tvf sim)
            goal_base = 0
        goals = tuple(np.asarray(g, dtype=float).reshape(2) for g in goals)
        key = (None if leaders is None else tuple(sorted(int(i) for i in leaders)),
               tuple(tuple(float(v) for v in np.round(g, 9)) for g in goals), int(goal_base))
        if self.sup is not None and key == self._key:
            return
        self._key = key
        self._build(key[0], goals, int(goal_base))

    def step(self, t: float, X, points, *, tau: float | None = None, centre=None, heading: float | None = None):
        """One supervisor step at team time ``t``: ``X`` (n, 2) members' positions (slot order), ``points``
        (K, 2) merged cloud (or None), ``tau`` the plan's clock (reference mode), ``centre`` an override
        (decentralised), ``heading`` the travel direction (a planned leg's; default: towards the goal).
        Returns a dict in slot space, or None when the step is not possible yet."""
        if self.sup is None:
            self.schedule(None)
        X = np.asarray(X, dtype=float).reshape(self.n, 2)
        c = centre
        if self.mode == "reference":
            heading = None
            if tau is None:
                return None
            from controllers.reference import sample_reference

            P, V, _A, _J = sample_reference(self.ref, np.array([max(float(tau), 0.0)]))
            c = P[0]
            v = V[0]
            if float(np.hypot(*v)) > 1e-9:
                heading = math.atan2(v[1], v[0])
            elif not self.goals:
                heading = self.last["heading"] if self.last is not None else 0.0
        elif c is None:
            c = (X - self.offsets).mean(axis=0)
        if heading is None and self.mode != "reference" and self.last is not None:
            g = self.sup.goals[self.sup.goal_index] if self.sup.goal_index < len(self.sup.goals) else None
            if g is not None and float(np.hypot(*(np.asarray(c, dtype=float) - g))) < HEADING_HOLD_M:
                # near the goal the bearing centre → goal is ill-defined: it swings round (and with the leaders
                # resting at their planned ends it can point back at the passage the team just left, and shaping
                # for it keeps the centre off the goal); keep the heading the team arrived with
                heading = self.last["heading"]
        dt = self.loop.update_period if self._t_last is None else max(t - self._t_last, 0.0)
        self._t_last = t
        pts = np.zeros((0, 2)) if points is None or len(points) == 0 else np.asarray(points, dtype=float)
        st = self.sup.step(X, pts, dt=dt, centre=c, heading=heading)
        if st.leaders_changed and self.set is not None:
            from controllers.formation import GapShaper

            M = self.set.min_widths
            self.sup.shaper = GapShaper(self.set.shapes[0].offsets, st.leaders,
                                        replace(self.params, expand_after_all=True), required_width=float(M[0]),
                                        impassable_width=max(float(M[-1]) - self.loop.width_tolerance, 0.0))
        imp = bool(st.shape.impassable)
        vc = st.variable
        if vc is not None and vc.impassable:
            imp = imp or vc.W < float(self.set.min_widths[-1]) - self.loop.width_tolerance
        self.offsets = np.array(st.offsets, dtype=float)
        state, scale = st.shape.state, float(st.shape.scale_leader)
        if st.done and self.set is None and state != "clear":
            # the last goal is reached: the formation takes its planned (nominal) shape there.  The planned
            # leaders rest at their ends, so a gap still being shaped for would never be passed by the followers
            # (expanding waits for every member to cross the gap's line: a deadlock when the goal is just past
            # a passage); the plan placed the nominal formation collision-free at the goal
            self.offsets = np.array(self.sup.shaper.offsets, dtype=float)
            state, scale = "clear", 1.0
        self.seq += 1
        A = np.asarray(st.adjacency)
        out = {
            "t": float(t), "seq": self.seq, "leaders": tuple(int(i) for i in st.leaders),
            "offsets": self.offsets.copy(), "neighbours": [tuple(int(j) for j in np.flatnonzero(A[i] > 0)) for i in range(self.n)],
            "centre": (float(st.centre[0]), float(st.centre[1])), "heading": float(st.heading),
            "shape_heading": _fin(st.shape.heading),
            "goal_index": int(self._goal_base + st.goal_index),
            "goal": None if st.goal is None else (float(st.goal[0]), float(st.goal[1])),
            "state": state, "W": _fin(st.shape.W) if state != "clear" else None, "scale": scale,
            "zeta": None if vc is None else float(vc.zeta), "zeta_total": None if vc is None else float(vc.zeta_total),
            "member": None if vc is None else int(vc.index),
            "member_name": None if vc is None else self.set.shapes[int(vc.index)].name,
            "height": float(st.height) if self.set is not None else None,
            "impassable": imp, "done": bool(st.done), "leaders_changed": bool(st.leaders_changed),
        }
        self.last = out
        return out


# --------------------------------------------------------------------------- decentralised centre (one agent)
class DecentralisedCentre:
    """One agent's (5.6) centre estimate and its side of the leader consensus (module docstring)."""

    def __init__(self, replica: FormationReplica, slot: str):
        from controllers.formation import share_weights
        from controllers.formation_loop import _ring_adjacency  # the ring tvf sim uses (same graph)

        self.replica = replica
        self.slot = slot
        self.i = replica.index[slot]
        nom = replica.nominal
        A = _ring_adjacency(nom)
        self.A = A
        F = share_weights(nom, A) if replica.params.share_weights else np.repeat((A + np.eye(len(nom)))[:, :, None], 2, axis=2)
        self.F = F[self.i]  # (n, 2) weights of row i
        self.nbrs = tuple(int(j) for j in np.flatnonzero(A[self.i] > 0))
        self.delta = nom
        self.estimate = None
        self.round = None
        self.goal = None
        self.origin = slot
        self.choice: tuple = ()
        self.confidence = None
        self.own = None

    def step(self, x_own, neighbours: dict) -> np.ndarray:
        """``x_own`` (2,) own position; ``neighbours`` slot index -> (position (2,), estimate (2,)) of the fresh
        neighbours.  Returns the new estimate."""
        i, d, F = self.i, self.delta, self.F
        x_own = np.asarray(x_own, dtype=float)
        if self.estimate is None:
            self.estimate = x_own - d[i]
        num = F[i] * (x_own - d[i])
        den = F[i].copy()
        s = np.zeros(2)
        k = 0
        for j in self.nbrs:
            v = neighbours.get(j)
            if v is None:
                continue
            pj, ej = v
            num = num + F[j] * (np.asarray(pj, dtype=float) - d[j])
            den = den + F[j]
            s = s + np.asarray(ej, dtype=float)
            k += 1
        nu = num / den
        self.estimate = (s + nu) / (k + 1.0)
        return self.estimate

    def start_round(self, rnd: int, goal) -> None:
        """A new consensus round (at a goal / leg): own choice from own estimate."""
        from controllers.formation import leader_confidence, select_leaders

        if self.estimate is None or goal is None:
            return
        g = np.asarray(goal, dtype=float)
        c = np.asarray(self.estimate, dtype=float)
        if float(np.hypot(*(g - c))) < 1e-9:
            g = c + np.array([1.0, 0.0])
        idx = select_leaders(self.delta, c, g)
        mask = np.zeros(len(self.delta), dtype=bool)
        mask[idx] = True
        C, _D = leader_confidence(self.delta, mask[None], c[None], g)
        self.round, self.goal = int(rnd), g
        self.origin = self.slot
        self.choice = tuple(self.replica.slots[int(j)] for j in idx)
        self.confidence = float(C[0])
        self.own = (self.choice, self.confidence)

    def offer(self, origin: str, choice, confidence, rnd: int) -> bool:
        """A neighbour's held choice; adopt it if it is better (greater C; equal C: lower origin) and not our own
        echo.  Returns True when the held choice changed."""
        if self.round is None or rnd != self.round or origin is None or confidence is None or origin == self.slot:
            return False
        if confidence > self.confidence or (confidence == self.confidence and origin < self.origin):
            if origin != self.origin or tuple(choice) != self.choice:
                self.origin, self.choice, self.confidence = origin, tuple(choice), float(confidence)
                return True
        return False


# --------------------------------------------------------------------------- trailing along the leaders' path
class LeaderPath:
    """The leaders' planned midpoint path of one leg as a polyline parametrised by arc length (module docstring,
    "Followers behind the leaders"), extended ``back_m`` straight back along its initial direction."""

    def __init__(self, tracks, t_a: float, t_b: float, *, step: float = 0.1, back_m: float = 4.0, min_seg: float = 0.01):
        ts = np.arange(t_a, t_b + step, step) if t_b > t_a else np.array([t_a])
        M = np.zeros((len(ts), 2))
        for tr in tracks:
            M += np.array([tr.sample(float(t))[:2] for t in ts])
        M /= len(tracks)
        keep = [0]  # drop the samples where the leaders rest (no direction there)
        for i in range(1, len(M)):
            if np.hypot(*(M[i] - M[keep[-1]])) >= min_seg:
                keep.append(i)
        M = M[keep]
        if len(M) < 2:
            self.ok = False
            return
        u0 = (M[1] - M[0]) / np.hypot(*(M[1] - M[0]))
        back = M[0] - np.outer(np.linspace(back_m, min_seg, max(2, int(back_m / 0.1))), u0)
        P = np.vstack([back, M])
        seg = np.hypot(*np.diff(P, axis=0).T)
        self.P = P
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.T = np.diff(P, axis=0) / seg[:, None]
        self.s0 = float(self.s[len(back)])  # arc length of the leg's first point
        self.ok = True
        self.hint = None

    def locate(self, p, window: float = 1.5) -> float:
        """Arc length of the path point nearest to ``p``, searched within ``window`` m of the previous answer."""
        P = self.P
        if self.hint is None:
            lo, hi = 0, len(P)
        else:
            lo = int(np.searchsorted(self.s, self.hint - window))
            hi = int(np.searchsorted(self.s, self.hint + window)) + 1
        A, B = P[max(lo - 1, 0):min(hi, len(P) - 1)], P[max(lo - 1, 0) + 1:min(hi, len(P) - 1) + 1]
        if not len(A):
            self.hint = float(self.s[-1]) if self.hint is None else self.hint
            return self.hint
        AB = B - A
        L2 = (AB * AB).sum(axis=1)
        w = np.clip(((np.asarray(p) - A) * AB).sum(axis=1) / np.maximum(L2, 1e-12), 0.0, 1.0)
        Q = A + w[:, None] * AB
        i = int(np.argmin(((Q - p) ** 2).sum(axis=1)))
        k = max(lo - 1, 0) + i
        self.hint = float(self.s[k] + w[i] * (self.s[k + 1] - self.s[k]))
        return self.hint

    def at(self, sq: float):
        """``(point (2,), unit tangent (2,))`` at arc length ``sq`` (clamped to the path)."""
        sq = min(max(sq, 0.0), float(self.s[-1]))
        k = min(max(int(np.searchsorted(self.s, sq, side="right")) - 1, 0), len(self.T) - 1)
        return self.P[k] + (sq - self.s[k]) * self.T[k], self.T[k]


# --------------------------------------------------------------------------- per-tracker composition
@dataclass
class _Ramp:
    frm: dict = field(default_factory=dict)
    to: dict = field(default_factory=dict)
    t0: float = 0.0
    period: float = 0.2
    key: tuple | None = None


class TeamFormation:
    """The formation side of one tracker (module docstring); created and driven by :class:`~server.tracker.core.Tracker`."""

    def __init__(self, tracker, kind: str):
        self.tr = tracker
        self.kind = kind
        sc = tracker.scenario
        self.supervised = kind == "supervised"
        self.replica = FormationReplica(sc, seed=0, configs=getattr(tracker, "configs", None)) if self.supervised else None
        self.slots_of_role = role_slots(sc)
        self.legs: TeamLegs | None = None
        self.legs_raw: bytes | None = None
        self._scans_raw: dict[str, bytes] = {}
        self._scan_cache: dict[str, tuple[bytes, LidarScan, np.ndarray]] = {}
        self._fs_raw: dict[str, bytes] = {}
        self._fs_cache: dict[str, tuple[bytes, FormationState]] = {}
        self._centre_raw: dict[str, bytes] = {}
        self._centre_cache: dict[str, tuple[bytes, CentreEstimate]] = {}
        self.decision: Decision | None = None
        self.own: Decision | None = None
        self.coordinator: str | None = None
        self._ramp = _Ramp()
        self._next_sup = -math.inf
        lid = tracker.lidar.period if tracker.lidar is not None else None
        self.period = float(lid) if lid else (self.replica.loop.update_period if self.replica else 0.2)
        self._ramp.period = self.period  # offsets move to each new command over one supervisor period (tvf sim: a scan)
        self.own_scan = None  # (t, pose, ranges)
        self._last_scan_pub = -math.inf
        self.scans_published = 0
        self.states_published = 0
        self.centre = None
        me = tracker.agent
        if self.replica is not None and self.replica.decentralised and me in self.replica.index:
            self.centre = DecentralisedCentre(self.replica, me)
        self._leg = None
        self._leaders_key = None
        self._last_state = None
        self._last_member = None
        self._pubs = {}
        self._soa_cache = None
        self._sched_cache = None
        self._recv = None
        self._leg_state = None  # (k, start team time, the TeamLegs it refers to)
        self._paths: dict = {}
        self._reached: dict[int, float] = {}
        self.trace = {k: [] for k in ("t", "state", "W", "scale", "zeta_total", "height", "leaders")}
        """This tracker's own replica decisions (also when it follows the coordinator's), at most TRACE_MAX."""

    # ------------------------------------------------------------------ zenoh
    def start(self, session, keys, team, *, serve_cache: bool):
        from ..client import LatestFollower, _callback
        import zenoh

        ents = []
        if self.supervised:
            ents.append(session.declare_subscriber(keys.all_scans, _callback(self._on_scan)))
            ents.append(session.declare_subscriber(keys.formation(team), _callback(self._on_fs)))
            if self.centre is not None:
                ents.append(session.declare_subscriber(keys.all_centres, _callback(self._on_centre)))
                self._pubs["centre"] = session.declare_publisher(keys.centre(self.tr.agent), encoding="application/json")
            self._pubs["formation"] = session.declare_publisher(keys.formation(team), encoding="application/json")
            if self.tr.is_ground and self.tr.config.publish_scans is not False:
                self._pubs["scan"] = session.declare_publisher(keys.scan(self.tr.agent), encoding="application/json",
                                                               congestion_control=zenoh.CongestionControl.DROP)
        elif self.tr.is_ground and self.tr.config.publish_scans:
            self._pubs["scan"] = session.declare_publisher(keys.scan(self.tr.agent), encoding="application/json",
                                                           congestion_control=zenoh.CongestionControl.DROP)
        if serve_cache:
            ents.append(session.declare_queryable(keys.legs(team), _callback(self._on_legs_query)))
        self._keys, self._team, self._session = keys, team, session
        follower = LatestFollower(session, keys.legs(team), self._on_legs, fetch_timeout_s=1.0)
        return ents, [follower], list(self._pubs.values())

    def _on_scan(self, sample):
        a = self.tr.keys.robot_of(str(sample.key_expr), "scan")
        if a is None or a == self.tr.agent:
            return
        self._scans_raw[a] = sample.payload.to_bytes()

    def _on_fs(self, sample):
        raw = sample.payload.to_bytes()
        try:
            m = FormationState.from_json(raw)
        except Exception:
            return
        if m.team != self._team or m.agent == self.tr.agent:
            return
        self._fs_cache[m.agent] = (raw, m, time.monotonic())

    def _on_centre(self, sample):
        a = self.tr.keys.robot_of(str(sample.key_expr), "centre")
        if a is None or a == self.tr.agent:
            return
        self._centre_raw[a] = sample.payload.to_bytes()

    def _on_legs(self, key, msg):
        if not isinstance(msg, TeamLegs) or msg.team != self._team:
            return
        with self.tr._lock:
            if self.legs is not None and _legs_rank(msg) <= _legs_rank(self.legs):
                return
            self.legs = msg
            self.legs_raw = msg.to_json()
            self.tr._dirty = True
        self.tr._event("legs", plan_id=msg.plan_id, n_legs=len(msg.legs), generation=msg.generation)

    def offer_legs(self, msg: TeamLegs) -> None:
        """Take a leg schedule given in process (tests, a co-located planner)."""
        self._on_legs(None, msg)

    def _on_legs_query(self, query):
        items = [(self._keys.legs(self._team), self.legs_raw)] if self.legs_raw else []
        self.tr._reply_all(query, items)

    def close(self):
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
        self._pubs.clear()

    # ------------------------------------------------------------------ plan schedule
    def schedule(self):
        """The leg schedule of the current plan (None: none, or for another plan)."""
        legs = self.legs
        if legs is None or legs.plan_id != self.tr.view.plan_id:  # view.plan_id: the roles message it was built from
            return None
        return legs

    def t0(self, legs=None) -> float | None:
        legs = legs or self.schedule()
        if legs is not None:
            return legs.t0 if legs.t0 is not None else self.tr.clock.team_of_wall(legs.stamp)
        v = self.tr.view
        tracks = list(v.tracks.values()) if v.tracks else []
        return tracks[0].t0 if tracks else None

    def plan_end(self, t0: float) -> float:
        """[s] end of the plan on its own clock: the last planned leg's ``t_end``, else the latest trajectory end."""
        legs = self.schedule()
        if legs is not None:
            ends = [lg.t_end for lg in legs.legs if lg.t_end is not None]
            if ends:
                return max(ends)
        tracks = self.tr.view.tracks
        return max((tr.t_end for tr in tracks.values()), default=math.inf) - t0 if tracks else math.inf

    def slot_of_agent(self) -> dict:
        """agent -> slot from the current roles (leg-0 role names -> slots)."""
        v = self.tr.view
        c = self._soa_cache
        if c is not None and c[0] is v:
            return c[1]
        roles = v.roles or {}
        out = {a: self.slots_of_role[r] for a, r in sorted(roles.items(), key=lambda ar: role_number(ar[1]))
               if r in self.slots_of_role}
        self._soa_cache = (v, out)
        return out

    def _schedule_table(self):
        """(legs, t0, [t_start], [leader agents per leg]) for the current plan and roles, cached."""
        legs = self.schedule()
        if legs is None:
            return None
        v = self.tr.view
        c = self._sched_cache
        if c is not None and c[0] is legs and c[1] is v:
            return c[2]
        t0 = self.t0(legs)
        r0 = legs.legs[0].roles
        holder = {s: a for a, s in self.slot_of_agent().items()}
        starts, leaders = [], []
        for leg in legs.legs:
            if leg.t_start is None:
                break
            starts.append(leg.t_start)
            out = []
            for a in leg.leaders:
                s = self.slots_of_role.get(r0.get(a))
                if s is not None and s in holder:
                    out.append(holder[s])
            leaders.append(tuple(out))
        if not starts:
            starts, leaders = [0.0], [tuple()]
        tab = (legs, t0, starts, leaders)
        self._sched_cache = (legs, v, tab)
        return tab

    def leg_at(self, t: float):
        """``(k, LegEntry, leader agents (role order))`` of the leg running at team time ``t``, or None."""
        tab = self._schedule_table()
        if tab is None:
            return None
        legs, t0, starts, leaders = tab
        k = self._leg_clock(t, tab)[0]
        return k, legs.legs[k], leaders[k]

    def _leg_clock(self, t: float, tab) -> tuple[int, float]:
        """``(k, start)``: the active leg and the team time it began.  Supervised: the decision in use (the
        coordinator's), else this tracker's own leg state; otherwise (and before any) by time alone."""
        legs, t0, starts, _ = tab
        d = self.decision
        if self.supervised:
            if d is not None and d.leg is not None and d.leg_start is not None and d.plan_id == legs.plan_id \
                    and d.leg < len(starts):
                return d.leg, d.leg_start
            st = self._leg_state
            if st is not None and st[2] is legs:
                return st[0], st[1]
        k = max(0, bisect_right(starts, t - t0 + 1e-9) - 1)
        return k, t0 + starts[k]

    def plan_time(self, t: float) -> tuple[float, bool]:
        """``(t_sample, held)``: the team time at which to sample the planned trajectories now.  Leg k's pieces
        play from the leg's start (``t - Δ_k``, Δ_k = how late the leg began against ``t0 + t_start``); past the
        leg's end, while the next leg waits for the team to reach this leg's goal, they hold the end (``held``)."""
        tab = self._schedule_table()
        if tab is None:
            return t, False
        legs, t0, starts, _ = tab
        k, start = self._leg_clock(t, tab)
        delta = start - (t0 + starts[k])
        ts = t - delta
        end = legs.legs[k].t_end
        if end is not None and k + 1 < len(starts) and ts > t0 + end:
            return t0 + end, True
        return ts, False

    def _advance_leg(self, t: float, tab) -> tuple[int, float]:
        """This tracker's own leg state machine (the coordinator's is the one in use): leg k+1 begins at its due
        time ``t0 + t_start(k+1) + Δ_k``, but not before the supervisor's centre reached leg k's goal (goal legs),
        at most ``LEG_WAIT_S`` later; the wait shifts the clock of the legs after it.  A schedule of the same plan
        that arrives again (a replan moved its legs: a higher ``generation``) keeps the running leg, how late it
        began and the goals reached."""
        legs, t0, starts, _ = tab
        st = self._leg_state
        if st is not None and st[2] is not legs and st[2].plan_id == legs.plan_id and st[0] < len(starts) \
                and st[2].legs[st[0]].t_start is not None:
            # the same plan's schedule again (a replan moved its legs): keep the running leg and how late it began
            k, start, old = st
            st = (k, start + (starts[k] - old.legs[k].t_start), legs)
        elif st is None or st[2] is not legs:
            k = max(0, bisect_right(starts, t - t0 + 1e-9) - 1)
            st = (k, t0 + starts[k], legs)
            self._reached = {}
        k, start, _ = st
        while k + 1 < len(starts):
            due = t0 + starts[k + 1] + (start - (t0 + starts[k]))
            if t < due - 1e-9:
                break
            if legs.legs[k].kind == "goal":
                ra = self._reached.get(k)
                if ra is None and t < due + LEG_WAIT_S:
                    break
                if ra is None:
                    self.tr._event("leg_timeout", leg=k, waited_s=round(t - due, 3), t=t)
                start = max(due, ra) if ra is not None else t
            else:
                start = due
            k += 1
        self._leg_state = (k, start, legs)
        return k, start

    # ------------------------------------------------------------------ per control step
    def positions(self, t: float, smp):
        """Members' positions (slot order) for the replica: own, else the holder's latest (extrapolated while fresh),
        else the slot's nominal place around the known ones, else the scenario start."""
        rep = self.replica
        holder = {s: a for a, s in self.slot_of_agent().items()}
        X = np.full((rep.n, 2), np.nan)
        for i, s in enumerate(rep.slots):
            a = holder.get(s)
            if a is None:  # vacant slot (its agent left): placed around the others below
                continue
            if a == self.tr.agent and smp is not None:
                X[i] = (smp.x, smp.y)
                continue
            p = self.tr.peer_position(a, t)
            if p is not None:
                X[i] = (p[0], p[1])
        bad = ~np.isfinite(X).all(axis=1)
        if bad.any():
            ok = ~bad
            if ok.any():
                c = (X[ok] - rep.offsets[ok]).mean(axis=0)
                X[bad] = c + rep.offsets[bad]
            else:
                X[:] = np.array([self.tr.scenario.agent(s).start[:2] for s in rep.slots], dtype=float)
        return X

    def cloud(self, t: float) -> np.ndarray | None:
        """Merged world-frame cloud of the fresh scans of the ground robots (own scan included)."""
        stale = self.tr.stale_window()
        parts = []
        if self.own_scan is not None and t - self.own_scan[0] <= stale:
            parts.append(self.own_scan[3])
        for a, raw in list(self._scans_raw.items()):
            got = self._scan_cache.get(a)
            if got is None or got[0] is not raw:
                try:
                    m = LidarScan.from_json(raw)
                except Exception:
                    continue
                got = (raw, m, m.points())
                self._scan_cache[a] = got
            if t - got[1].t <= stale:
                parts.append(got[2])
        if not parts:
            return None
        return np.vstack(parts)

    @property
    def publishes_scans(self) -> bool:
        return "scan" in self._pubs

    def note_scan(self, t: float, pose, ranges) -> None:
        """The tracker took a scan: keep it for the cloud and publish it (bounded wall rate)."""
        if self.tr.lidar is None or not (self.supervised or "scan" in self._pubs):
            return
        from maps.raycast import scan_to_points

        r = np.asarray(ranges, dtype=float).reshape(-1)
        self.own_scan = (t, tuple(pose), r, scan_to_points(np.asarray(pose, dtype=float), r, self.tr.lidar))
        pub = self._pubs.get("scan")
        if pub is None:
            return
        now = time.time()
        cap = self.tr.config.scan_max_hz
        if now - self._last_scan_pub < 1.0 / cap - 1e-6:
            return
        self._last_scan_pub = now
        msg = LidarScan.of(agent=self.tr.agent, team=self._team, t=t, stamp=now, pose=pose, ranges=r, spec=self.tr.lidar)
        try:
            pub.put(msg.to_json())
            self.scans_published += 1
        except Exception as exc:  # pragma: no cover
            log.debug("scan publish failed: %s", exc)

    def step(self, t: float, smp) -> None:
        """Per control step: decentralised estimate, the replica at its period, the received decision, the ramp."""
        if not self.supervised:
            if self.legs is not None:
                sched = self.leg_at(t)
                if sched is not None and sched[0] != self._leg:
                    self._leg = sched[0]
                    self.tr._event("leg", leg=sched[0], kind=sched[1].kind, leaders=list(sched[2]), t=t)
            return
        if self.centre is not None and smp is not None:
            self._centre_step(t, smp)
        if t >= self._next_sup - 1e-9 and self.tr.view.plan_id is not None and self.tr.view.roles:
            self._next_sup = t + self.period
            try:
                self._supervise(t, smp)
            except Exception as exc:  # a replica failure must not stop the robot: keep the last decision
                log.warning("%s: formation replica step failed: %s", self.tr.agent, exc)
                self.tr._event("replica_failed", error=str(exc))
        self._choose(t)

    def _centre_step(self, t, smp):
        rep, c = self.replica, self.centre
        stale = self.tr.stale_window()
        holder = {s: a for a, s in self.slot_of_agent().items()}
        nb = {}
        for j in c.nbrs:
            a = holder.get(rep.slots[j])
            if a is None:
                continue
            m = self._centre_msg(a)
            st = self.tr.peer_state(a)
            if m is None or st is None or t - m.t > stale or t - st.t > stale:
                continue
            nb[j] = ((st.x, st.y), m.estimate)
            if m.origin is not None and m.confidence is not None and c.offer(m.origin, m.choice, m.confidence, m.round):
                self.tr._event("consensus", round=c.round, origin=c.origin, choice=list(c.choice),
                               confidence=round(c.confidence, 6))
        c.step((smp.x, smp.y), nb)

    def _centre_msg(self, a):
        raw = self._centre_raw.get(a)
        if raw is None:
            return None
        got = self._centre_cache.get(a)
        if got is not None and got[0] is raw:
            return got[1]
        try:
            m = CentreEstimate.from_json(raw)
        except Exception:
            return got[1] if got is not None else None
        self._centre_cache[a] = (raw, m)
        return m

    def centre_estimates(self, t) -> list:
        """Fresh estimates of the members (own included)."""
        out = []
        if self.centre is not None and self.centre.estimate is not None:
            out.append(np.asarray(self.centre.estimate, dtype=float))
        for a in list(self._centre_raw):
            m = self._centre_msg(a)
            if m is not None and t - m.t <= self.tr.stale_window():
                out.append(np.asarray(m.estimate, dtype=float))
        return out

    def publish_centre(self, t) -> None:
        c = self.centre
        pub = self._pubs.get("centre")
        if c is None or pub is None or c.estimate is None:
            return
        m = CentreEstimate(agent=self.tr.agent, team=self._team, t=float(t), stamp=time.time(),
                           estimate=(float(c.estimate[0]), float(c.estimate[1])), round=int(c.round or 0),
                           origin=c.origin if c.round is not None else None, choice=tuple(c.choice),
                           confidence=c.confidence)
        try:
            pub.put(m.to_json())
        except Exception as exc:  # pragma: no cover
            log.debug("centre publish failed: %s", exc)

    def _supervise(self, t, smp):
        rep = self.replica
        tr = self.tr
        tab = self._schedule_table()
        t0 = self.t0()
        leg_index = leg_start = None
        sched = None
        if tab is not None:
            k, leg_start = self._advance_leg(t, tab)
            sched = (k, tab[0].legs[k], tab[3][k])
            _, leg, lead_agents = sched
            leg_index = k
            soa = self.slot_of_agent()
            idx = [rep.index[soa[a]] for a in lead_agents if a in soa and soa[a] in rep.index]
            legs = self.schedule().legs
            if leg.kind == "goal":
                goals = [lg.goal for lg in legs[k:] if lg.kind == "goal" and lg.goal is not None]
                rep.schedule(idx or None, goals or None, goal_base=k)
            else:
                rep.schedule(idx or None)
            if leg_index != self._leg:
                self._leg = leg_index
                tr._event("leg", leg=k, kind=leg.kind, leaders=list(lead_agents), t=t)
                if self.centre is not None:
                    self.centre.start_round(k, leg.goal)
        X = self.positions(t, smp)
        centre = None
        if self.centre is not None and rep.mode != "reference":
            ests = self.centre_estimates(t)
            if ests:
                centre = np.mean(ests, axis=0)
        tau = None if t0 is None else min(t - t0, self.plan_end(t0))  # the reference stops where the plan ends
        out = rep.step(t, X, self.cloud(t), tau=tau, centre=centre)
        if out is None:
            return
        if leg_index is not None and out["goal_index"] > leg_index:
            self._reached.setdefault(leg_index, t)
        if sched is None and self.centre is not None and (out["leaders_changed"] or self.centre.round is None):
            self.centre.start_round(out["goal_index"], out["goal"])
        holder = {s: a for a, s in self.slot_of_agent().items()}
        agents_of = [holder.get(s) for s in rep.slots]
        offsets, neighbours = {}, {}
        for i, a in enumerate(agents_of):
            if a is None:
                continue
            offsets[a] = (float(out["offsets"][i, 0]), float(out["offsets"][i, 1]))
            neighbours[a] = tuple(agents_of[j] for j in out["neighbours"][i] if agents_of[j] is not None)
        members = tuple(a for a in agents_of if a is not None)
        for a in rep.others:  # not formation members: track the members' centre (zero offset)
            offsets[a] = (0.0, 0.0)
            neighbours[a] = members
        leaders = tuple(agents_of[i] for i in out["leaders"] if agents_of[i] is not None)
        if sched is not None:  # the leg's leaders, in the leg's role order
            leaders = tuple(a for a in sched[2] if a in offsets)
        else:
            leaders = tuple(sorted(leaders, key=lambda a: role_number((tr.view.roles or {}).get(a, "~"))))
        d = Decision(t=out["t"], seq=out["seq"], source=tr.agent, leg=leg_index, goal_index=out["goal_index"],
                     goal=out["goal"], leaders=leaders, offsets=offsets, neighbours=neighbours, centre=out["centre"],
                     heading=out["heading"], shape_heading=out["shape_heading"], state=out["state"], W=out["W"], scale=out["scale"], zeta=out["zeta"],
                     zeta_total=out["zeta_total"], member=out["member"], member_name=out["member_name"],
                     height=out["height"], impassable=out["impassable"], done=out["done"],
                     plan_id=tr.view.plan_id, leg_start=leg_start)
        self.own = d
        if len(self.trace["t"]) < TRACE_MAX:
            tr_ = self.trace
            tr_["t"].append(round(t, 4))
            tr_["state"].append(d.state)
            tr_["W"].append(None if d.W is None else round(d.W, 4))
            tr_["scale"].append(round(d.scale, 4))
            tr_["zeta_total"].append(None if d.zeta_total is None else round(d.zeta_total, 4))
            tr_["height"].append(None if d.height is None else round(d.height, 4))
            tr_["leaders"].append(list(d.leaders))
        if self._coordinator_msg(t) is None:
            pub = self._pubs.get("formation")
            if pub is not None:
                try:
                    pub.put(d.to_message(team=self._team, stamp=time.time()).to_json())
                    self.states_published += 1
                except Exception as exc:  # pragma: no cover
                    log.debug("formation state publish failed: %s", exc)

    def _coordinator_msg(self, t):
        """The fresh formation state of the best-ranked agent above us (:meth:`rank`, same plan), or None.  Fresh = received
        within ``stale_s`` of team time (on the team clock, whatever this loop's own lag) and at least
        ``COORDINATOR_HOLD_S`` wall seconds: a coordinator whose loop runs late keeps coordinating."""
        best = None
        me = self.rank(self.tr.agent)
        pid = self.tr.view.plan_id
        hold = max(self.tr.config.stale_s / self.tr.clock.scale, COORDINATOR_HOLD_S)
        now = time.monotonic()
        for a, (raw, m, rx) in list(self._fs_cache.items()):
            if self.rank(a) >= me or now - rx > hold:
                continue
            if pid is not None and m.plan_id is not None and m.plan_id != pid:
                continue
            if best is None or self.rank(a) < self.rank(best.agent):
                best = m
        return best

    def rank(self, agent: str) -> tuple:
        """Coordinator order: formation members first (they scan the way ahead themselves), then by agent id."""
        return (0 if agent in self.replica.index else 1, agent)

    def _choose(self, t):
        m = self._coordinator_msg(t)
        if m is None:
            d = self.own
        elif self._recv is not None and self._recv[0] is m:
            d = self._recv[1]
        else:
            d = Decision.from_message(m)
            self._recv = (m, d)
            tab = self._schedule_table()
            if tab is not None and d.leg is not None and d.leg_start is not None and d.plan_id == tab[0].plan_id \
                    and d.leg < len(tab[2]):
                self._leg_state = (d.leg, d.leg_start, tab[0])  # warm standby: the coordinator's leg clock
        if d is None:
            return
        src = d.source
        if src != self.coordinator:
            self.tr._event("coordinator", agent=src, t=t)
            self.coordinator = src
        if self.decision is None or (d.source, d.seq, d.t) != (self.decision.source, self.decision.seq, self.decision.t):
            self._new_target(t, d)
            if d.state != self._last_state:
                self.tr._event("shaping", state=d.state, W=d.W, t=t, source=src)
                self._last_state = d.state
            if d.member != self._last_member:
                self.tr._event("member", member=d.member, name=d.member_name, zeta=d.zeta, t=t, source=src)
                self._last_member = d.member
            lk = tuple(d.leaders)
            if lk != self._leaders_key:
                self.tr._event("leaders", leaders=list(lk), leg=d.leg, goal_index=d.goal_index, t=t, source=src)
                self._leaders_key = lk
            self.decision = d

    def _new_target(self, t, d: Decision):
        r = self._ramp
        first = not r.to
        cur = {a: self.offset(a, t) for a in d.offsets} if not first else {}
        r.frm = {a: (cur.get(a) or d.offsets[a]) for a in d.offsets}
        r.to = dict(d.offsets)
        r.t0 = t

    # ------------------------------------------------------------------ what the controller uses
    def offset(self, agent: str, t: float):
        r = self._ramp
        to = r.to.get(agent)
        if to is None:
            return None
        frm = r.frm.get(agent, to)
        a = min(1.0, max(0.0, (t - r.t0) / r.period)) if r.period > 0 else 1.0
        return (frm[0] + a * (to[0] - frm[0]), frm[1] + a * (to[1] - frm[1]))

    def offset_rate(self, agent: str, t: float):
        r = self._ramp
        to = r.to.get(agent)
        if to is None or r.period <= 0 or t - r.t0 >= r.period:
            return (0.0, 0.0)
        frm = r.frm.get(agent, to)
        return ((to[0] - frm[0]) / r.period, (to[1] - frm[1]) / r.period)

    def leaders_now(self, t: float):
        """Agents that lead at team time ``t`` (tuple) or None when nothing formation-level is known."""
        if self.decision is not None and self.decision.leaders:
            return self.decision.leaders
        sched = self.leg_at(t)
        if sched is not None:
            return sched[2]
        return None

    def leader_path(self, t: float, leaders) -> LeaderPath | None:
        """The current leg's :class:`LeaderPath` of ``leaders`` (the mean of their slots' planned trajectories; one
        leader: its path), cached per leg and leader set; None in reference mode, without trajectories, or for a
        path that does not move."""
        if self.replica is None or self.replica.mode == "reference":
            return None
        v = self.tr.view
        tab = self._schedule_table()
        k = self._leg_clock(t, tab)[0] if tab is not None else None
        key = (tuple(leaders), k, id(v), id(tab[0]) if tab is not None else None)
        got = self._paths.get(key)
        if got is not None or key in self._paths:
            return got
        roles = v.roles or {}
        tracks = [v.tracks[roles[a]] for a in leaders if roles.get(a) in v.tracks]
        path = None
        if tracks:
            if tab is not None:
                legs, t0, _, _ = tab
                lg = legs.legs[k]
                t_a = t0 + (lg.t_start or 0.0)
                t_b = t0 + (lg.t_end if lg.t_end is not None else max(tr.t_end - t0 for tr in tracks))
            else:
                t_a = min(tr.t0 for tr in tracks)
                t_b = max(tr.t_end for tr in tracks)
            try:
                path = LeaderPath(tracks, t_a, t_b)
            except Exception as exc:  # pragma: no cover - never stop the robot for the path
                log.debug("leader path failed: %s", exc)
                path = None
            if path is not None and not path.ok:
                path = None
        if len(self._paths) > 64:
            self._paths.clear()
        self._paths[key] = path
        return path

    def height(self) -> float | None:
        d = self.decision
        return None if d is None else d.height
