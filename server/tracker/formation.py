"""Roles → formation slots, the follower topology, and the time-varying formation shape.

Roles and slots
    The planning layer (:mod:`server.planning`) names roles ``L1, L2, …`` after the leader slots chosen by
    :func:`controllers.formation.select_leaders` on the scenario's formation offsets, the start centre and the
    first team goal (slots in offset order), and ``F1, F2, …`` after the remaining slots in offset order.
    The mapping role → slot is therefore a function of the scenario alone: :func:`role_slots` recomputes it,
    so a tracker needs only the roles message (agent → role) to know its offset, and a reassignment
    (:mod:`server.role_manager`) only moves agents between the same named roles.

Topology
    ``topology: auto`` → :func:`controllers.formation.build_topology` over the *occupied* slots (leaders
    pinned to their planned trajectories, each follower receiving from its two nearest earlier-placed
    agents by desired offset).  An explicit scenario mapping ``id: [ids]`` is read as slot → slots (the
    scenario's agent ids name its slots); vacant slots are dropped, and a follower left without a neighbour
    falls back to the automatic rule.  :func:`topology_from` builds the same for any leader set (the leaders of
    one leg of a multi-leg plan, :mod:`server.tracker.team`).

Time-varying shape (:class:`ShapeTransform`)
    The planner plans the leader slots with the formation factor, which lets the leaders compress (through
    a gap) and widen (around an obstacle).  Followers apply the same change to their offsets: with two
    leaders A, B (static offsets δ_A, δ_B, planned positions p_A(t), p_B(t)) a static offset δ is split
    into its lateral part ``lat = (δ − c0)·u0`` along ``u0 = (δ_A − δ_B)/|δ_A − δ_B|`` and its longitudinal
    part ``lon = (δ − c0)·n0`` (``n0`` = u0 turned by −90°, ``c0`` = the leaders' mean offset), and

        δ(t) = c0 + s(t) lat u(t) + lon n(t),   u(t) = (p_A − p_B)/|p_A − p_B|,   s(t) = |p_A − p_B| / |δ_A − δ_B|

    — the lateral spacing scales with the planned leader spacing and the whole shape turns with the leader
    line; the longitudinal spacing is kept.  A slot ``lon`` behind the leaders takes the shape the leaders had
    ``lon / v`` seconds earlier (``delay``), i.e. where they were at that slot's place along the path.  With
    fewer than two usable leaders the offsets are static.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ..compose import sim_t_max

__all__ = ["role_slots", "role_number", "is_leader_role", "topology_for", "topology_from", "travel_direction",
           "ShapeTransform"]


def role_number(role: str) -> tuple[int, int, str]:
    """Sort key: leaders (``L<k>``) first by k, then followers (``F<k>``) by k, then anything else by name."""
    if role and role[0] in "LF" and role[1:].isdigit():
        return (0 if role[0] == "L" else 1, int(role[1:]), role)
    return (2, 0, role)


def is_leader_role(role: str | None) -> bool:
    return bool(role) and role[0] == "L" and role[1:].isdigit()


def _selection(scenario, slot_ids):
    """``(centre, goal)`` the planning layer (:func:`server.planning.build_problem`) selects the leg-0 leader slots
    with: team goals without a reference: the start centre ``c_0 = mean(start_i − δ_i)`` over the formation
    members and the first goal; a point reference: ``c_0`` and the point; another reference: the reference point at
    time 0 and the first team goal, else one metre along the reference's initial velocity.  None: nothing to
    select towards."""
    f = scenario.formation
    ref = scenario.reference
    try:
        starts = np.array([scenario.agent(s).start[:2] for s in slot_ids], dtype=float).reshape(-1, 2)
    except Exception:
        return None
    offs = np.array([f.offsets[s] for s in slot_ids], dtype=float).reshape(-1, 2)
    c0 = (starts - offs).mean(axis=0)
    if ref is None:
        if not scenario.goals:
            return None
        return c0, np.asarray(scenario.goals[0], dtype=float)
    from controllers.reference import reference_duration, reference_from_dict, sample_reference

    r = reference_from_dict(dict(ref))
    P, V, _A, _J = sample_reference(r, np.array([0.0]))
    t_max = sim_t_max(scenario)  # server.compose: the one default (SimConfig.t_max, 100 s)
    if ref.get("type") == "point" or not min(t_max, reference_duration(r)) > 0:
        return c0, P[0]
    if scenario.goals:
        return P[0], np.asarray(scenario.goals[0], dtype=float)
    v = V[0]
    sp = float(np.hypot(v[0], v[1]))
    return P[0], P[0] + (v / sp if sp > 1e-9 else np.array([1.0, 0.0]))


def role_slots(scenario) -> dict[str, str]:
    """``role -> slot id`` (slot ids = the keys of the scenario's formation offsets) as the planning layer names
    the roles of leg 0 (:func:`server.planning.build_problem`): the formation's layers (one per vehicle class when
    slots coincide across classes, ``ch3_six_agents``), in each the leader slots of :func:`_selection` by
    :func:`server.planning.select_leader_slots`; ``L1, L2, …`` over the layers' leader slots (layer order, slot
    order), then ``F1, F2, …`` over the remaining slots.  Empty without a formation or anything to plan towards."""
    f = scenario.formation
    if f is None:
        return {}
    slot_ids = list(f.offsets)
    sel = _selection(scenario, slot_ids)
    if sel is None:
        return {}
    centre, goal = (np.asarray(x, dtype=float) for x in sel)
    if float(np.hypot(*(goal - centre))) < 1e-9:
        goal = centre + np.array([1.0, 0.0])
    from server.planning import _layers_of, select_leader_slots

    try:
        layers = _layers_of(scenario, slot_ids)
    except Exception:
        return {}
    lead_of = []
    for ly in layers:
        offs = np.array([f.offsets[s] for s in ly], dtype=float).reshape(-1, 2)
        idx, _rule = select_leader_slots(offs, centre, goal)
        lead_of.append([ly[i] for i in sorted(int(i) for i in idx)])
    out: dict[str, str] = {}
    li = 0
    for lead in lead_of:
        for s in lead:
            li += 1
            out[f"L{li}"] = s
    fi = 0
    for ly, lead in zip(layers, lead_of):
        for s in ly:
            if s not in lead:
                fi += 1
                out[f"F{fi}"] = s
    return out


def travel_direction(scenario) -> tuple[float, float] | None:
    """Unit direction from the team's start centre to its first goal (None without a goal)."""
    if not scenario.goals:
        return None
    starts = np.array([a.start[:2] for a in scenario.agents], dtype=float)
    d = np.asarray(scenario.goals[0], dtype=float) - starts.mean(axis=0)
    n = float(np.hypot(d[0], d[1]))
    return None if n < 1e-9 else (float(d[0] / n), float(d[1] / n))


def topology_for(scenario, roles: Mapping[str, str], slots: Mapping[str, str], *,
                 n_neighbours: int = 2) -> dict[str, tuple[str, ...]]:
    """``agent -> agents it receives from`` for the followers of ``roles`` (leaders get ``()``).

    Only agents whose role has a known slot take part; see the module docstring for the rules.
    """
    f = scenario.formation
    members = [(a, r) for a, r in roles.items() if r in slots and f is not None and slots[r] in f.offsets]
    members.sort(key=lambda ar: role_number(ar[1]))
    return topology_from(scenario, {a: slots[r] for a, r in members}, {a for a, r in members if is_leader_role(r)},
                         n_neighbours=n_neighbours)


def topology_from(scenario, slot_of: Mapping[str, str], leaders, *, n_neighbours: int = 2) -> dict[str, tuple[str, ...]]:
    """``agent -> agents it receives from`` for agents on formation slots (``slot_of``: agent -> slot, in the order
    ties are broken) when the agents in ``leaders`` lead (a leg of a multi-leg plan); leaders get ``()``."""
    f = scenario.formation
    agents = [a for a, s in slot_of.items() if f is not None and s in f.offsets]
    if not agents:
        return {}
    slot_of = {a: slot_of[a] for a in agents}
    agent_of_slot = {s: a for a, s in slot_of.items()}
    leaders = set(leaders)
    lead = np.array([a in leaders for a in agents], dtype=bool)
    out: dict[str, tuple[str, ...]] = {a: () for a in agents}
    auto = None
    if lead.any():
        offs = np.array([f.offsets[slot_of[a]] for a in agents], dtype=float).reshape(-1, 2)
        try:
            from controllers.formation import build_topology

            A, _b = build_topology(offs, lead, n_neighbours=n_neighbours, leader_links=False)
            auto = {a: tuple(agents[j] for j in np.flatnonzero(A[i] > 0)) for i, a in enumerate(agents)}
        except Exception:  # pragma: no cover - degenerate offsets: everyone listens to the leaders
            leaders = tuple(a for a, is_l in zip(agents, lead) if is_l)
            auto = {a: (() if is_l else leaders) for a, is_l in zip(agents, lead)}
    explicit = scenario.topology if isinstance(scenario.topology, Mapping) else None
    for a, is_l in zip(agents, lead):
        if is_l:
            continue
        nb: tuple[str, ...] = ()
        if explicit is not None:
            nb = tuple(agent_of_slot[s] for s in explicit.get(slot_of[a], ()) if s in agent_of_slot and agent_of_slot[s] != a)
        if not nb and auto is not None:
            nb = auto.get(a, ())
        out[a] = nb
    return out


@dataclass(frozen=True)
class ShapeTransform:
    """Time-varying offsets from two planned leader trajectories (module docstring)."""

    track_a: object
    """:class:`~server.tracker.plan.PlanTrack` of leader A (or anything with ``sample(t)``)."""
    track_b: object
    offset_a: tuple[float, float]
    offset_b: tuple[float, float]
    forward: tuple[float, float] | None = None
    """Travel direction in the offsets' frame (e.g. start centre → first goal); orients the longitudinal axis
    so that ``lon > 0`` is ahead.  None: ``n0`` = ``u0`` turned by −90°."""
    delay: bool = True
    """Evaluate a slot's shape where the leaders were when they were at that slot's longitudinal position:
    at ``t + lon / v_c(t)`` (v_c the planned speed of the leaders' midpoint, ``|lon / v_c|`` at most
    ``max_delay_s``).  A follower 1 m behind then compresses where the leaders compressed, not 1 m early."""
    max_delay_s: float = 20.0
    """[s] bound on the delay."""
    s_min: float = 0.1
    """[1] lower clamp of the lateral scale."""
    s_max: float = 3.0
    """[1] upper clamp of the lateral scale."""

    def __post_init__(self):
        dx, dy = self.offset_a[0] - self.offset_b[0], self.offset_a[1] - self.offset_b[1]
        n = math.hypot(dx, dy)
        if n < 1e-9:
            raise ValueError("the two leader offsets coincide; no shape can be derived")
        u0 = (dx / n, dy / n)
        hand = 1.0
        if self.forward is not None and (u0[1] * self.forward[0] - u0[0] * self.forward[1]) < 0:
            hand = -1.0  # n0 = hand * (u0y, -u0x) points ahead
        object.__setattr__(self, "_u0", u0)
        object.__setattr__(self, "_hand", hand)
        object.__setattr__(self, "_n0norm", n)
        object.__setattr__(self, "_c0", (0.5 * (self.offset_a[0] + self.offset_b[0]),
                                         0.5 * (self.offset_a[1] + self.offset_b[1])))

    def frame(self, t: float) -> tuple[float, float, float, float]:
        """``(s, ux, uy, v_c)`` at team time ``t`` (v_c: planned speed of the leaders' midpoint)."""
        ax, ay, avx, avy = self.track_a.sample(t)[:4]
        bx, by, bvx, bvy = self.track_b.sample(t)[:4]
        vc = 0.5 * math.hypot(avx + bvx, avy + bvy)
        dx, dy = ax - bx, ay - by
        d = math.hypot(dx, dy)
        if d < 1e-9:
            ux, uy = self._u0
            return 1.0, ux, uy, vc
        s = min(max(d / self._n0norm, self.s_min), self.s_max)
        return s, dx / d, dy / d, vc

    def split(self, offset) -> tuple[float, float]:
        """``(lat, lon)`` of a static offset relative to the leaders' mean offset."""
        u0x, u0y = self._u0
        rx, ry = offset[0] - self._c0[0], offset[1] - self._c0[1]
        return rx * u0x + ry * u0y, self._hand * (rx * u0y - ry * u0x)

    def offset(self, offset, t: float, frame=None) -> tuple[float, float]:
        """The time-varying version of a static ``offset`` (dx, dy) at team time ``t``."""
        lat, lon = self.split(offset)
        fr = frame if frame is not None else self.frame(t)
        if self.delay and lon != 0.0:
            vc = fr[3]
            if vc > 1e-3:
                te = t + max(-self.max_delay_s, min(self.max_delay_s, lon / vc))
                fr = self.frame(te)
        s, ux, uy = fr[0], fr[1], fr[2]
        cx, cy = self._c0
        h = self._hand
        return (cx + s * lat * ux + h * lon * uy, cy + s * lat * uy - h * lon * ux)

    def offset_rate(self, offset, t: float, h: float = 0.05) -> tuple[float, float]:
        """[m/s] time derivative of :meth:`offset` (central difference over ±h)."""
        a = self.offset(offset, t + h)
        b = self.offset(offset, t - h)
        return ((a[0] - b[0]) / (2 * h), (a[1] - b[1]) / (2 * h))
