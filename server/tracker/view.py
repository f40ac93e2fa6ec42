"""View building (pure): from the received roles, trajectories and neighbour states to what the controller sees.

* :class:`View` and :func:`build_view` — what the current roles and trajectories mean for one agent (leader
  on a track, follower of neighbours with a slot offset and a shape, or nothing), rebuilt when either changes;
  :func:`_traj_rank` orders trajectory messages (newer plan, then higher generation, then planner id);
* :func:`shape_of` — the planned leader spacing as a :class:`~server.tracker.formation.ShapeTransform`;
* :func:`extrapolate` — a neighbour's state taken to the current team time (fresh or stale);
* :func:`slot_target`, :func:`decision_target`, :func:`trail_target`, :func:`trail_frame`, :func:`leg_forward`,
  :func:`leg_follow_view` — a follower's desired point from its neighbours (static / shaped offsets, a formation
  decision, a leader's path through a gap, a leg of a multi-leg plan);
* :func:`bodies`, :func:`without_bodies` — the teammates' bodies for the ray cast, and a scan without them;
* :func:`role_positions` — where each role is now (the role manager's input).

Nothing here touches Zenoh or the tracker object: inputs are the received messages, the scenario tables, the
formation side (:class:`server.tracker.team.TeamFormation`, read only) and callables for the neighbours.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..schema import AgentTrajectory, RoleAssignment
from .formation import ShapeTransform, is_leader_role, role_number, topology_for, topology_from
from .plan import PlanTrack

__all__ = ["View", "build_view", "shape_of", "extrapolate", "slot_target", "decision_target", "trail_target",
           "trail_frame", "leg_forward", "leg_follow_view", "bodies", "without_bodies", "role_positions",
           "TRAIL_END_M", "TRAIL_RELEASE_M"]

TRAIL_END_M = 0.05
"""[m] a leader within this arc length of its leg path's end has arrived (trail release, :func:`trail_target`)."""
TRAIL_RELEASE_M = 0.25
"""[m] a trailing follower this close to its trail point while its leader rests at the path's end leaves the trail
for its slot (for the rest of that leg)."""
DEFAULT_RADIUS = 0.105
"""[m] body radius of an agent the scenario does not know."""


@dataclass(frozen=True)
class View:
    """What the current roles and trajectories mean for this agent (rebuilt when either changes)."""

    kind: str = "none"
    """leader | follower | none."""
    role: str | None = None
    track: PlanTrack | None = None
    """The followed trajectory (leaders)."""
    offset: tuple[float, float] = (0.0, 0.0)
    """[m] this agent's static slot offset (followers)."""
    neighbours: tuple = ()
    """((agent, static offset), ...) a follower receives from."""
    shape: ShapeTransform | None = None
    roles: dict = field(default_factory=dict)
    generation: int = 0
    plan_id: str | None = None
    leader_tracks: dict = field(default_factory=dict)
    """role -> PlanTrack of the current plan's leader roles."""
    tracks: dict = field(default_factory=dict)
    """role -> PlanTrack of every role with a trajectory (multi-leg plans: agents that lead in a later leg)."""
    my_track: PlanTrack | None = None
    """The trajectory of this agent's slot (its role's), also while it follows (it may lead in another leg)."""


def _replace(view: View, **kw) -> View:
    return replace(view, **kw)


def _traj_rank(tr: AgentTrajectory) -> tuple:
    """Order of trajectory messages for one key / role: the newer plan (stamp), then the higher replan generation
    of that plan (which keeps its stamp), then the planner id (two planners' competing generations: the same
    winner on every tracker)."""
    return (tr.stamp, tr.generation, tr.planner_id)


def shape_of(tracks, slots, slot_offsets, forward, formation_kind: str) -> ShapeTransform | None:
    """The shape of the planned spacing of the first two leader roles with slots (None: formation off, fewer
    than two, or degenerate)."""
    if formation_kind == "off":
        return None
    lead = sorted((r for r in tracks if is_leader_role(r) and r in slots), key=role_number)
    if len(lead) < 2:
        return None
    a, b = lead[0], lead[1]
    try:
        return ShapeTransform(tracks[a], tracks[b], slot_offsets[slots[a]], slot_offsets[slots[b]], forward=forward)
    except ValueError:
        return None


def build_view(agent: str, roles_msg: RoleAssignment | None, trajs, clock, scenario, slots, slot_offsets,
               shape) -> View:
    """The :class:`View` of ``agent`` from the current roles message and the received ``(key, trajectory)``
    pairs; ``shape(tracks)``: the follower shape of the tracks by role (:func:`shape_of`)."""
    mine_by_key = None
    by_role: dict[str, AgentTrajectory] = {}
    pid = roles_msg.plan_id if roles_msg is not None else None
    for key, tr in trajs:
        if tr.agent == agent and (mine_by_key is None or _traj_rank(tr) > _traj_rank(mine_by_key)):
            mine_by_key = tr
        if tr.role is None:
            continue
        cur = by_role.get(tr.role)
        if cur is None or (tr.plan_id == pid, *_traj_rank(tr)) > (cur.plan_id == pid, *_traj_rank(cur)):
            by_role[tr.role] = tr
    if roles_msg is not None:
        roles = dict(roles_msg.roles)
        role = roles.get(agent)
        gen = roles_msg.generation
    else:
        role = mine_by_key.role if mine_by_key is not None else None
        roles = {agent: role} if role else {}
        gen = 0
    tracks = {r: PlanTrack.of(tr, clock) for r, tr in by_role.items()}
    my_track = tracks.get(role) if role is not None else None
    if my_track is None and mine_by_key is not None and (roles_msg is None or mine_by_key.plan_id == pid):
        my_track = PlanTrack.of(mine_by_key, clock)
    view = View(role=role, roles=roles, generation=gen, plan_id=pid,
                leader_tracks={r: t for r, t in tracks.items() if is_leader_role(r)}, tracks=tracks,
                my_track=my_track)
    if role is not None and role in tracks and (is_leader_role(role) or role not in slots):
        view = _replace(view, kind="leader", track=tracks[role])
    elif role is None and mine_by_key is not None and roles_msg is None:
        view = _replace(view, kind="leader", track=PlanTrack.of(mine_by_key, clock))
    elif role is not None and role in slots and not is_leader_role(role):
        topo = topology_for(scenario, roles, slots)
        nbs = tuple((j, slot_offsets[slots[roles[j]]]) for j in topo.get(agent, ()))
        view = _replace(view, kind="follower", offset=slot_offsets[slots[role]], neighbours=nbs, shape=shape(tracks))
    return view


def extrapolate(st, t: float, stale_s: float) -> tuple[float, float, float, float, bool]:
    """``(x, y, vx, vy, fresh)`` of a state ``st`` at team time ``t``: extrapolated with its velocity while it is
    at most ``stale_s`` old (a state from later than ``t`` is taken back by at most ``stale_s``), else its last
    position at rest (``fresh = False``)."""
    age = t - st.t
    if age <= stale_s:
        a = max(age, -stale_s)
        return st.x + st.vx * a, st.y + st.vy * a, st.vx, st.vy, True
    return st.x, st.y, 0.0, 0.0, False


def slot_target(t, neighbours, offset, shape, peer_position):
    """Slot target ``(px, py, vx, vy, 0, 0)`` from the fresh neighbours ``((agent, static offset), ...)``, offsets
    shaped by ``shape``; None when no neighbour is fresh (brake).  ``peer_position(agent, t)``: as
    :meth:`server.tracker.core.Tracker.peer_position`."""
    sx = sy = svx = svy = 0.0
    n = 0
    frame = shape.frame(t) if shape is not None else None
    for j, off in neighbours:
        pj = peer_position(j, t)
        if pj is None or not pj[4]:
            continue
        oj = shape.offset(off, t, frame) if shape is not None else off
        dj = shape.offset_rate(off, t) if shape is not None else (0.0, 0.0)
        sx += pj[0] - oj[0]
        sy += pj[1] - oj[1]
        svx += pj[2] - dj[0]
        svy += pj[3] - dj[1]
        n += 1
    if n == 0:
        return None
    oi = shape.offset(offset, t, frame) if shape is not None else offset
    di = shape.offset_rate(offset, t) if shape is not None else (0.0, 0.0)
    return (oi[0] + sx / n, oi[1] + sy / n, di[0] + svx / n, di[1] + svy / n, 0.0, 0.0)


def decision_target(agent, t, d, fm, peer_position):
    """``((cx, cy, cvx, cvy), δ_i, δ̇_i)`` of the formation decision ``d``: the mean of ``p_j(t) - δ_j(t)`` over the
    fresh agents ``agent`` receives from (and its rates), its own ramped offset and rate; None when none is fresh."""
    sx = sy = svx = svy = 0.0
    n = 0
    for j in d.neighbours.get(agent, ()):
        pj = peer_position(j, t)
        if pj is None or not pj[4]:
            continue
        oj = fm.offset(j, t)
        if oj is None:
            continue
        dj = fm.offset_rate(j, t)
        sx += pj[0] - oj[0]
        sy += pj[1] - oj[1]
        svx += pj[2] - dj[0]
        svy += pj[3] - dj[1]
        n += 1
    if n == 0:
        return None
    oi = fm.offset(agent, t) or (0.0, 0.0)
    di = fm.offset_rate(agent, t)
    return (sx / n, sy / n, svx / n, svy / n), oi, di


def trail_target(fm, agent, t, d, cx, cy, cvx, cvy, oi, smp, frame, released):
    """The trail point of a follower behind a leader along that leader's planned path (see
    :meth:`server.tracker.core.Tracker._trail`): ``(target | None, release)`` where ``release`` is
    ``(path, leader)`` when the trail is to be released now (the target is then None), else None.
    ``frame``: the unit travel direction of :func:`trail_frame`; ``released``: the path already released."""
    if fm.replica is None or agent not in fm.replica.index:
        return None, None
    hx, hy = frame
    best = None
    for a in d.leaders:
        ol = fm.offset(a, t)
        if ol is None:
            continue
        rx, ry = oi[0] - ol[0], oi[1] - ol[1]
        along, lat = rx * hx + ry * hy, -rx * hy + ry * hx
        if along >= -1e-6:
            continue
        key = (round(abs(lat), 6), -along, a)
        if best is None or key < best[0]:
            best = (key, a, ol)
    if best is None:
        return None, None
    _, lead, ol = best
    path = fm.leader_path(t, (lead,))
    if path is None:
        return None, None
    mx, my = cx + ol[0], cy + ol[1]
    s_now = path.locate((mx, my))
    pm, u = path.at(s_now)
    rx, ry = oi[0] - ol[0], oi[1] - ol[1]
    a = rx * hx + ry * hy
    b = -rx * hy + ry * hx
    pq, uq = path.at(s_now + a)
    ex, ey = mx - pm[0], my - pm[1]
    sp = cvx * u[0] + cvy * u[1]
    out = (pq[0] - b * uq[1] + ex, pq[1] + b * uq[0] + ey, sp * uq[0], sp * uq[1], 0.0, 0.0)
    if released is path:
        return None, None
    if s_now >= float(path.s[-1]) - TRAIL_END_M and smp is not None \
            and math.hypot(smp.x - out[0], smp.y - out[1]) <= TRAIL_RELEASE_M:
        # the leader rests at its path's end and this follower came along the path to its trail point: from
        # here it takes its slot at the goal (the trail point |a| of arc behind a bend is not the slot)
        return None, (path, lead)
    return out, None


def trail_frame(d, sched, leg_forward_of) -> tuple[float, float]:
    """Unit travel direction the trail splits offsets in (see :meth:`server.tracker.core.Tracker._trail_frame`):
    the shaper's frame while shaping, else the running leg's direction (``sched`` = ``fm.leg_at(t)``,
    ``leg_forward_of(leg)``), else the decision's heading."""
    if d.state in ("shaping", "expanding") and d.shape_heading is not None:
        return math.cos(d.shape_heading), math.sin(d.shape_heading)
    if sched is not None:
        fwd = leg_forward_of(sched[1])
        if fwd is not None:
            return fwd
    return math.cos(d.heading), math.sin(d.heading)


def leg_forward(leg, schedule, forward):
    """Travel direction of a goal leg (from the previous leg's goal to its goal), else ``forward``."""
    if leg.kind == "goal" and leg.goal is not None and leg.index > 0:
        prev = schedule().legs[leg.index - 1].goal
        if prev is not None:
            dx, dy = leg.goal[0] - prev[0], leg.goal[1] - prev[1]
            n = math.hypot(dx, dy)
            if n > 1e-9:
                return (dx / n, dy / n)
    return forward


def leg_follow_view(agent, scenario, soa, lead, view: View, slot_offsets, formation_kind, forward):
    """``(neighbours, offset, shape)`` of ``agent`` as a follower in a leg led by ``lead`` (``soa``: slot of each
    agent), the shape from the first two leaders' planned spacing in the leg's direction ``forward``; None
    when the agent has no slot or leads."""
    if agent not in soa or agent in lead:
        return None
    topo = topology_from(scenario, soa, set(lead))
    nbs = tuple((j, slot_offsets[soa[j]]) for j in topo.get(agent, ()))
    shape = None
    roles = view.roles
    tracks = view.tracks
    pair = [a for a in lead if roles.get(a) in tracks][:2]
    if len(pair) == 2 and formation_kind != "off":
        try:
            shape = ShapeTransform(tracks[roles[pair[0]]], tracks[roles[pair[1]]],
                                   slot_offsets[soa[pair[0]]], slot_offsets[soa[pair[1]]], forward=forward())
        except ValueError:
            shape = None
    return (nbs, slot_offsets[soa[agent]], shape)


def bodies(peers):
    """``(centres (n, 2), radii (n,))`` of the teammates on the ground from ``(x, y, z | None, radius)`` (flying
    ones, above the ground robots' LiDAR plane, left out); None when there are none."""
    cen, rad = [], []
    for x, y, z, r in peers:
        if z is not None and z > 0.3:
            continue
        cen.append((x, y))
        rad.append(r)
    if not cen:
        return None
    return np.array(cen, dtype=float), np.array(rad, dtype=float)


def without_bodies(pose, ranges, bodies, lidar, margin: float = 0.02):
    """``ranges`` with the returns off the teammates' bodies (as placed in the ray cast) set to inf: the
    environment part of the scan, which is what the team's formation cloud is made of (SPEC §5.2: the team's
    own bodies are not obstructions; dropping them where the scan was taken avoids mistaking a teammate that
    has moved since for an obstacle)."""
    r = np.asarray(ranges, dtype=float)
    if bodies is None:
        return r
    cen, rad = bodies
    k = np.flatnonzero(np.isfinite(r))
    if not k.size:
        return r
    ang = pose[2] + k * lidar.angle_increment
    px = pose[0] + r[k] * np.cos(ang)
    py = pose[1] + r[k] * np.sin(ang)
    d = np.hypot(px[:, None] - cen[None, :, 0], py[:, None] - cen[None, :, 1]) - rad[None, :]
    hit = (d <= margin).any(axis=1)
    if not hit.any():
        return r
    out = r.copy()
    out[k[hit]] = np.inf
    return out


def role_positions(cur: RoleAssignment, positions: dict, t: float, view: View, slots, slot_offsets, shape,
                   fm=None) -> dict[str, tuple]:
    """Where each role of ``cur`` is now: the planned trajectory of its slot when it has one (leaders; in a
    multi-leg plan also followers that lead in another leg), else the estimated centre (from the agents'
    ``positions``) plus the slot's current offset (the formation decision's of ``fm``, or the planned leader
    spacing ``shape``'s, or the static one)."""
    offs = slot_offsets
    holder_of = {r: a for a, r in cur.roles.items()}

    def off(role):
        if fm is not None and fm.decision is not None:
            o = fm.offset(holder_of.get(role), t)
            if o is not None:
                return o
        o = offs[slots[role]]
        return shape.offset(o, t) if shape is not None else o

    cs = [(positions[a][0] - off(r)[0], positions[a][1] - off(r)[1]) for a, r in cur.roles.items()
          if a in positions and r in slots]
    centre = (sum(c[0] for c in cs) / len(cs), sum(c[1] for c in cs) / len(cs)) if cs else None
    out = {}
    holder = {r: a for a, r in cur.roles.items()}
    tracks = view.tracks or view.leader_tracks
    for r in set(cur.roles.values()):
        if r in tracks:
            out[r] = tracks[r].position(t)
        elif r in slots and centre is not None:
            o = off(r)
            out[r] = (centre[0] + o[0], centre[1] + o[1])
        elif holder.get(r) in positions:
            out[r] = positions[holder[r]]
        else:
            out[r] = (0.0, 0.0)
    return out
