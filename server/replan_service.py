"""Replanning in the planner service (issue 16): a live map per team from its trackers' scans, triggers, iSAM2.

A :class:`PlannerService` started with ``replan=True`` keeps one :class:`TeamReplanner` per team whose last plan
it made (planar legs of one group each: what :class:`planner.sequence_replan.SequenceReplanner` takes — one
:class:`planner.replan.IncrementalPlanner` per leg of a goal sequence).  The replanner

* subscribes to ``<p>/robots/*/scan`` (``tvf.scan/1``) and takes the scans of the team's agents (team id
  matched), at most ``scan_hz`` per agent; a worker thread (not the Zenoh callback) integrates them into a
  :class:`maps.live_map.LiveMap` of the scenario's map (the map the plan was made on);
* maps the team clock to the plan's clock: scans carry team time ``t`` and wall time ``stamp``; the trackers
  put the plan's time 0 at ``t0`` (the request's ``options.t0``) or, without one, at the team time of the
  trajectories' publication stamp — a least-squares fit ``t = k·(stamp − epoch)`` over the recent scans gives
  it (error ≈ publication delay × time scale: milliseconds; it only shifts when a trigger fires);
* triggers a replan when the map changed and a leader's remaining trajectory comes within ``trigger_m`` of an
  observed cell occupied for at least ``persist_s`` (what stays), or a tracked mover's prediction comes that close
  to a leader's plan at the same time (the scans' returns no map explains, :class:`maps.mover_tracker.MoverWatch`;
  every replan avoids the predictions in space-time), or a leader's scan pose is farther than ``tube_m`` from its
  plan (then the leader's switch state starts where it is); at most one replan per ``min_interval_s`` of team time;
* replans with iSAM2 from the first support time ``switch_lead_s`` ahead (batch fallback with the global
  route search when the incremental solution stays in collision) and publishes every leader's new
  :class:`~server.schema.AgentTrajectory`: same ``plan_id``, ``stamp`` and ``t0`` as the plan (so a tracker
  puts it on the same clock), ``generation`` + 1 and ``switch_t``; before ``switch_t`` it equals the previous
  generation, so a tracker that takes it on receipt changes its reference only from ``switch_t`` on.  The
  late-joiner cache keeps the newest generation.
* goal sequences: the leg running at the switch is replanned, and every later leg whose leaders' pieces now
  pass near an obstacle; a leg that ends later moves the legs after it.  Every agent with a trajectory (a
  leader of some leg: its followed legs' pieces are derived again from the new leaders) gets the new
  generation, and the leg schedule (``tvf.legs/1``) is published again with the new leg times and the same
  ``generation``.  The triggers look at the legs' leaders only (a follower's derived piece is not what it drives).

Two planners replanning the same team publish competing generations; trackers take the highest
``(generation, planner_id)`` (the same everywhere).  A restarted planner has no replanner for the old plan:
trackers keep the last generation they have.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from maps.live_map import add_boxes, first_approach  # noqa: F401  (first_approach: the trigger; re-exported)

from .refined_splice import refined_splice, refined_state
from .schema import AgentTrajectory, LidarScan

log = logging.getLogger("tvf.replan")

__all__ = ["ReplanSettings", "TeamReplanner", "ClockFit", "first_approach"]


@dataclass(frozen=True, kw_only=True)
class ReplanSettings:
    switch_lead_s: float = 1.0
    """[s, team time] the new generation takes over this long after the scan that asked for it.  With the team clock
    running fast (``tvf demo``'s ×8) a replan can take longer than that: trackers then take the generation after
    its switch time (their log's ``late_s``).  A lead scaled with the clock was tried and made things worse: the
    committed stretch before a late switch kept approaching the obstacle and asked for replan after replan
    (7 generations on replan_box at ×8 against 1)."""
    trigger_m: float | None = None
    """[m] remaining trajectory within this of an obstacle (beyond the body radius) triggers; None: ε/2."""
    tube_m: float = 0.35
    """[m] a leader's scan pose this far from its plan triggers a replan from where it is."""
    min_interval_s: float = 2.0
    """[s, team time] at most one replan per interval (noisy scans must not start a storm)."""
    persist_s: float = 3.0
    """[s, team time] only observed cells occupied without a break this long trigger (a walking person is tracked as
    a mover instead; see reproductions.replan.ReplanParams.persist_s)."""
    scan_hz: float = 5.0
    """[Hz, wall] scans taken per agent (the rest are dropped)."""
    max_updates: int = 10
    """iSAM2 updates before the incremental solution counts as stuck."""
    horizon_check_s: float = 0.1
    track_movers: bool = True
    """Track what the scans see move and plan around its prediction in space-time
    (:class:`maps.mover_tracker.MoverWatch`; see reproductions.replan.ReplanParams.track_movers)."""
    mover_trigger_s: float = 5.0
    """[s, plan time] how far ahead a predicted mover near a leader's plan triggers (MoverWatch.near)."""
    movers_off_map: bool = True
    """A confirmed mover's returns stay out of the live map (see reproductions.replan.ReplanParams.movers_off_map)."""


class ClockFit:
    """Team time as a linear function of wall time, fitted to (stamp, t) pairs of recent scans.

    A scan's ``t`` is its tracker's simulated time, which can only lag the team clock at its ``stamp``
    (publication delay; a tracker short of CPU running behind, by seconds at ``tvf demo``'s ×8), never lead it.
    So the slope is fitted within each source (each tracker's own lag drops out with its own mean) and the offset
    is the upper envelope: the least-lagging scan tells the clock.  A plain least-squares fit took the average lag:
    the service then put the plan seconds later than the trackers did and saw leaders on their plan as off their
    tube (a tube replan every 2 s of team time)."""

    def __init__(self, n: int = 200):
        self.pairs: deque = deque(maxlen=n)

    def add(self, stamp: float, t: float, source: str | None = None) -> None:
        if math.isfinite(stamp) and math.isfinite(t):
            self.pairs.append((float(stamp), float(t), source))

    def _fit(self):
        if len(self.pairs) < 2:
            return None
        S = np.array([p[0] for p in self.pairs])
        T = np.array([p[1] for p in self.pairs])
        if float(np.ptp(S)) < 0.2:
            return None
        src = [p[2] for p in self.pairs]
        keys = {k: i for i, k in enumerate(dict.fromkeys(src))}
        g = np.array([keys[k] for k in src])
        n = np.bincount(g).astype(float)
        ds = S - (np.bincount(g, S) / n)[g]                    # within-source deviations: each own lag drops out
        dt = T - (np.bincount(g, T) / n)[g]
        den = float((ds * ds).sum())
        if den <= 0.0:
            return None
        k = float((ds * dt).sum() / den)
        s0 = float(S.mean())
        return k, s0, float(np.max(T - k * (S - s0)))

    def scale(self) -> float | None:
        """Team seconds per wall second (the run's time scale); None until the fit exists."""
        f = self._fit()
        return None if f is None else f[0]

    def team_of_wall(self, wall: float) -> float | None:
        """Team time at Unix time ``wall``; None until two scans at least 0.2 s (wall) apart were seen."""
        f = self._fit()
        if f is None:
            return None
        k, s0, c = f
        return float(c + k * (wall - s0))


def _switch_jump(old: AgentTrajectory, new: AgentTrajectory, t_s: float) -> tuple[float, float]:
    """[m, m/s] position and velocity differences of two refined trajectories at ``t_s`` (the new one's first
    interval after the switch against the old arc there)."""
    (p0, _), (p1, _) = refined_state(old, t_s), refined_state(new, t_s)
    return float(np.hypot(*(p1[:2] - p0[:2]))), float(np.hypot(*(p1[2:] - p0[2:])))


def _rescheduled(legs, leg_times, generation: int):
    """``legs`` (:class:`~server.schema.TeamLegs`) with the planned legs' times replaced by ``leg_times`` and the
    replan ``generation``."""
    entries = list(legs.legs)
    for k, (ts, te) in enumerate(leg_times[:len(entries)]):
        entries[k] = dataclasses.replace(entries[k], t_start=float(ts), t_end=float(te))
    return dataclasses.replace(legs, legs=tuple(entries), generation=int(generation))


class TeamReplanner:
    """The live map and incremental planner of one team's current plan (module docstring).

    ``publish(items)`` puts ``[(key, body), ...]`` on Zenoh and into the service's late-joiner cache.
    """

    def __init__(self, session, keys, *, team: str, plan_id: str, planner_id: str, scenario, outcome,
                 messages: dict, publish, settings: ReplanSettings = ReplanSettings(), legs=None):
        from maps.live_map import LiveMap
        from planner.sequence_replan import SequenceReplanner

        self.session, self.keys, self.team, self.plan_id, self.planner_id = session, keys, team, plan_id, planner_id
        self.settings = settings
        self.publish = publish
        self.messages = dict(messages)  # agent with a trajectory -> AgentTrajectory of the current generation
        self.legs_msg = legs  # server.schema.TeamLegs of the current generation (None: a plan without a schedule)
        any_msg = next(iter(self.messages.values()))
        self.stamp = any_msg.stamp
        self.t0_given = any_msg.t0
        self.generation = max(m.generation for m in self.messages.values())
        self.agents = set(scenario.ids)
        self.live = LiveMap.from_world(scenario.map_world, scenario.resolution)
        self.live.sdf()
        setup = outcome.setup
        self.planner = SequenceReplanner(outcome.sequence, derive=outcome.derive)
        self.planner.prepare(0.0)  # the first leg's graph now, not on the first replan's latency path
        self.leaders = list(dict.fromkeys(a for k in range(len(self.planner.legs)) for a in self.planner.leaders(k)))
        self.radius = {a.id: float(a.radius) for a in scenario.agents}
        eps = float(setup.problem.params.epsilon)
        self.trigger_m = settings.trigger_m if settings.trigger_m is not None else 0.5 * eps
        self.clock = ClockFit()
        from maps.mover_tracker import MoverWatch

        self.movers = (MoverWatch(self.live, setup.problem.sdf, persist_s=settings.persist_s,  # the planner's map
                                  trigger_s=settings.mover_trigger_s) if settings.track_movers else None)
        self.pending_boxes: list = []
        self.events: list[dict] = []
        self.stats = {"scans": 0, "scans_dropped": 0, "replans": 0, "failed": 0}
        self._inbox: dict[str, LidarScan] = {}
        self._last_take: dict[str, float] = {}
        self._last_replan = -math.inf
        self._last_switch = -math.inf  # [s, plan time] switch time of the last published generation
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.all_scans, self._on_scan)
        self._thread = threading.Thread(target=self._loop, name=f"tvf-replan-{team}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ input (zenoh thread)
    def _on_scan(self, sample) -> None:
        try:
            msg = LidarScan.from_json(sample.payload.to_bytes())
        except Exception:
            return
        if msg.team != self.team or msg.agent not in self.agents:
            return
        now = time.monotonic()
        with self._lock:
            if now - self._last_take.get(msg.agent, -math.inf) < 1.0 / self.settings.scan_hz:
                self.stats["scans_dropped"] += 1
                return
            self._last_take[msg.agent] = now
            self._inbox[msg.agent] = msg  # latest only per agent: the queue is bounded by the team size
        self._wake.set()

    def offer(self, msg: LidarScan) -> None:
        """Take a scan in process (tests): as if it arrived on Zenoh."""
        with self._lock:
            self._inbox[msg.agent] = msg
        self._wake.set()

    # ------------------------------------------------------------------ worker
    def _loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            with self._lock:
                batch, self._inbox = list(self._inbox.values()), {}
            if batch:
                try:
                    self.step(batch)
                except Exception as exc:  # never let a bad scan end the team's replanning
                    from planner.errors import PlannerError

                    self.stats["failed"] += 1
                    # the planner refusing an input is said in a line; anything else is a bug: its traceback too
                    log.warning("replanning of team %s: %s: %s", self.team, type(exc).__name__, exc,
                                exc_info=not isinstance(exc, PlannerError))

    def plan_time(self, t_team: float) -> float | None:
        """Plan time (the trajectories' clock) of team time ``t_team``; None while the clock is unknown."""
        if self.t0_given is not None:
            return t_team - self.t0_given
        t0 = self.clock.team_of_wall(self.stamp)
        return None if t0 is None else t_team - t0

    def step(self, scans: list) -> dict | None:
        """Integrate scans; replan when a trigger fires.  Returns the replan event, if any."""
        w0 = time.perf_counter()
        changed = False
        for s in scans:
            self.clock.add(s.stamp, s.t, s.agent)
            r = np.array([np.inf if v is None else v for v in s.ranges], dtype=float)
            ex = (self.movers.exclusion(s.t) if self.movers is not None and self.settings.movers_off_map else None)
            changed |= bool(self.live.integrate_scan((s.x, s.y, s.yaw), r, s.angle_min, s.angle_increment,
                                                     s.range_min, s.range_max, s.t, exclude=ex))
            self.stats["scans"] += 1
        if changed:
            self.live.sdf()
            add_boxes(self.pending_boxes, self.live.last_update.boxes)
        t_team = max(s.t for s in scans)
        tp = self.plan_time(t_team)
        if tp is None:
            return None
        if self.movers is not None:  # one tracker step per scan, in time order: each robot's returns at its time
            for s in sorted(scans, key=lambda s: s.t):
                r = np.array([np.inf if v is None else v for v in s.ranges], dtype=float)
                self.movers.scan_step(s.t, [((s.x, s.y, s.yaw), r, s.angle_min, s.angle_increment, s.range_min,
                                             s.range_max)], t_offset=t_team - tp)
        why, states, t_hit = None, None, None
        if self.pending_boxes:
            t_hit = self._near_obstacle(tp)
            if t_hit is not None:
                why = "obstacle"
        if why is None and self.movers is not None:
            t_from = max(tp, self._last_switch)
            if self.movers.near(((tr, self.radius[a]) for a, tr in self.planner.planned_pieces(t_from)), t_from,
                                step=self.settings.horizon_check_s, trigger_m=self.trigger_m):
                why = "mover"
        off = self._off_tube(scans, tp)
        if off:
            why = why or "tube"
            states = off
        if why is None or t_team - self._last_replan < self.settings.min_interval_s:
            self.planner.prepare(tp)  # the running leg's graph, built between replans (cheap when it is there)
            return None
        self._last_replan = t_team
        return self._replan(tp, w0, why, states, t_hit)

    def _near_obstacle(self, tp: float) -> float | None:
        """Plan time at which a leader's remaining trajectory first comes near a persistent cell (None: it does not).
        "Remaining" starts at the last generation's switch time when that is still ahead: before it the trajectory
        is already committed to the trackers."""
        st = self.settings
        t_from = max(tp, self._last_switch)
        return first_approach(self.live, ((tr, self.radius[a]) for a, tr in self.planner.planned_pieces(t_from)),
                              t_from, step=st.horizon_check_s, persist_s=st.persist_s, trigger_m=self.trigger_m)

    def _off_tube(self, scans, tp: float) -> dict | None:
        """{agent: [x, y, vx, vy]} switch states of the leaders whose scan pose is off their tube (where they are,
        the plan's velocity), None when none is."""
        off = self.planner.off_tube(((s.agent, self.plan_time(s.t), (s.x, s.y)) for s in scans), self.settings.tube_m,
                                    lead_s=self.settings.switch_lead_s)
        return {a: np.concatenate([p, v]) for a, (p, v) in off.items()} or None

    def _replan(self, tp: float, w0: float, why: str, states, t_hit: float | None = None) -> dict:
        sdf = self.live.sdf()
        regions = np.asarray(self.pending_boxes, dtype=float).reshape(-1, 4) if self.pending_boxes else None
        lead = self.settings.switch_lead_s
        refined = [a for a, m in self.messages.items() if m.theta is not None]
        if refined:  # the trackers follow the refined (unicycle) trajectories: the replan starts on them
            t_s = self.planner.switch_time(tp + lead)
            states = dict(states or {})
            for a in refined:
                states.setdefault(a, refined_state(self.messages[a], t_s)[0])
        movers = self.movers.predicted if self.movers is not None else None
        res = self.planner.replan(sdf, t_switch=tp + lead, regions=regions, states=states,
                                  max_updates=self.settings.max_updates, trigger_m=self.trigger_m, movers=movers)
        ev = {"t_plan": round(tp, 3), "why": why, "movers": len(movers or ()), "mode": res.mode, "lead_s": round(lead, 3), "status": str(res.status.value),
              "t_switch": round(res.t_switch, 4), "replan_ms": round(1e3 * res.time_s, 2),
              "latency_ms": round(1e3 * (time.perf_counter() - w0), 2), "updates": res.updates,
              "switch_error_m": res.switch_error_m, "switch_error_m_s": res.switch_error_m_s,
              "leg": res.leg, "legs_replanned": list(res.legs_replanned), "shift_s": round(res.shift_s, 4)}
        if res.failed_legs:
            ev["failed_legs"] = list(res.failed_legs)
        if res.succeeded and res.legs_replanned and not self._stop.is_set():  # a closed replanner publishes nothing
            if not res.failed_legs:  # a later leg that could not be replanned keeps its trigger
                self.pending_boxes = []
            if self.movers is not None:  # a failed replan keeps the movers' trigger too
                self.movers.planned(movers)
            self._last_switch = float(res.t_switch)
            self.generation += 1
            items, jumps = [], []
            for a, tr in res.trajectories.items():
                old = self.messages.get(a)
                if old is None:  # an agent the plan published no trajectory for
                    continue
                if old.theta is not None:  # refined: the old nodes to the switch, the replan in unicycle form after
                    fields = refined_splice(old, tr, res.t_switch)
                else:  # the planner.Trajectory.to_dict form, as generation 0 was published
                    fields = {k: tuple(v) for k, v in tr.to_dict().items() if k != "role"}
                msg = AgentTrajectory(team=self.team, agent=a, plan_id=self.plan_id, planner_id=self.planner_id,
                                      stamp=self.stamp, role=old.role, t0=old.t0, generation=self.generation,
                                      switch_t=float(res.t_switch), **fields)
                if old.theta is not None:
                    jumps.append(_switch_jump(old, msg, float(res.t_switch)))
                self.messages[a] = msg
                items.append((self.keys.trajectory(self.team, a), msg.to_json()))
            if jumps:  # measured on what the trackers follow (the refined references), not on the GP plan
                ev["switch_error_m"] = max(j[0] for j in jumps)
                ev["switch_error_m_s"] = max(j[1] for j in jumps)
            if self.legs_msg is not None:  # the schedule with the new leg times, of the same generation
                self.legs_msg = _rescheduled(self.legs_msg, res.leg_times, self.generation)
                items.append((self.keys.legs(self.team), self.legs_msg.to_json()))
            self.publish(items)
            ev["generation"] = self.generation
            ev["latency_ms"] = round(1e3 * (time.perf_counter() - w0), 2)
            self.stats["replans"] += 1
        self.planner.prepare(tp)  # after a batch fallback: the new plan's graph, built once its trajectories are out
        self.events.append(ev)
        log.info("team %s replan (%s): %s %s in %.0f ms, switch at plan t = %.2f s%s", self.team, why, res.mode,
                 ev["status"], ev["replan_ms"], res.t_switch,
                 f", generation {self.generation}" if "generation" in ev else f": {res.message}")
        return ev

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        try:
            self._sub.undeclare()
        except Exception:
            pass
