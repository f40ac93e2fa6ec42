"""Scenario → GPMP2 plan problem → ``tvf.trajectory/1`` document (the composition the CLI and service share).

The planner core (:mod:`planner`) knows nothing about scenario files; this
module wires a :class:`maps.scenario.Scenario` to it:

1. **Formation centre and goal**: centre = mean of the team's start
   positions, goal = the scenario's first team goal (later goals are not
   planned here; the result's ``notes`` say so).
2. **Leader slots** (SPEC §5.1): :func:`controllers.formation.select_leaders`
   on the formation offsets, the centre and the goal (face rule); if the
   controllers package cannot be used, the fallback ranks slots by
   ``δ_i · ĝ`` and takes the front two.  Leader slots become roles
   ``L1, L2, …`` in the scenario's offset order, the others ``F1, F2, …``.
3. **Role assignment** (SPEC §7.3): :func:`planner.roles.assign_slots`
   (E-CARGO GRA) maps agents to slots from their start positions (slot
   position = centre + offset), types and health.  If ``planner.roles`` is
   unavailable the identity (each agent keeps the slot named after it) is
   used — the hook is :func:`assign_roles_hook`.
4. **Problem**: one :class:`planner.PlanAgent` per leader role (start =
   its agent's start, goal = team goal + its slot offset, the agent's
   radius and v_max), formation edges between consecutive leaders
   ``δ = δ_slot(a) − δ_slot(b)``, parameters from the scenario's
   ``parameters.planner`` section plus overrides.

A scenario without a formation plans every agent that has its own goals
(first goal each), roles ``L1…`` in file order, no formation edges.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from planner import FormationEdge, PlanAgent, PlannerParams, PlanProblem, PlanResult, plan
from planner.errors import InvalidProblemError

__all__ = ["PlanSetup", "PlanOutcome", "world_sdf", "build_problem", "plan_scenario", "trajectory_document", "assign_roles_hook",
           "select_leader_slots", "formation_comparison"]


@dataclass(frozen=True, kw_only=True)
class PlanSetup:
    scenario: object
    problem: PlanProblem
    roles: dict
    """agent id -> role (L1, L2, …, F1, …) for the whole team."""
    leaders: tuple
    """planned agent ids in role order (L1 first)."""
    slot_of: dict
    """agent id -> formation slot (offset name) it was assigned."""
    offsets: dict
    """agent id -> its slot's offset (dx, dy) [m]."""
    goal: np.ndarray | None
    """[m] team goal used (None when agents have their own goals)."""
    notes: tuple = ()


@dataclass(frozen=True, kw_only=True)
class PlanOutcome:
    setup: PlanSetup
    result: PlanResult
    document: dict
    refined: dict = field(default_factory=dict)
    """agent id -> planner.refine.RefinedTrajectory (when refinement was asked for)."""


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
_SDF_CACHE_SIZE = 16
_SDF_LOCK = threading.Lock()


def _world_key(world, resolution: float) -> tuple:
    """A key equal for equal worlds (bounds, primitives, grid cells) at the same resolution."""
    prims = json.dumps([p.to_dict() for p in world.primitives], sort_keys=True)
    grid = None
    if world.grid is not None:
        g = world.grid
        grid = (g.shape, float(g.resolution), tuple(g.origin), hashlib.sha1(g.data.tobytes()).hexdigest())
    return (tuple(world.bounds), prims, grid, float(resolution))


def world_sdf(world, resolution: float):
    """The world's SDF at ``resolution``, memoised (LRU, 16 worlds) across requests for equal worlds.

    A service that parses the same bundled scenario on every request would otherwise rebuild the
    same field each time (~40 ms for ch5_gp_case1).  SDFs are immutable, so sharing them is safe.
    """
    key = _world_key(world, resolution)
    with _SDF_LOCK:
        hit = _SDF_CACHE.get(key)
        if hit is not None:
            _SDF_CACHE.move_to_end(key)
            return hit
    sdf = world.sdf(resolution)
    with _SDF_LOCK:
        _SDF_CACHE[key] = sdf
        while len(_SDF_CACHE) > _SDF_CACHE_SIZE:
            _SDF_CACHE.popitem(last=False)
    return sdf


def build_problem(scenario, *, use_formation: bool = True, overrides: dict | None = None) -> PlanSetup:
    """The :class:`PlanSetup` for a scenario (see the module doc)."""
    sc = scenario
    prm = PlannerParams.from_dict({**sc.section("planner"), **(overrides or {})})
    if not use_formation:
        prm = dataclasses.replace(prm, use_formation=False)
    sdf = world_sdf(sc.world, sc.resolution)
    spec = {a.id: a for a in sc.agents}
    notes = []
    if sc.formation is None:
        planned = [a for a in sc.agents if len(a.goals)]
        if not planned:
            raise InvalidProblemError(f"scenario {sc.name!r} has no formation and no agent goals: nothing to plan")
        roles = {a.id: f"L{i + 1}" for i, a in enumerate(planned)}
        agents = tuple(PlanAgent(id=a.id, start=a.start[:2], goal=a.goals[0], radius=a.radius, v_max=a.v_max)
                       for a in planned)
        problem = PlanProblem(sdf=sdf, agents=agents, params=prm)
        return PlanSetup(scenario=sc, problem=problem, roles=roles, leaders=tuple(roles), slot_of={}, offsets={},
                         goal=None, notes=("no formation: every agent with goals planned on its own",))
    if not sc.goals:
        raise InvalidProblemError(f"scenario {sc.name!r} has a formation but no team goal to plan towards")
    if len(sc.goals) > 1:
        notes.append(f"{len(sc.goals)} team goals: only the first is planned")
    goal = np.asarray(sc.goals[0], dtype=float)
    slot_ids = list(sc.formation.offsets)
    offs = np.array([sc.formation.offsets[s] for s in slot_ids], dtype=float).reshape(-1, 2)
    team = [a for a in sc.agents]
    starts = np.array([a.start[:2] for a in team])
    centre = starts.mean(axis=0)
    lead_idx, rule = select_leader_slots(offs, centre, goal)
    notes.append(f"leaders: {rule}")
    agent_of_slot_rev, how = assign_roles_hook([a.id for a in team], starts, [a.type for a in team],
                                               [a.health for a in team], slot_ids, centre + offs)
    notes.append(f"roles: {how}")
    slot_of = dict(agent_of_slot_rev)   # agent id -> slot id
    agent_of = {s: a for a, s in slot_of.items()}
    roles, lead_slots = {}, [slot_ids[i] for i in lead_idx]
    fi = 0
    for s in slot_ids:
        if s not in agent_of:
            continue
        if s in lead_slots:
            roles[agent_of[s]] = f"L{lead_slots.index(s) + 1}"
        else:
            fi += 1
            roles[agent_of[s]] = f"F{fi}"
    missing = [s for s in lead_slots if s not in agent_of]
    if missing:
        raise InvalidProblemError(f"leader slot(s) {missing} got no agent; the team is too small for the formation")
    leaders = tuple(agent_of[s] for s in lead_slots)
    off_of = {a: np.asarray(sc.formation.offsets[s], dtype=float) for a, s in slot_of.items()}
    agents = tuple(PlanAgent(id=a, start=spec[a].start[:2], goal=goal + off_of[a], radius=spec[a].radius,
                             v_max=spec[a].v_max) for a in leaders)
    edges = tuple(FormationEdge(a=leaders[i], b=leaders[i + 1], delta=off_of[leaders[i]] - off_of[leaders[i + 1]])
                  for i in range(len(leaders) - 1))
    problem = PlanProblem(sdf=sdf, agents=agents, formation=edges, params=prm)
    return PlanSetup(scenario=sc, problem=problem, roles=roles, leaders=leaders, slot_of=slot_of, offsets=off_of,
                     goal=goal, notes=tuple(notes))


def _refine_leaders(setup: PlanSetup, result: PlanResult) -> tuple[dict, list]:
    from planner.refine import RefineParams, refine

    spec = {a.id: a for a in setup.scenario.agents}
    out, notes = {}, []
    for aid in setup.leaders:
        a = spec[aid]
        if not a.is_ground:
            notes.append(f"{aid}: not a ground robot, not refined")
            continue
        preset = a.type if a.type in ("burger", "waffle") else "mixed"
        prm = RefineParams.for_robot(preset, robot_radius=a.radius, v_max=a.v_max, omega_max=a.omega_max)
        out[aid] = refine(result.trajectories[aid], theta0=float(a.start[2]), params=prm, sdf=setup.problem.sdf)
    return out, notes


def trajectory_document(setup: PlanSetup, result: PlanResult, refined: dict | None = None) -> dict:
    """The ``tvf.trajectory/1`` document (docs/trajectory.md)."""
    p = setup.problem.params
    agents = {}
    for aid in setup.leaders:
        d = result.trajectories[aid].to_dict()
        d["role"] = setup.roles[aid]
        agents[aid] = d
    doc = {
        "schema": "tvf.trajectory/1",
        "scenario": getattr(setup.scenario, "name", None),
        "status": str(result.status),
        "message": result.message,
        "roles": dict(setup.roles),
        "leaders": list(setup.leaders),
        "goal": None if setup.goal is None else [float(x) for x in setup.goal],
        "formation": {
            "name": setup.scenario.formation.name if setup.scenario.formation is not None else None,
            "offsets": {a: [float(x) for x in o] for a, o in setup.offsets.items()},
            "edges": [{"a": e.a, "b": e.b, "delta": [float(x) for x in e.delta]} for e in setup.problem.formation],
            "factor": bool(p.use_formation and setup.problem.formation),
        },
        "agents": agents,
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
        },
        "notes": list(setup.notes),
    }
    if refined:
        doc["refined"] = {aid: {"t": r.t.tolist(), "x": r.x.tolist(), "y": r.y.tolist(), "theta": r.theta.tolist(),
                                "v": r.v.tolist(), "omega": r.omega.tolist(), "status": r.status,
                                "min_clearance_m": r.min_clearance_m, "max_tube_deviation_m": r.max_tube_deviation_m,
                                "solve_time_s": r.solve_time_s} for aid, r in refined.items()}
    return doc


def plan_scenario(scenario, *, use_formation: bool = True, overrides: dict | None = None, refine: bool = False,
                  cancel=None, progress=None) -> PlanOutcome:
    """Build, plan (and optionally refine) a scenario; input problems raise planner/maps errors."""
    t0 = time.perf_counter()
    setup = build_problem(scenario, use_formation=use_formation, overrides=overrides)
    result = plan(setup.problem, cancel=cancel, progress=progress)
    refined, notes = ({}, [])
    if refine:
        refined, notes = _refine_leaders(setup, result)
        if notes:
            setup = dataclasses.replace(setup, notes=setup.notes + tuple(notes))
    doc = trajectory_document(setup, result, refined)
    doc["stats"]["wall_time_s"] = time.perf_counter() - t0
    return PlanOutcome(setup=setup, result=result, document=doc, refined=refined)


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
