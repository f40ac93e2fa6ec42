"""Role reassignment when an agent disappears: E-CARGO GRA composed in the server layer (SPEC §7.3).

Who does it
    Every tracker runs a :class:`RoleManager` (no extra process, and it works while no planner is alive).
    It polls the tracker liveliness set ``<p>/alive/tracker/*`` with a liveliness **get** every
    ``poll_s`` (a liveliness subscriber declared with ``history=True`` only wakes it early: zenoh 1.10.2 can
    deliver a DELETE under a sibling token's key, so a DELETE is never acted on by itself).  An agent that
    holds a role, was seen alive by this manager, and has been absent from every get for ``grace_s``
    (a tracker restart within the grace keeps its roles) has *disappeared*.  The alive agent with the lowest
    id publishes the new assignment; the next ones act only if nothing happened after ``grace_s × (1 + rank)``
    (the computation is deterministic, so a duplicate publication says the same thing; the newest stamp
    wins anyway).

What is computed (:func:`reassign_roles`)
    Roles are those of the current ``tvf.roles/1`` message (``L<k>`` leaders, ``F<k>`` followers; the names of
    the plan's first leg, each naming a formation slot).  In a multi-leg plan the roles that must be filled
    first are those whose slots lead *now* (the leg schedule / formation decision of
    :mod:`server.tracker.team`), else the ``L<k>``.  Each role has a position now: a role with a planned
    trajectory its point at the current team time, another role the estimated formation centre plus its
    (time-varying) slot offset (the formation decision's when there is one).  The qualification
    is :func:`planner.roles.qualification` (health × distance term, ``parameters.roles.distance_scale``,
    default 2 m) from the agents' current positions; the removed agents' rows are forbidden and
    :func:`planner.roles.reassign` re-solves GRA with a keep-bonus on the previous pairs, so unaffected
    agents keep their roles when that costs nothing.  Every leader role must be filled (requirement 1)
    while agents remain (``L1`` first); with fewer agents than roles the follower roles to keep are
    chosen by the best objective over the subsets (at most 64 subsets are tried, else the first ones
    in role order).  The result is republished on ``<p>/teams/<team>/roles`` with ``generation + 1``
    (same ``plan_id``, ``planner_id = roles_<agent>``) and served by every tracker's cache.
"""
from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from typing import Any, Mapping, Protocol, Sequence

import numpy as np

from .keyexpr import Keys
from .schema import RoleAssignment
from .tracker.formation import is_leader_role, role_number

__all__ = ["reassign_roles", "RoleManager", "RoleHost", "MAX_SUBSETS"]

log = logging.getLogger("tvf.roles")
MAX_SUBSETS = 64


def reassign_roles(*, agents: Sequence[str], roles: Mapping[str, str], alive: set | frozenset | Sequence[str],
                   positions: Mapping[str, tuple], role_positions: Mapping[str, tuple],
                   types: Mapping[str, str] | None = None, health: Mapping[str, float] | None = None,
                   distance_scale: float = 2.0, leader_roles=None) -> dict[str, str]:
    """New ``agent -> role`` after the agents not in ``alive`` left (module docstring).

    ``agents``: every agent that may appear (order = row order, ties broken towards earlier agents);
    ``roles``: the current assignment; ``positions``: agent -> (x, y) now (a gone agent may be missing);
    ``role_positions``: role -> (x, y) now for every role in ``roles``; ``leader_roles``: the roles whose slots
    lead *now* (a later leg of a multi-leg plan), which must be filled first; None = the ``L<k>`` roles.
    """
    from planner.roles import Assignment, qualification, reassign

    alive = set(alive)
    ids = list(dict.fromkeys(list(agents) + [a for a in roles if a not in agents]))
    role_list = sorted(set(roles.values()), key=role_number)
    if not role_list:
        return {}
    live = [a for a in ids if a in alive]
    if not live:
        return {}
    n, m = len(ids), len(role_list)
    rj = {r: j for j, r in enumerate(role_list)}
    P = np.zeros((n, 2))
    for i, a in enumerate(ids):
        p = positions.get(a)
        if p is None:  # a gone agent without a known position: its old role's position (the row is removed)
            p = role_positions.get(roles.get(a), (0.0, 0.0))
        P[i] = (float(p[0]), float(p[1]))
    S = np.array([role_positions[r][:2] for r in role_list], dtype=float).reshape(m, 2)
    tp = [(types or {}).get(a, "robot") for a in ids]
    hl = [float((health or {}).get(a, 1.0)) for a in ids]
    Q = qualification(P, tp, hl, S, [None] * m, distance_scale=distance_scale)
    removed = [i for i, a in enumerate(ids) if a not in alive]
    Tprev = np.zeros((n, m), dtype=np.int64)
    for a, r in roles.items():
        Tprev[ids.index(a), rj[r]] = 1
    prev = Assignment(T=Tprev, objective=float((Q * Tprev).sum()), solver="none", integral=True, feasible=True,
                      optimal=True, gap=0.0, message="previous assignment")
    is_lead = (lambda r: r in leader_roles) if leader_roles is not None else is_leader_role
    lead = [r for r in role_list if is_lead(r)]
    fol = [r for r in role_list if not is_lead(r)]
    k = len(live)
    if k <= len(lead):
        options = [lead[:k]]
    else:
        kf = min(len(fol), k - len(lead))
        if math.comb(len(fol), kf) <= MAX_SUBSETS:
            options = [lead + list(c) for c in itertools.combinations(fol, kf)]
        else:
            options = [lead + fol[:kf]]
    best = None
    for keep in options:
        L = np.array([1 if r in keep else 0 for r in role_list], dtype=np.int64)
        res = reassign(Q, L, removed, previous=prev)
        if best is None or res.objective > best.objective + 1e-12:
            best = res
    return {ids[i]: role_list[j] for i, j in best.mapping.items()}


class RoleHost(Protocol):
    """What a :class:`RoleManager` uses of its tracker (:class:`server.tracker.Tracker` implements it)."""

    agent: str
    """This tracker's agent id."""
    team: str
    """Team id of the keys."""
    keys: Keys
    """Key expressions (liveliness set, roles key)."""
    scenario: Any
    """The scenario: ``ids``, ``agents`` (type, health) and its ``roles`` parameters (``distance_scale``, composed
    by :func:`server.compose.compose` unless the host's ``configs`` carry them)."""
    clock: Any
    """The team clock (``now()``)."""

    @property
    def session(self) -> Any:
        """The Zenoh session (liveliness get / subscriber, put of the new roles)."""

    def current_roles(self) -> RoleAssignment | None:
        """The roles message in use (None before any)."""

    def offer_roles(self, msg: RoleAssignment, raw: bytes | None = None) -> bool:
        """Take ``msg`` if it is newer than the current roles; True when taken."""

    def note_event(self, event: str, **kw) -> None:
        """Add an event to the tracker's run log."""

    def positions_now(self, t: float) -> dict[str, tuple[float, float]]:
        """agent -> (x, y) at team time ``t`` of every agent with a known state (this one included)."""

    def role_positions(self, cur: RoleAssignment, positions: dict, t: float) -> dict[str, tuple]:
        """role -> (x, y) of every role of ``cur`` at team time ``t`` (:func:`server.tracker.view.role_positions`)."""

    def leaders_now(self, t: float) -> Sequence[str] | None:
        """The agents leading now (leg schedule / formation decision), or None (the ``L<k>`` roles lead)."""


class RoleManager:
    """Watches the tracker liveliness set for one tracker and republishes roles when an agent disappears.

    ``tracker``: a :class:`RoleHost` (nothing else of the tracker is used)."""

    def __init__(self, tracker: RoleHost, *, grace_s: float = 3.0, poll_s: float = 0.25):
        self.tracker = tracker
        self.grace_s = float(grace_s)
        self.poll_s = float(poll_s)
        self.last_seen: dict[str, float] = {}
        self.published: list[RoleAssignment] = []
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = None
        self._sub = None
        self._link_down = False  # every other agent vanished at once (check())
        self._role_params = None

    def start(self) -> "RoleManager":
        from .client import _callback

        tr = self.tracker
        try:
            self._sub = tr.session.liveliness().declare_subscriber(tr.keys.alive_trackers,
                                                                   _callback(lambda s: self._wake.set()), history=True)
        except Exception as exc:  # pragma: no cover - the poll alone is enough
            log.debug("liveliness subscriber failed: %s", exc)
        self._thread = threading.Thread(target=self._loop, name=f"tvf-roles-{tr.agent}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:
                pass

    # ---------------------------------------------------------------- loop
    def alive(self, timeout_s: float = 0.5) -> set[str]:
        tr = self.tracker
        out = set()
        for rep in tr.session.liveliness().get(tr.keys.alive_trackers, timeout=timeout_s):
            if rep.ok is not None:
                a = tr.keys.last_chunk(str(rep.ok.key_expr), tr.keys.alive_trackers)
                if a:
                    out.add(a)
        return out

    def _loop(self):
        try:  # import the GRA solver now (~0.6 s), not when an agent has just disappeared
            import planner.roles  # noqa: F401
        except Exception as exc:  # pragma: no cover
            log.warning("planner.roles unavailable: %s", exc)
        while not self._stop.is_set():
            self._wake.wait(self.poll_s)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                self.check()
            except Exception as exc:  # keep watching; report once per failure
                log.warning("role check failed: %s", exc)
                self.tracker.note_event("role_check_failed", error=str(exc))

    def check(self) -> RoleAssignment | None:
        """One poll: update the liveliness view; reassign and publish if this manager should."""
        tr = self.tracker
        cur = tr.current_roles()
        if cur is None:  # nothing to reassign yet (agents count as seen only once roles exist)
            return None
        alive = self.alive()
        now = time.monotonic()
        for a in alive:
            self.last_seen[a] = now
        gone = [a for a in cur.roles if a not in alive and a in self.last_seen]
        if not gone:
            self._link_down = False
            return None
        others = [a for a in cur.roles if a != tr.agent]
        if len(others) >= 2 and not any(a in alive for a in others):
            # every other agent vanished at once: this tracker's own link (or the router) is down, not the team —
            # a router restart cuts every liveliness token for its downtime; reassigning then would hand out
            # roles that nobody can receive and that conflict with the others' once the link is back
            if not self._link_down:
                self._link_down = True
                tr.note_event("link_down", agents=sorted(others))
            return None
        self._link_down = False
        absent = min(now - self.last_seen[a] for a in gone)
        cands = sorted(a for a in alive if a in tr.scenario.ids)
        if tr.agent not in cands:
            return None
        rank = cands.index(tr.agent)
        if absent < self.grace_s * (1 + rank):
            return None
        msg = self.reassign(cur, alive)
        return msg

    def reassign(self, cur: RoleAssignment, alive: set[str]) -> RoleAssignment | None:
        tr = self.tracker
        t = tr.clock.now()
        sc = tr.scenario
        positions = tr.positions_now(t)
        role_pos = self.role_positions(cur, positions, t)
        lead_roles = self.leader_roles(cur, t)
        new = reassign_roles(agents=list(sc.ids), roles=cur.roles, alive=alive & set(sc.ids), positions=positions,
                             role_positions=role_pos, types={a.id: a.type for a in sc.agents},
                             health={a.id: a.health for a in sc.agents},
                             distance_scale=self.role_params().distance_scale,
                             leader_roles=lead_roles)
        if new == dict(cur.roles):
            return None
        is_lead = (lambda r: r in lead_roles) if lead_roles is not None else is_leader_role
        leaders = tuple(sorted((a for a, r in new.items() if is_lead(r)), key=lambda a: role_number(new[a])))
        msg = RoleAssignment(team=tr.team, plan_id=cur.plan_id, planner_id=f"roles_{tr.agent}"[:64],
                             stamp=max(time.time(), cur.stamp + 1e-6), generation=cur.generation + 1, roles=new,
                             leaders=leaders, formation=cur.formation)
        body = msg.to_json()
        if tr.offer_roles(msg, body):
            tr.session.put(tr.keys.roles(tr.team), body, encoding="application/json")
            self.published.append(msg)
            gone = sorted(set(cur.roles) - alive)
            tr.note_event("reassigned", gone=gone, generation=msg.generation, roles=new)
            log.info("%s: agents %s disappeared; roles reassigned (generation %d): %s", tr.agent, gone,
                     msg.generation, new)
            return msg
        return None

    def role_params(self):
        """The scenario's :class:`planner.roles.RoleParams` (``parameters.roles``): the host's composed ``configs``
        when they carry them (:attr:`server.compose.Composed.roles`), else composed once here (the first
        reassignment; ``planner.roles`` is imported by then)."""
        if self._role_params is None:
            prm = getattr(getattr(self.tracker, "configs", None), "roles", None)
            if prm is None:
                from .compose import compose

                prm = compose(self.tracker.scenario, parts=("roles",)).roles
            self._role_params = prm
        return self._role_params

    def leader_roles(self, cur: RoleAssignment, t: float):
        """The roles whose slots lead now (the leg schedule / formation decision of server.tracker.team), or None
        (then the ``L<k>`` roles of the plan's start)."""
        lead = self.tracker.leaders_now(t)
        if not lead:
            return None
        out = {cur.roles[a] for a in lead if a in cur.roles}
        return out or None

    def role_positions(self, cur: RoleAssignment, positions: dict, t: float) -> dict[str, tuple]:
        """Where each role is now: the planned trajectory of its slot when it has one (leaders; in a multi-leg plan
        also followers that lead in another leg), else the estimated centre plus the slot's current offset (the
        formation decision's, or the planned leader spacing's, or the static one); computed by the tracker's view
        (:func:`server.tracker.view.role_positions`)."""
        return self.tracker.role_positions(cur, positions, t)
