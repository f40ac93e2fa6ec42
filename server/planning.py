"""Scenario → GPMP2 plan legs → ``tvf.trajectory/1`` document (the composition the CLI and service share).

The planner core (:mod:`planner`) knows nothing about scenario files; this
module wires a :class:`maps.scenario.Scenario` to it.  Every scenario becomes
a sequence of **legs** (one :class:`planner.PlanProblem` per leg and
*layer*, below), planned in order and chained by
:func:`planner.sequence.plan_sequence`: leg k starts where leg k-1 ended
(position and velocity), and each agent's legs are joined into one
trajectory.  Which legs a scenario gets:

1. **Team goal sequence** (a formation and team ``goals``, no ``reference``):
   one leg per goal, in order.  Formation centre at the start
   ``c_0 = mean(start_i − δ_i)`` over the formation members (the simulator's
   virtual leader starts there); leg k goes from goal k-1 (``c_0`` for k = 0)
   to goal k.  Per leg (SPEC §5.1: leaders are re-selected whenever a goal is
   reached) the **leader slots** are chosen for that leg's goal seen from the
   leg's start centre by :func:`controllers.formation.select_leaders` (face
   rule; fallback: rank slots by ``δ_i · ĝ``, front two).  The **E-CARGO slot
   assignment** (:func:`planner.roles.assign_slots`, SPEC §7.3) is made once,
   from the start positions against the slots ``c_0 + δ``, and kept for every
   leg.  Leaders are planned from where they are at the leg's start to goal
   k + their slot offset, at rest at both ends (the virtual leader stops at
   every goal); formation edges between consecutive leaders
   ``δ = δ_slot(a) − δ_slot(b)``.  Roles per leg: leader slots ``L1, L2, …``
   in offset order, the others ``F1, F2, …``.
2. **Reference following** (a ``reference``: point, line, circle, spiral,
   waypoints — the virtual leader the simulator's formation follows):

   * horizon ``T = min(parameters.sim.t_max (default 100 s), the reference's
     own duration)``, cut where the reference leaves the map and, when the
     scenario also has team goals, at the reference's closest approach to the
     last goal (if it comes within 0.5 m: ``ch6_tri_line`` stops at x = 12);
   * waypoint times every :data:`REFERENCE_STEP_S` (10 s) plus ``T`` (the
     last regular one is merged into ``T`` when closer than a quarter step)
     and, for a ``waypoints`` reference, its corner times; at each waypoint
     the leader slot position is ``ref(t) + R(θ(t)) δ`` and its velocity
     ``ref'(t) + θ'(t) J R(θ(t)) δ`` (J = 90° turn), where θ(t) = heading of
     the reference velocity minus its heading at t = 0 when
     ``parameters.formation.rotate_with_reference`` is true (as the
     simulator's supervisor rotates the offsets), else 0; at a corner the
     mean of the incoming and outgoing velocities is used;
   * a waypoint where some leader's slot is off the map or within the
     planner's obstacle band (body clearance ≤ ``epsilon``: the tight goal
     prior would fight the obstacle cost, and a narrower formation may be
     needed there) is dropped and its neighbours' legs merge, so the planner
     passes the obstruction over the longer leg; the plan starts with the
     agents at rest at their starts and ends at rest at the last waypoint;
   * one leg per waypoint interval: ``total_time`` = the waypoints' time
     difference (the trajectories' times are the reference's clock: the
     planner's uniform time stretching ``time_scaling`` is off for these legs
     unless set explicitly; its soft speed limit stays), start and goal
     velocities = the slot velocities, ``n_support = max(10, min(n_support,
     ⌈T_leg / 0.5 s⌉ + 1))`` unless ``n_support`` was set explicitly
     (scenario or override); an explicit ``total_time`` is ignored (noted);
   * leaders are selected once (like the simulator's supervisor in reference
     mode): centre ``ref(0)``, goal = the first team goal if any, else one
     metre along the reference's initial velocity; the formation edges of a
     leg use the rotation at the leg's mid-time;
   * a **point** reference (consensus at the VL, ``ch3_six_agents``): one leg
     from the starts to the VL point + slot offsets, leaders selected from
     ``c_0`` towards the point, horizon from the planner parameters.
3. **Agents with their own goals** (no formation): leg k plans every agent
   with goals towards its goal k (agents whose sequence is shorter stay at
   their last goal: still planned, so the others keep their distance), roles
   ``L1…`` in file order, no formation edges.

Across team goal legs the planned horizon is ``total_time`` per leg when it
is None (distance / nominal speed); an explicit ``total_time`` is the whole
sequence's and is split over the legs in proportion to the formation
centre's straight-line travel.

**Layers.**  A formation whose slots coincide across vehicle classes
(``ch3_six_agents``: each 2WMR under a quadrotor) is planned as one
sub-formation per class — ground robots (burger, waffle) and quadrotors —
each with its own leaders, E-CARGO assignment and problem per leg, planned
independently in the same time window (quadrotors fly above the ground
robots; both avoid the full-height obstacles).  Otherwise there is one layer.
Quadrotors are planned in the plane (x, y).  Agents that are not formation
members (``ch6_hetero``'s quadrotor, which tracks the ground team's centre)
are not planned.

**Followers' derived pieces.**  An agent that leads in some leg gets a
trajectory over the whole sequence: planned in the legs it leads, and in the
legs it follows **derived** from that leg's leaders of its layer:
``p_f(t) = mean_l(p_l(t) − R(θ(t)) δ_l) + R(θ(t)) δ_f`` (velocity
accordingly), at the leaders' support times.  Derived pieces are not checked
by the planner; their smallest clearance is reported per leg.

**Formation sets** (SPEC §6): with a formation ``set`` every leg's problem
gets ``PlanProblem.formation_set``: one :class:`planner.FormationMember`
(name, ``min_width``, edges) per member, widest first, with edges between the
same leader pairs as ``problem.formation`` and ``δ`` from that member's
offsets of the leaders' slots (rotated like the main formation).  The planner
core decides δ_ab(t) along the route.

A leg's input errors (a goal slot in collision, …) raise the planner's
errors; solver outcomes are statuses (``NO_PATH`` when the route planner
proves an agent cannot reach its goal).  The document format is in
``docs/trajectory.md``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from planner import (FormationEdge, FormationMember, PlanAgent, PlannerParams, PlanProblem, PlanResult, Trajectory,
                     horizon)
from planner.errors import InvalidProblemError
from planner.sequence import LegResult, SequenceResult, plan_sequence

from . import errors as E
from .compose import control_period_s, planner_options, planner_where, refine_params, sim_t_max

__all__ = ["PlanSetup", "LegSetup", "PlanOutcome", "world_sdf", "set_sdf_cache_bytes", "sdf_cache_bytes", "build_problem", "plan_scenario", "trajectory_document",
           "assign_roles_hook", "select_leader_slots", "formation_comparison", "derive_follower", "display_problem",
           "REFERENCE_STEP_S"]

REFERENCE_STEP_S = 10.0
"""[s] default spacing of the waypoints sampled along a reference (one leg per interval)."""
REFERENCE_DT_S = 0.5
"""[s] largest support-state spacing of a reference leg when n_support is not set explicitly."""
REFERENCE_MIN_SUPPORT = 10
"""[-] fewest support states of a reference leg when n_support is not set explicitly."""
GOAL_CUT_M = 0.5
"""[m] a reference that comes this close to the last team goal is cut there."""
_HEADING_GRID_S = 0.05
"""[s] grid on which the reference heading θ(t) is tabulated (and the horizon cuts are searched)."""
GROUND_TYPES = ("burger", "waffle")


@dataclass(frozen=True, kw_only=True)
class LegSetup:
    """One leg: its problem(s) (one per layer) and what the document says about it."""

    index: int
    kind: str
    """"goal" (team goal), "reference" (waypoint interval of the reference), "point" (point reference),
    "agent_goals" (agents' own goals)."""
    problems: tuple
    """:class:`PlanProblem` per layer (starts are the nominal ones; plan_sequence chains the real ones)."""
    leaders: tuple
    """planned agent ids in role order (L1 first)."""
    roles: dict
    """agent id -> role in this leg (formation members; planned agents for agent goals)."""
    goal: np.ndarray | None = None
    """[m] formation-centre target at the leg's end (team goal, reference point); None for agent goals."""
    t_ref: tuple | None = None
    """[s] (t_start, t_end) of the leg on the reference's clock (reference legs)."""
    rotation: float = 0.0
    """[rad] formation rotation used for the leg's edges (reference legs that rotate with the reference)."""

    @property
    def problem(self) -> PlanProblem:
        return self.problems[0]

    @property
    def formation(self) -> tuple:
        return tuple(e for p in self.problems for e in p.formation)

    @property
    def waypoints(self) -> dict:
        """agent id -> [m] goal position of each planned agent at the leg's end."""
        return {a.id: a.goal for p in self.problems for a in p.agents}


class _Rotation:
    """θ(t) [rad] and θ'(t) [rad/s] of the formation (0 unless it rotates with the reference)."""

    def __init__(self, ref=None, t_end: float = 0.0):
        self.ts = None
        if ref is None or not t_end > 0:
            return
        from controllers.reference import sample_reference

        n = max(2, int(math.ceil(t_end / _HEADING_GRID_S)) + 1)
        ts = np.linspace(0.0, t_end, n)
        _, V, A, _ = sample_reference(ref, ts)
        sp2 = (V ** 2).sum(axis=1)
        moving = sp2 > 1e-18
        h = np.arctan2(V[:, 1], V[:, 0])
        if not moving.any():
            return
        first = int(np.argmax(moving))
        for k in range(len(h)):  # hold the last heading where the reference is at rest
            if not moving[k]:
                h[k] = h[k - 1] if k > first else h[first]
        h = np.unwrap(h)
        self.ts = ts
        self.theta = h - h[0]
        self.rate = np.where(moving, (V[:, 0] * A[:, 1] - V[:, 1] * A[:, 0]) / np.where(moving, sp2, 1.0), 0.0)

    def __call__(self, t):
        if self.ts is None:
            z = np.zeros_like(np.asarray(t, dtype=float))
            return z, z
        return np.interp(t, self.ts, self.theta), np.interp(t, self.ts, self.rate)


def _rot(theta) -> np.ndarray:
    c, s = math.cos(float(theta)), math.sin(float(theta))
    return np.array([[c, -s], [s, c]])


_J = np.array([[0.0, -1.0], [1.0, 0.0]])


@dataclass(frozen=True, kw_only=True)
class PlanSetup:
    scenario: object
    problem: PlanProblem
    """the first leg's (first layer's) problem — the whole plan for a one-leg, one-layer scenario."""
    roles: dict
    """agent id -> role (L1, L2, …, F1, …) for the whole team at the start (leg 0)."""
    leaders: tuple
    """leg 0's planned agent ids in role order (L1 first)."""
    slot_of: dict
    """agent id -> formation slot (offset name) it was assigned (fixed for every leg)."""
    offsets: dict
    """agent id -> its slot's nominal offset (dx, dy) [m]."""
    goal: np.ndarray | None
    """[m] the formation centre's final target (last team goal / last reference waypoint; None when agents
    have their own goals)."""
    notes: tuple = ()
    legs: tuple = ()
    """:class:`LegSetup` in order (at least one)."""
    configs: object = None
    """The :class:`server.compose.Composed` it was built from (planner and refinement parts), or None (then the
    scenario's sections are composed where needed, with the same results)."""
    layers: tuple = ()
    """tuples of formation member ids planned together (one layer unless slots coincide across classes)."""
    kind: str = "goal"
    """"goal", "reference", "point" or "agent_goals" (see the module doc)."""
    rotation: object = None
    """θ(t), θ'(t) of the formation (reference legs rotating with the reference; else zero)."""

    @property
    def planned_agents(self) -> tuple:
        """Every agent planned in some leg, leg 0's leaders first, then by first appearance."""
        out = list(self.leaders)
        for leg in self.legs:
            for a in leg.leaders:
                if a not in out:
                    out.append(a)
        return tuple(out)


@dataclass(frozen=True, kw_only=True)
class PlanOutcome:
    setup: PlanSetup
    result: PlanResult
    """the whole sequence as one result (:meth:`planner.sequence.SequenceResult.to_plan_result`)."""
    document: dict
    refined: dict = field(default_factory=dict)
    """agent id -> planner.refine.RefinedTrajectory (when refinement was asked for)."""
    sequence: SequenceResult | None = None
    """per-leg results."""

    def derive(self, agent_id: str, leg: LegResult) -> Trajectory:
        """``agent_id``'s piece in ``leg`` (where it follows), derived as the plan derived it (:func:`derive_follower`):
        the ``derive`` callback of :class:`planner.sequence_replan.SequenceReplanner`."""
        return derive_follower(self.setup, agent_id, leg)


def select_leader_slots(offsets: np.ndarray, centre, goal) -> tuple[np.ndarray, str]:
    """Indices of the leader slots and which rule chose them."""
    try:
        from controllers.formation import select_leaders
    except ImportError:  # pragma: no cover - controllers is part of tvf
        select_leaders = None
    if select_leaders is not None:
        idx = np.asarray(select_leaders(offsets, np.asarray(centre, float), np.asarray(goal, float)), dtype=int)
        if idx.size:
            return np.sort(idx), "controllers.formation.select_leaders"
    g = np.asarray(goal, float) - np.asarray(centre, float)
    n = np.linalg.norm(g)
    ghat = g / n if n > 0 else np.array([1.0, 0.0])
    score = offsets @ ghat
    order = np.lexsort((np.arange(len(score)), -np.round(score, 9)))
    return np.sort(order[: min(2, len(order))]), "rank by δ·ĝ (fallback)"


def assign_roles_hook(agent_ids, positions, types, health, slot_ids, slot_positions) -> tuple[dict, str]:
    """agent id -> slot id by E-CARGO GRA (planner.roles), else the identity when slots are named by agents."""
    try:
        from planner.roles import assign_slots
    except ImportError:
        assign_slots = None
    if assign_slots is not None:
        m = assign_slots(agent_ids, positions, types, health, slot_ids, slot_positions, [None] * len(slot_ids),
                         [1] * len(slot_ids))
        return dict(m), "planner.roles.assign_slots (E-CARGO GRA)"
    if set(slot_ids) <= set(agent_ids):
        return {s: s for s in slot_ids}, "identity (planner.roles not available)"
    return {a: s for a, s in zip(agent_ids, slot_ids)}, "file order (planner.roles not available)"


_SDF_CACHE: "OrderedDict[tuple, object]" = OrderedDict()
_SDF_CACHE_BYTES = 128 << 20
"""[B] total size of the SDF values the memo keeps (oldest used evicted first); :func:`set_sdf_cache_bytes`."""
_SDF_LOCK = threading.Lock()


def set_sdf_cache_bytes(n: int) -> None:
    """Bound the SDF memo of :func:`world_sdf` to ``n`` bytes of field values (0 disables it); evicts at once."""
    global _SDF_CACHE_BYTES
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"SDF cache size must be a non-negative number of bytes, got {n!r}")
    with _SDF_LOCK:
        _SDF_CACHE_BYTES = n
        _evict_locked()


def sdf_cache_bytes() -> int:
    """[B] field values the SDF memo holds now."""
    with _SDF_LOCK:
        return sum(_nbytes(v) for v in _SDF_CACHE.values())


def _nbytes(sdf) -> int:
    return int(getattr(getattr(sdf, "values", None), "nbytes", 0))


def _evict_locked() -> None:
    total = sum(_nbytes(v) for v in _SDF_CACHE.values())
    while _SDF_CACHE and total > _SDF_CACHE_BYTES:
        _, old = _SDF_CACHE.popitem(last=False)
        total -= _nbytes(old)


def _world_key(world, resolution: float) -> tuple:
    """A key equal for equal worlds (bounds, primitives, grid cells) at the same resolution."""
    prims = json.dumps([p.to_dict() for p in world.primitives], sort_keys=True)
    grid = None
    if world.grid is not None:
        g = world.grid
        grid = (g.shape, float(g.resolution), tuple(g.origin), hashlib.sha1(g.data.tobytes()).hexdigest())
    return (tuple(world.bounds), prims, grid, float(resolution))


def world_sdf(world, resolution: float, *, check=None):
    """The world's SDF at ``resolution``, memoised across requests for equal worlds (least recently used
    evicted first once the fields' values exceed :func:`set_sdf_cache_bytes`, 128 MiB by default; a field
    larger than that is not kept).

    A service that parses the same bundled scenario on every request would otherwise rebuild the
    same field each time (~40 ms for ch5_gp_case1).  SDFs are immutable, so sharing them is safe.
    ``check``: passed to :meth:`maps.world.World.sdf` (run between build blocks; may raise to abort).
    """
    key = _world_key(world, resolution)
    with _SDF_LOCK:
        hit = _SDF_CACHE.get(key)
        if hit is not None:
            _SDF_CACHE.move_to_end(key)
            return hit
    sdf = world.sdf(resolution, check=check)
    with _SDF_LOCK:
        if _nbytes(sdf) <= _SDF_CACHE_BYTES:
            _SDF_CACHE[key] = sdf
            _SDF_CACHE.move_to_end(key)
            _evict_locked()
    return sdf


# --------------------------------------------------------------------------- building
def _layers_of(sc, members: list) -> list:
    """Member ids grouped into layers (module doc)."""
    offs = np.array([sc.formation.offsets[m] for m in members], dtype=float).reshape(-1, 2)

    def distinct(ix):
        if len(ix) < 2:
            return True
        P = offs[ix]
        d = np.hypot(*(P[:, None, :] - P[None, :, :]).transpose(2, 0, 1))
        d[np.diag_indices(len(ix))] = np.inf
        return float(d.min()) > 1e-6

    if distinct(list(range(len(members)))):
        return [list(members)]
    spec = {a.id: a for a in sc.agents}
    ground = [i for i, m in enumerate(members) if spec[m].type in GROUND_TYPES]
    air = [i for i, m in enumerate(members) if spec[m].type not in GROUND_TYPES]
    layers = [ix for ix in (ground, air) if ix]
    for ix in layers:
        if not distinct(ix):
            raise InvalidProblemError(f"scenario {sc.name!r}: formation slots of {[members[i] for i in ix]} coincide; "
                                      f"give every agent of one vehicle class its own offset")
    return [[members[i] for i in ix] for ix in layers]


def _select(offs: np.ndarray, centre, goal) -> tuple[np.ndarray, str]:
    centre = np.asarray(centre, dtype=float)
    goal = np.asarray(goal, dtype=float)
    if float(np.hypot(*(goal - centre))) < 1e-9:
        goal = centre + np.array([1.0, 0.0])
    return select_leader_slots(offs, centre, goal)


def _explicit(name: str, sc, overrides) -> bool:
    return name in planner_options(sc, overrides)


class _Builder:
    """Shared pieces of one scenario's legs."""

    def __init__(self, sc, prm: PlannerParams, sdf, notes: list):
        self.sc, self.prm, self.sdf, self.notes = sc, prm, sdf, notes
        self.spec = {a.id: a for a in sc.agents}

    def agent(self, aid, start, goal, start_velocity=None, goal_velocity=None) -> PlanAgent:
        a = self.spec[aid]
        return PlanAgent(id=aid, start=np.asarray(start, float)[:2], goal=np.asarray(goal, float)[:2], radius=a.radius,
                         v_max=a.v_max, start_velocity=start_velocity, goal_velocity=goal_velocity)

    def clearance_ok(self, aid, p, margin: float = 0.0) -> bool:
        """On the map and body clearance > margin [m]."""
        p = np.asarray(p, dtype=float).reshape(1, 2)
        if not bool(self.sdf.contains(p)[0]):
            return False
        return float(self.sdf.distance(p)[0]) - self.spec[aid].radius > margin


def _roles_for(layers_slots: list, lead_slots: list, agent_of: dict) -> tuple[dict, tuple]:
    """roles (agent -> L*/F*) and leaders in role order for per-layer leader slot lists."""
    roles, leaders, li, fi = {}, [], 0, 0
    for slots, lead in zip(layers_slots, lead_slots):
        for s in lead:
            li += 1
            roles[agent_of[s]] = f"L{li}"
            leaders.append(agent_of[s])
    for slots, lead in zip(layers_slots, lead_slots):
        for s in slots:
            if s not in lead and s in agent_of:
                fi += 1
                roles[agent_of[s]] = f"F{fi}"
    return roles, tuple(leaders)


def _edges(leaders, off_fn) -> tuple:
    return tuple(FormationEdge(a=leaders[i], b=leaders[i + 1], delta=off_fn(leaders[i]) - off_fn(leaders[i + 1]))
                 for i in range(len(leaders) - 1))


def _formation_set(sc, leaders, slot_of, R) -> tuple:
    """FormationMember per set member (widest first) for the leader pairs; () without a set or a pair."""
    if not sc.formation_set or len(leaders) < 2:
        return ()
    return tuple(FormationMember(name=m.name, min_width=m.min_width,
                                 edges=_edges(leaders, lambda a, m=m: R @ np.asarray(m.offsets[slot_of[a]], float)))
                 for m in sc.formation_set)


def _agent_goal_setup(sc, prm, sdf, notes) -> PlanSetup:
    planned = [a for a in sc.agents if len(a.goals)]
    if not planned:
        raise InvalidProblemError(f"scenario {sc.name!r} has no formation, no reference and no agent goals: "
                                  f"nothing to plan")
    b = _Builder(sc, prm, sdf, notes)
    roles = {a.id: f"L{i + 1}" for i, a in enumerate(planned)}
    leaders = tuple(roles)
    n_legs = max(len(a.goals) for a in planned)
    seq = {a.id: [np.asarray(a.start[:2], float)] + [np.asarray(g, float) for g in a.goals] for a in planned}
    for a in planned:  # shorter sequences stay at their last goal
        seq[a.id] += [seq[a.id][-1]] * (n_legs + 1 - len(seq[a.id]))
    times = _split_total_time(prm, [max(float(np.hypot(*(seq[a][k + 1] - seq[a][k]))) for a in leaders)
                                    for k in range(n_legs)])
    legs = []
    for k in range(n_legs):
        p = prm if times is None else dataclasses.replace(prm, total_time=times[k])
        agents = tuple(b.agent(a, seq[a][k], seq[a][k + 1]) for a in leaders)
        legs.append(LegSetup(index=k, kind="agent_goals", problems=(PlanProblem(sdf=sdf, agents=agents, params=p),),
                             leaders=leaders, roles=dict(roles)))
    notes.insert(0, "no formation: every agent with goals planned on its own" +
                 (f", {n_legs} goals in sequence (agents with fewer stay at their last goal)" if n_legs > 1 else ""))
    return PlanSetup(scenario=sc, problem=legs[0].problem, roles=roles, leaders=leaders, slot_of={}, offsets={},
                     goal=None, notes=tuple(notes), legs=tuple(legs), layers=(leaders,), kind="agent_goals",
                     rotation=_Rotation())


def _split_total_time(prm, lengths) -> list | None:
    """An explicit total_time split over the legs in proportion to their lengths (None: derive per leg)."""
    if prm.total_time is None:
        return None
    n = len(lengths)
    if n == 1:
        return [prm.total_time]
    L = np.maximum(np.asarray(lengths, dtype=float), 0.0)
    w = L / L.sum() if L.sum() > 0 else np.full(n, 1.0 / n)
    w = np.maximum(w, 1e-3)
    w = w / w.sum()
    return [float(prm.total_time * x) for x in w]


def build_problem(scenario, *, use_formation: bool = True, overrides: dict | None = None,
                  reference_step_s: float = REFERENCE_STEP_S, check=None, configs=None) -> PlanSetup:
    """The :class:`PlanSetup` for a scenario: every leg's problem(s) (see the module doc).  ``check``: run
    between the SDF build's blocks (:func:`world_sdf`); it may raise to abort (deadline, cancel flag).
    ``configs``: the scenario's :class:`server.compose.Composed` with its ``planner`` part (built with the same
    ``overrides``), kept on the setup for the refinement; None composes the planner's parameters here."""
    setup = _build_problem(scenario, use_formation=use_formation, overrides=overrides,
                           reference_step_s=reference_step_s, check=check, configs=configs)
    return setup if configs is None else dataclasses.replace(setup, configs=configs)


def _build_problem(scenario, *, use_formation, overrides, reference_step_s, check, configs) -> PlanSetup:
    sc = scenario
    if configs is not None and getattr(configs, "planner", None) is not None:
        prm = configs.planner
    else:
        prm = PlannerParams.from_dict(planner_options(sc, overrides), where=planner_where(sc, overrides))
    if not use_formation:
        prm = dataclasses.replace(prm, use_formation=False)
    if not (isinstance(reference_step_s, (int, float)) and math.isfinite(reference_step_s) and reference_step_s > 0):
        raise InvalidProblemError(f"reference_step_s must be a positive number of seconds, got {reference_step_s!r}")
    sdf = world_sdf(sc.map_world, sc.resolution, check=check)  # the planner's map: no unmapped obstacles
    notes: list = []
    if sc.formation is None:
        if sc.reference is not None:
            notes.append("the reference is not used: the scenario has no formation to follow it")
        return _agent_goal_setup(sc, prm, sdf, notes)
    if sc.reference is None and not sc.goals:
        raise InvalidProblemError(f"scenario {sc.name!r} has a formation but neither team goals nor a reference "
                                  f"to plan towards")
    if any(len(a.goals) for a in sc.agents):
        notes.append("agents' own goals are not planned: the formation's team goals / reference are")
    members = list(sc.formation.offsets)
    non_members = [a for a in sc.ids if a not in sc.formation.offsets]
    if non_members:
        notes.append(f"not formation members, not planned: {', '.join(non_members)} (they track the members' centre)")
    b = _Builder(sc, prm, sdf, notes)
    spec = b.spec
    nominal = {s: np.asarray(sc.formation.offsets[s], dtype=float) for s in members}
    layers = _layers_of(sc, members)
    if len(layers) > 1:
        notes.append("layers: " + " | ".join(",".join(ly) for ly in layers) +
                     " (formation slots coincide across vehicle classes: one sub-formation per class, planned "
                     "independently)")
    starts = np.array([spec[m].start[:2] for m in members], dtype=float)
    c0 = (starts - np.array([nominal[m] for m in members])).mean(axis=0)
    # E-CARGO slot assignment, once (per layer), from the start positions against the slots c0 + δ
    slot_of, hows = {}, set()
    for ly in layers:
        offs = np.array([nominal[s] for s in ly])
        m, how = assign_roles_hook(list(ly), np.array([spec[a].start[:2] for a in ly]), [spec[a].type for a in ly],
                                   [spec[a].health for a in ly], list(ly), c0 + offs)
        slot_of.update(m)
        hows.add(how)
    agent_of = {s: a for a, s in slot_of.items()}
    off_of = {a: nominal[s] for a, s in slot_of.items()}
    rot_on = bool(sc.section("formation").get("rotate_with_reference", False))

    def lead_slots_for(centre, goal):
        out, rules = [], set()
        for ly in layers:
            idx, rule = _select(np.array([nominal[s] for s in ly]), centre, goal)
            missing = [ly[i] for i in idx if ly[i] not in agent_of]
            if missing:
                raise InvalidProblemError(f"leader slot(s) {missing} got no agent; the team is too small for the formation")
            out.append([ly[i] for i in sorted(idx)])
            rules.add(rule)
        return out, rules

    def problems_for(leaders, start_of, goal_of, p, R, sv_of=None, gv_of=None):
        probs = []
        for ly in layers:
            lead = [a for a in leaders if slot_of.get(a) in ly]
            if not lead:
                continue
            agents = tuple(b.agent(a, start_of(a), goal_of(a), None if sv_of is None else sv_of(a),
                                   None if gv_of is None else gv_of(a)) for a in lead)
            edges = _edges(lead, lambda a: R @ off_of[a])
            probs.append(PlanProblem(sdf=sdf, agents=agents, formation=edges, params=p,
                                     formation_set=_formation_set(sc, lead, slot_of, R)))
        if len(probs) > 1 and p.total_time is None:  # independent layers share one time window
            T = max(horizon(q)[0] for q in probs)
            probs = [dataclasses.replace(q, params=dataclasses.replace(q.params, total_time=T)) for q in probs]
        return tuple(probs)

    legs, rules_all = [], set()
    rotation = _Rotation()
    if sc.reference is None:
        kind = "goal"
        goals = [np.asarray(g, dtype=float) for g in sc.goals]
        centres = [c0] + goals
        times = _split_total_time(prm, [float(np.hypot(*(centres[k + 1] - centres[k]))) for k in range(len(goals))])
        for k, g in enumerate(goals):
            lead_slots, rules = lead_slots_for(centres[k], g)
            rules_all |= rules
            roles, leaders = _roles_for(layers, lead_slots, agent_of)
            p = prm if times is None else dataclasses.replace(prm, total_time=times[k])
            prev = centres[k]
            probs = problems_for(leaders, (lambda a: spec[a].start[:2]) if k == 0 else (lambda a, c=prev: c + off_of[a]),
                                 lambda a, g=g: g + off_of[a], p, np.eye(2))
            legs.append(LegSetup(index=k, kind="goal", problems=probs, leaders=leaders, roles=roles, goal=g))
        final_goal = goals[-1]
        if len(goals) > 1:
            notes.append(f"{len(goals)} team goals planned in sequence: leaders re-selected at every goal, "
                         f"slot assignment kept from the first leg")
    else:
        from controllers.reference import reference_from_dict

        ref = reference_from_dict(dict(sc.reference))
        kind, legs, final_goal, rotation, rules_all = _reference_legs(
            sc, ref, prm, b, layers, nominal, agent_of, slot_of, off_of, c0, rot_on, lead_slots_for, problems_for,
            overrides, reference_step_s, notes)
    notes.append("leaders: " + " / ".join(sorted(rules_all)))
    notes.append("roles: " + " / ".join(sorted(hows)))
    if sc.formation_set and not any(p.formation_set for leg in legs for p in leg.problems):
        notes.append("formation set not passed to the planner: fewer than two leaders per layer")
    first = legs[0]
    return PlanSetup(scenario=sc, problem=first.problem, roles=dict(first.roles), leaders=first.leaders,
                     slot_of=dict(slot_of), offsets=dict(off_of), goal=final_goal, notes=tuple(notes), legs=tuple(legs),
                     layers=tuple(tuple(ly) for ly in layers), kind=kind, rotation=rotation)


def _reference_legs(sc, ref, prm, b, layers, nominal, agent_of, slot_of, off_of, c0, rot_on, lead_slots_for,
                    problems_for, overrides, step, notes):
    from controllers.reference import reference_duration, sample_reference

    spec = b.spec
    typ = sc.reference["type"]
    t_max = sim_t_max(sc)
    T = min(t_max, reference_duration(ref))
    P0 = sample_reference(ref, np.array([0.0]))[0][0]
    if typ == "point" or not T > 0:
        # consensus at the virtual leader: one leg to the VL + offsets
        lead_slots, rules = lead_slots_for(c0, P0)
        roles, leaders = _roles_for(layers, lead_slots, agent_of)
        probs = problems_for(leaders, lambda a: spec[a].start[:2], lambda a: P0 + off_of[a], prm, np.eye(2))
        notes.append(f"point reference: one leg to the virtual leader {P0.round(3).tolist()} + slot offsets")
        return "point", [LegSetup(index=0, kind="point", problems=probs, leaders=leaders, roles=roles, goal=P0)], P0, \
            _Rotation(), rules
    # horizon cuts
    n = max(2, int(math.ceil(T / _HEADING_GRID_S)) + 1)
    ts = np.linspace(0.0, T, n)
    P = sample_reference(ref, ts)[0]
    inside = b.sdf.contains(P)
    if not inside.all():
        i = int(np.argmin(inside))
        if i == 0:
            raise InvalidProblemError(f"scenario {sc.name!r}: the reference starts off the map at {P[0].tolist()}")
        T = float(ts[i - 1])
        notes.append(f"reference leaves the map at t = {ts[i]:.2f} s: horizon cut there")
    if sc.goals:
        g = np.asarray(sc.goals[-1], dtype=float)
        keep = ts <= T + 1e-12
        d = np.hypot(*(P[keep] - g).T)
        i = int(np.argmin(d))
        if d[i] <= GOAL_CUT_M and ts[i] > 0:
            T = float(ts[i])
            notes.append(f"reference horizon cut at its closest approach to the last team goal (t = {T:.2f} s, "
                         f"{d[i]:.3f} m away)")
    if T <= 0:
        raise InvalidProblemError(f"scenario {sc.name!r}: the reference has no usable horizon")
    # waypoint times
    k = int(math.floor(T / step + 1e-9))
    tw = [i * step for i in range(k + 1)]
    if T - tw[-1] > 0.25 * step or len(tw) == 1:
        tw.append(T)
    else:
        tw[-1] = T
    if typ == "waypoints":
        pts = np.asarray(ref.points, dtype=float)
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        corners = cum[1:-1] / ref.speed if not getattr(ref, "loop", False) else np.concatenate(
            [cum[1:] / ref.speed + m * cum[-1] / ref.speed for m in range(int(T * ref.speed / cum[-1]) + 1)])
        corners = [float(c) for c in corners if 0 < c < T]
        tw = sorted(set([t for t in tw if all(abs(t - c) > 0.25 * step for c in corners) or t in (0.0, T)] + corners))
    tw = np.array(tw, dtype=float)
    rotation = _Rotation(ref, T) if rot_on else _Rotation()
    eps = 1e-6
    Pw = sample_reference(ref, tw)[0]
    Vw = 0.5 * (sample_reference(ref, np.maximum(tw - eps, 0.0))[1] + sample_reference(ref, tw + eps)[1])
    th, thd = rotation(tw)
    # leaders: selected once, as the supervisor does in reference mode
    sel_goal = np.asarray(sc.goals[0], dtype=float) if sc.goals else None
    if sel_goal is None:
        v0 = sample_reference(ref, np.array([0.0]))[1][0]
        sp = float(np.hypot(*v0))
        sel_goal = Pw[0] + (v0 / sp if sp > 1e-9 else np.array([1.0, 0.0]))
    lead_slots, rules = lead_slots_for(Pw[0], sel_goal)
    roles, leaders = _roles_for(layers, lead_slots, agent_of)

    def slot(a, i):
        R = _rot(th[i])
        return Pw[i] + R @ off_of[a], Vw[i] + thd[i] * (_J @ (R @ off_of[a]))

    keep = [0]
    dropped = []
    for i in range(1, len(tw)):
        if all(b.clearance_ok(a, slot(a, i)[0], prm.epsilon) for a in leaders):
            keep.append(i)
        else:
            dropped.append(float(tw[i]))
    if len(keep) < 2:
        raise InvalidProblemError(f"scenario {sc.name!r}: no waypoint along the reference has every leader slot free "
                                  f"(leaders {list(leaders)})")
    if dropped:
        notes.append(f"reference waypoints dropped (a leader slot off the map or within ε = {prm.epsilon:g} m of an "
                     f"obstacle): t = "
                     f"{', '.join(f'{t:.1f}' for t in dropped)} s")
    if _explicit("total_time", sc, overrides):
        notes.append("total_time is ignored for reference legs (the reference's clock times them)")
    explicit_n = _explicit("n_support", sc, overrides)
    # the reference's clock times the legs: no uniform time stretching by the planner (its soft speed limit stays)
    keep_clock = {}
    if "time_scaling" in {f.name for f in dataclasses.fields(PlannerParams)} and not _explicit("time_scaling", sc, overrides):
        keep_clock = {"time_scaling": False}
    legs = []
    last = keep[-1]
    for j in range(len(keep) - 1):
        i0, i1 = keep[j], keep[j + 1]
        T_leg = float(tw[i1] - tw[i0])
        ns = prm.n_support if explicit_n else max(REFERENCE_MIN_SUPPORT, min(prm.n_support,
                                                                             int(math.ceil(T_leg / REFERENCE_DT_S)) + 1))
        p = dataclasses.replace(prm, total_time=T_leg, n_support=ns, **keep_clock)
        tm = 0.5 * (tw[i0] + tw[i1])
        thm = float(rotation(tm)[0])
        probs = problems_for(
            leaders,
            (lambda a: spec[a].start[:2]) if j == 0 else (lambda a, i=i0: slot(a, i)[0]),
            lambda a, i=i1: slot(a, i)[0], p, _rot(thm),
            sv_of=(lambda a: None) if j == 0 else (lambda a, i=i0: slot(a, i)[1]),
            gv_of=(lambda a: None) if i1 == last else (lambda a, i=i1: slot(a, i)[1]))
        legs.append(LegSetup(index=j, kind="reference", problems=probs, leaders=leaders, roles=dict(roles),
                             goal=np.array(Pw[i1]), t_ref=(float(tw[i0]), float(tw[i1])), rotation=thm))
    notes.append(f"{typ} reference sampled into {len(legs)} legs over {float(tw[last]):.1f} s (waypoints every "
                 f"{step:g} s{', offsets rotating with the reference' if rot_on else ''}); the plan starts at the "
                 f"agents' starts at rest and ends at rest")
    return "reference", legs, np.array(Pw[last]), rotation, rules


# --------------------------------------------------------------------------- derived followers
def _states_at(tr: Trajectory, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``tr``'s positions and velocities at ``times``: its support states when those are its support times (what
    sampling there gives, exactly), else sampled once."""
    if len(tr.times) == len(times) and np.array_equal(tr.times, times):
        return tr.positions, tr.velocities
    p, v, _ = tr.sample(times)
    return p, v


def derive_follower(setup: PlanSetup, agent_id: str, leg: LegResult) -> Trajectory:
    """``agent_id``'s piece in ``leg`` (where it follows) from that leg's leaders of its layer (module doc)."""
    layer = next((ly for ly in setup.layers if setup.slot_of.get(agent_id) in ly), None)
    trajs = leg.result.trajectories
    lead = [a for a in trajs if layer is not None and setup.slot_of.get(a) in layer]
    if not lead:
        raise InvalidProblemError(f"agent {agent_id!r} has no leader of its layer in leg {leg.index} to follow")
    times = np.asarray(trajs[lead[0]].times)
    at = [_states_at(trajs[a], times) for a in lead]
    P = np.mean([p for p, _ in at], axis=0)
    V = np.mean([v for _, v in at], axis=0)
    d = setup.offsets[agent_id] - np.mean([setup.offsets[a] for a in lead], axis=0)
    th, thd = setup.rotation(times) if setup.rotation is not None else (np.zeros_like(times), np.zeros_like(times))
    c, s = np.cos(th), np.sin(th)
    Rd = np.stack([c * d[0] - s * d[1], s * d[0] + c * d[1]], axis=1)
    pos = P[:, :2] + Rd
    vel = V[:, :2] + thd[:, None] * np.stack([-Rd[:, 1], Rd[:, 0]], axis=1)
    return Trajectory(agent_id=agent_id, times=times, states=np.hstack([pos, vel]), role=setup.roles.get(agent_id))


def _derived_clearance(setup: PlanSetup, tr: Trajectory) -> float:
    spec = {a.id: a for a in setup.scenario.agents}
    _, p = tr.dense_positions(10)
    return float((setup.problem.sdf.distance(p[:, :2]) - spec[tr.agent_id].radius).min())


def display_problem(setup: PlanSetup, result: PlanResult) -> PlanProblem:
    """A problem holding every agent of ``result`` (start = trajectory start, goal = its end) and leg 0's
    formation edges, for plots of a whole sequence (:func:`planner.plots.plot_plan`)."""
    if len(setup.legs) <= 1 and len(setup.problem.agents) == len(result.trajectories):
        return setup.problem
    spec = {a.id: a for a in setup.scenario.agents}
    agents = tuple(PlanAgent(id=a, start=tr.positions[0, :2], goal=tr.positions[-1, :2], radius=spec[a].radius)
                   for a, tr in result.trajectories.items())
    ids = set(result.trajectories)
    edges = tuple(e for e in setup.legs[0].formation if e.a in ids and e.b in ids)
    return PlanProblem(sdf=setup.problem.sdf, agents=agents, formation=edges, params=setup.problem.params)


# --------------------------------------------------------------------------- planning and the document
def _refine_leaders(setup: PlanSetup, result: PlanResult, progress=None) -> tuple[dict, list]:
    """CasADi refinement of every ground agent's trajectory from its start heading (SPEC §7.4), for the trackers:
    nodes on the trackers' control period (the scenario's ``sim.dt``, default 0.02 s: each (v, ω) is held for
    whole control steps, ``RefineParams.control_period_s``) and no reversing unless the scenario's TSMC allows it
    (``controller.allow_reverse``; the heading-aware TSMC follows θ_d and clamps v ≥ 0 otherwise).
    ``progress(agent, k, n)`` is called before the k-th (0-based) of the n agents is refined."""
    from planner.refine import refine

    spec = {a.id: a for a in setup.scenario.agents}
    cfg = setup.configs
    period = cfg.control_period_s if cfg is not None else control_period_s(setup.scenario)
    out, notes = {}, []
    for k, aid in enumerate(result.trajectories):
        a = spec[aid]
        if progress is not None:
            progress(aid, k, len(result.trajectories))
        if not a.is_ground:
            notes.append(f"{aid}: not a ground robot, not refined")
            continue
        prm = (cfg.refine[aid] if cfg is not None and cfg.refine and aid in cfg.refine
               else refine_params(setup.scenario, a, period=period))
        out[aid] = refine(result.trajectories[aid], theta0=float(a.start[2]), params=prm, sdf=setup.problem.sdf)
    return out, notes


def _refine_nodes(setup: PlanSetup, result: PlanResult) -> int:
    """Refinement nodes ``_refine_leaders`` would make: per ground agent, its horizon over the control period."""
    spec = {a.id: a for a in setup.scenario.agents}
    period = control_period_s(setup.scenario)
    if not (period > 0 and math.isfinite(period)):
        return 1 << 62
    n = 0
    for aid, tr in result.trajectories.items():
        if aid in spec and spec[aid].is_ground:
            t = np.asarray(tr.times, dtype=float)
            span = float(t[-1] - t[0]) if len(t) else 0.0
            n += int(min(span / period, 1e18)) + len(t)
    return n


def _vec(v) -> list | None:
    return None if v is None else [float(x) for x in v]


def _num(x) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def _edge_dict(e) -> dict:
    return {"a": e.a, "b": e.b, "delta": [float(x) for x in e.delta]}


def _support_counts(ls: LegSetup, lr: LegResult | None, r: PlanResult | None):
    """Support states per group as planned (the route planner may use more than asked), else as asked."""
    if lr is not None:
        res = lr.results
    elif r is not None:
        res = (r,)
    else:
        res = ()
    n = [len(next(iter(x.trajectories.values())).times) for x in res if x.trajectories]
    if len(n) != len(ls.problems):
        n = [p.params.n_support for p in ls.problems]
    return n if len(n) > 1 else n[0]


def _legs_document(setup: PlanSetup, sequence: SequenceResult | None, result: PlanResult) -> tuple[list, dict]:
    planned = {leg.index: leg for leg in sequence.legs} if sequence is not None else {}
    out = []
    for ls in setup.legs:
        lr = planned.get(ls.index)
        if sequence is None and len(setup.legs) == 1:
            r, t0, t1 = result, 0.0, float(result.total_time_s)
        elif lr is not None:
            r, t0, t1 = lr.result, lr.t_start, lr.t_end
        else:
            r, t0, t1 = None, None, None
        e = {
            "index": ls.index, "kind": ls.kind, "goal": _vec(ls.goal), "t_start": t0, "t_end": t1,
            "leaders": list(ls.leaders), "roles": dict(ls.roles),
            "status": str(r.status) if r is not None else "NOT_PLANNED",
            "message": r.message if r is not None else "not planned: the sequence stopped before this leg",
            "iterations": r.iterations if r is not None else 0,
            "solve_time_s": r.solve_time_s if r is not None else 0.0,
            "min_clearance_m": _num(r.min_clearance_m) if r is not None else None,
            "min_separation_m": _num(r.min_separation_m) if r is not None else None,
            "n_support": _support_counts(ls, lr, r),
            "waypoints": {a: _vec(g) for a, g in ls.waypoints.items()},
            "edges": [_edge_dict(x) for x in ls.formation],
            "formation_set": [m.name for m in ls.problem.formation_set] or None,
            "planned": list(ls.leaders),
            "derived": sorted(lr.derived) if lr is not None else [],
        }
        if ls.t_ref is not None:
            e["t_reference"] = list(ls.t_ref)
        if ls.rotation:
            e["rotation_rad"] = float(ls.rotation)
        if lr is not None and lr.derived:
            e["derived_min_clearance_m"] = {a: _derived_clearance(setup, tr) for a, tr in lr.derived.items()}
        out.append(e)
    agent_legs = {}
    for a in result.trajectories:
        if sequence is not None:
            agent_legs[a] = {"planned": list(sequence.planned_legs.get(a, ())),
                             "derived": list(sequence.derived_legs.get(a, ()))}
        else:
            agent_legs[a] = {"planned": [ls.index for ls in setup.legs if a in ls.leaders], "derived": []}
    return out, agent_legs


def trajectory_document(setup: PlanSetup, result: PlanResult, refined: dict | None = None,
                        sequence: SequenceResult | None = None) -> dict:
    """The ``tvf.trajectory/1`` document (docs/trajectory.md)."""
    p = setup.problem.params
    agents = {}
    order = [a for a in setup.planned_agents if a in result.trajectories] + \
        [a for a in result.trajectories if a not in setup.planned_agents]
    for aid in order:
        d = result.trajectories[aid].to_dict()
        d["role"] = setup.roles.get(aid, "L?")
        agents[aid] = d
    legs, agent_legs = _legs_document(setup, sequence, result)
    form = setup.scenario.formation
    formation = {
        "name": form.name if form is not None else None,
        "offsets": {a: [float(x) for x in o] for a, o in setup.offsets.items()},
        "edges": [_edge_dict(e) for e in setup.legs[0].formation] if setup.legs else
        [_edge_dict(e) for e in setup.problem.formation],
        "factor": bool(p.use_formation and any(leg.formation for leg in setup.legs)),
    }
    if form is not None and setup.scenario.formation_set:
        formation["set"] = [{"name": m.name, "min_width": float(m.min_width),
                             "offsets": {a: [float(x) for x in m.offsets[s]] for a, s in setup.slot_of.items()}}
                            for m in setup.scenario.formation_set]
    if setup.kind in ("reference", "point"):
        formation["rotate_with_reference"] = bool(setup.scenario.section("formation").get("rotate_with_reference", False))
    if len(setup.layers) > 1:
        formation["layers"] = [list(ly) for ly in setup.layers]
    doc = {
        "schema": "tvf.trajectory/1",
        "scenario": getattr(setup.scenario, "name", None),
        "status": str(result.status),
        "message": result.message,
        "roles": dict(setup.roles),
        "leaders": list(setup.leaders),
        "goal": None if setup.goal is None else [float(x) for x in setup.goal],
        "formation": formation,
        "agents": agents,
        "legs": legs,
        "agent_legs": agent_legs,
        "stats": {
            "iterations": result.iterations,
            "solve_time_s": result.solve_time_s,
            "min_clearance_m": result.min_clearance_m,
            "min_separation_m": None if not np.isfinite(result.min_separation_m) else result.min_separation_m,
            "clearance_by_agent": dict(result.clearance_by_agent),
            "initial_error": result.initial_error,
            "final_error": result.final_error,
            "total_time_s": result.total_time_s,
            "n_support": p.n_support,
            "check_inter": p.check_inter,
            "optimizer": p.optimizer,
            "factor_mode": p.factor_mode,
            "epsilon_m": p.epsilon,
            "n_legs": len(setup.legs),
        },
        "notes": list(setup.notes),
    }
    if setup.kind in ("reference", "point"):
        doc["reference"] = dict({k: (v.tolist() if isinstance(v, np.ndarray) else
                                     [list(map(float, q)) for q in v] if k == "points" else v)
                                 for k, v in setup.scenario.reference.items()})
    if refined:
        doc["refined"] = {aid: {"t": r.t.tolist(), "x": r.x.tolist(), "y": r.y.tolist(), "theta": r.theta.tolist(),
                                "v": r.v.tolist(), "omega": r.omega.tolist(), "status": r.status,
                                "min_clearance_m": r.min_clearance_m, "max_tube_deviation_m": r.max_tube_deviation_m,
                                "solve_time_s": r.solve_time_s} for aid, r in refined.items()}
    return doc


def plan_setup(setup: PlanSetup, *, cancel=None, progress=None, time_budget_s: float | None = None) -> SequenceResult:
    """Plan every leg of ``setup`` (chained, followers derived) with :func:`planner.sequence.plan_sequence`; the
    whole sequence shares ``params.time_budget_s`` (when set), or ``time_budget_s`` when that is smaller."""
    legs = [leg.problems for leg in setup.legs]
    budget = setup.problem.params.time_budget_s
    if time_budget_s is not None:
        budget = time_budget_s if budget is None else min(budget, time_budget_s)
    return plan_sequence(legs, cancel=cancel, progress=progress, time_budget_s=budget,
                         derive=lambda a, leg: derive_follower(setup, a, leg))


MAX_REFINE_NODES = 40_000
"""[-] default bound of the refinement nodes of one plan (ground agents × horizon / control period); ≈ 2.5 kB of
CasADi memory each."""


def plan_scenario(scenario, *, use_formation: bool = True, overrides: dict | None = None, refine: bool = False,
                  cancel=None, progress=None, reference_step_s: float = REFERENCE_STEP_S,
                  refine_progress=None, deadline: float | None = None,
                  max_refine_nodes: int | None = MAX_REFINE_NODES, configs=None) -> PlanOutcome:
    """Build, plan every leg (and optionally refine) a scenario; input problems raise planner/maps errors.
    ``refine_progress(agent, k, n)``: called before each agent's refinement.

    ``deadline`` [``time.monotonic()`` s]: building the world checks it (and ``cancel``) between blocks and raises
    :class:`server.errors.PlanInterruptedError` (PLAN_TIMED_OUT / PLAN_CANCELLED); planning gets the time left as its budget (TIMED_OUT when it runs out); refinement
    is skipped (with a note) when no time is left for it.  ``max_refine_nodes``: refinement of a plan needing
    more nodes is skipped with a note (its memory grows with the nodes).  ``configs``: see :func:`build_problem`
    (``tvf plan`` and the planner service compose once and pass it)."""
    t0 = time.perf_counter()
    check = E.interruption_check(deadline, cancel, "building the world (signed distance field)")
    setup = build_problem(scenario, use_formation=use_formation, overrides=overrides, reference_step_s=reference_step_s,
                          check=check, configs=configs)
    left = None
    if deadline is not None:
        left = deadline - time.monotonic()
        if left <= 0:
            raise E.PlanInterruptedError("TIMED_OUT", "the time budget ran out while building the problem, before "
                                                      "planning")
    seq = plan_setup(setup, cancel=cancel, progress=progress, time_budget_s=left)
    result = seq.to_plan_result()
    if len(setup.legs) == 1:  # one leg: the planner's own result (with the trajectories' roles), unchanged
        result = dataclasses.replace(seq.legs[0].result, trajectories=dict(seq.trajectories)) if seq.legs else result
    refined, notes = ({}, [])
    skip = None
    if refine:
        nodes = _refine_nodes(setup, result)
        if max_refine_nodes is not None and nodes > max_refine_nodes:
            skip = f"refinement skipped: it needs {nodes} nodes, above the limit of {max_refine_nodes}"
        elif deadline is not None and time.monotonic() >= deadline:
            skip = "refinement skipped: the time budget was used up by planning"
        elif cancel is not None:
            from planner.solve import is_cancelled

            if is_cancelled(cancel):
                skip = "refinement skipped: cancelled"
    if skip:
        setup = dataclasses.replace(setup, notes=setup.notes + (skip,))
        result = dataclasses.replace(result, message=f"{result.message}; {skip}" if result.message else skip)
    elif refine:
        refined, notes = _refine_leaders(setup, result, refine_progress)
        if notes:
            setup = dataclasses.replace(setup, notes=setup.notes + tuple(notes))
    doc = trajectory_document(setup, result, refined, sequence=seq)
    doc["stats"]["wall_time_s"] = time.perf_counter() - t0
    return PlanOutcome(setup=setup, result=result, document=doc, refined=refined, sequence=seq)


def formation_comparison(scenario, *, overrides: dict | None = None, plot_path=None):
    """SPEC §7.2 with/without comparison on a scenario: ``(setup, planner.FormationComparison)``.

    Writes the figure (:func:`planner.plots.plot_formation_comparison`) when
    ``plot_path`` is given.  Numbers: ``comparison.table()`` rows or the
    ``metrics_with`` / ``metrics_without`` fields.
    """
    from planner import compare_formation

    setup = build_problem(scenario, use_formation=True, overrides=overrides)
    cmp = compare_formation(setup.problem)
    if plot_path is not None:
        from planner.plots import plot_formation_comparison

        plot_formation_comparison(plot_path, setup.problem, cmp, title=f"{scenario.name}: formation factor on / off")
    return setup, cmp
