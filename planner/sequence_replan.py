"""Incremental replanning of a chained plan (:mod:`planner.sequence`): one :class:`IncrementalPlanner` per leg.

A goal sequence is planned as legs, each leg its own problem (its leaders; followers' pieces derived from
them), chained end to start.  :class:`SequenceReplanner` keeps that structure live while the team drives it:

* the **switch leg** — the leg running at the switch time — is replanned with its leg's
  :class:`~planner.replan.IncrementalPlanner` from the switch (its module docstring: iSAM2, the reroute and
  the batch fallback), built on first use (:meth:`SequenceReplanner.prepare` builds it off the latency path):
  always when it is the last leg (a one-leg plan, or the sequence's last: the trigger is about it) or when one of
  its agents gives its own switch state (off its tube), otherwise when its pieces from the switch on pass closer
  than ``trigger_m`` to an obstacle of the new field;
* every **later leg** whose planned pieces now pass closer than ``trigger_m`` (beyond the body radius; the
  planner's ε/2 by default, the service's trigger) to an obstacle of the new field is replanned too, from its
  own start (the switch at its first support: the start stays where the earlier leg ends);
* a replanned leg that ends **later or earlier** (a reroute or batch fallback has its own horizon; an
  incremental replan keeps the leg's) moves every later leg by the same amount: their pieces, start and end
  times and planners are shifted (:meth:`IncrementalPlanner.shift`).  A leg still starts exactly at its
  predecessor's end state: a replan keeps the leg's goal priors, so its end state is the one the next leg was
  planned from;
* **derived pieces** (agents that follow in a leg) are derived again from the leg's new leader trajectories
  with the ``derive`` callback :func:`planner.sequence.plan_sequence` used.

:meth:`SequenceReplanner.trajectories` joins each agent's pieces into one trajectory over the whole sequence
(:func:`planner.sequence.concatenate`), :meth:`SequenceReplanner.leg_times` gives the leg schedule.  Only
planar legs of one group are taken (a group per vehicle class is planned apart: not replanned).  Numbers are SI.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Callable

import numpy as np

from maps.outcome import Outcome

from .errors import InvalidProblemError
from .planner import PlanStatus, dense_samples, check_samples, mover_clearance
from .replan import IncrementalPlanner, ReplanResult, _switch_support_time, switch_error
from .sequence import LegResult, SequenceResult, concatenate, shift_trajectory
from .trajectory import Trajectory

__all__ = ["SequenceReplanner", "SequenceReplanResult", "OFF_PLAN_M", "NEW_OBSTACLE_TOL_M"]

OFF_PLAN_M = 0.05
"""[m] a switch state farther than this from the plan's position there is "off the plan" (the switch leg of a
sequence is then replanned from it)."""
NEW_OBSTACLE_TOL_M = 1e-3
"""[m] a leg's clearance on the new field must fall by more than this (or the field's resolution, if larger: a live
map's field of the same map differs by about that) below its clearance on the field it was planned on for new
obstacles to count as near it, unless it is in collision."""


@dataclass(frozen=True, kw_only=True)
class SequenceReplanResult(Outcome):
    """Outcome of :meth:`SequenceReplanner.replan`; ``succeeded``: the switch leg's replan succeeded (later legs
    that could not be replanned keep their old pieces and are named in ``failed_legs`` / ``message``)."""

    success_status = PlanStatus.SUCCEEDED

    status: PlanStatus
    trajectories: dict
    """{agent id: Trajectory} over the whole sequence: the old plan up to ``t_switch``, the new one after."""
    mode: str
    """The :attr:`ReplanResult.mode` of the first leg replanned (the switch leg when it was); ``none``: no leg
    changed."""
    t_switch: float
    """[s] plan time at which the trackers change to the new trajectories."""
    leg: int
    """Index of the switch leg."""
    legs_replanned: tuple = ()
    """Indices of the legs whose pieces changed."""
    failed_legs: tuple = ()
    """Later legs whose replan failed (their old pieces are kept, moved with the schedule)."""
    shift_s: float = 0.0
    """[s] how much later the legs after the switch leg (and the plan's end) now run."""
    leg_times: tuple = ()
    """((t_start, t_end), ...) [s] of every leg after the replan."""
    results: dict = field(default_factory=dict)
    """{leg index: ReplanResult} of every leg that was replanned."""
    updates: int = 0
    time_s: float = 0.0
    min_clearance_m: float = math.inf
    switch_error_m: float = 0.0
    switch_error_m_s: float = 0.0
    message: str = ""


@dataclass(kw_only=True)
class _Leg:
    index: int
    source: LegResult
    """The leg as planned (problem with the chained starts, the planner's result)."""
    problem: object
    """The leg's problem (chained starts) with the sequence's time budget: the one the first leg was given, not what
    was left of it when the sequence reached this leg."""
    sdf: object
    """The field the leg's pieces were last planned on (a later leg is replanned when a new field makes them worse)."""
    t_start: float
    t_end: float
    planned: dict
    """{agent id: Trajectory} of the leg's planned agents over the whole leg, on the plan's clock (after a replan:
    its result, the old plan up to the switch and the new one after; a reroute's graph holds only the latter)."""
    derived: dict
    planner: IncrementalPlanner | None = None
    movers: tuple = ()
    """The predicted movers (plan clock) the leg was last replanned with."""

    def pieces(self) -> dict:
        """{agent id: Trajectory} of every agent in this leg (planned, then derived), on the plan's clock."""
        return {**self.planned, **self.derived}

    def shift(self, dt: float) -> None:
        self.t_start += dt
        self.t_end += dt
        self.planned = {a: shift_trajectory(tr, dt) for a, tr in self.planned.items()}
        self.derived = {a: shift_trajectory(tr, dt) for a, tr in self.derived.items()}
        if self.planner is not None:
            self.planner.shift(dt)


class SequenceReplanner:
    """The live plan of a chained sequence, replanned leg by leg (module docstring).

    ``sequence``: :func:`planner.sequence.plan_sequence`'s result (every leg one planar problem); ``derive``: the
    callback the sequence was planned with (``derive(agent_id, LegResult) -> Trajectory``), needed when a leg has
    derived pieces.  ``planner_options``: passed to every leg's :class:`IncrementalPlanner`.
    """

    def __init__(self, sequence: SequenceResult, *, derive: Callable | None = None, **planner_options):
        if not sequence.legs:
            raise InvalidProblemError("the sequence has no planned leg to replan")
        for lg in sequence.legs:
            if len(lg.problems) != 1:
                raise InvalidProblemError(f"leg {lg.index} is planned as {len(lg.problems)} groups (one per vehicle "
                                          f"class); only legs of one group are replanned")
            if lg.problems[0].dim != 2:
                raise InvalidProblemError(f"leg {lg.index} is planned in {lg.problems[0].dim}-D; only planar legs "
                                          f"are replanned")
            if lg.derived and derive is None:
                raise InvalidProblemError(f"leg {lg.index} has derived pieces ({', '.join(sorted(lg.derived))}): "
                                          f"replanning it needs the derive callback it was planned with")
        self._derive = derive
        self._options = dict(planner_options)
        self._t_prepared = -math.inf
        self._joined = None  # trajectories()' joined pieces and the pieces' dicts they were joined from
        self.roles = {a: tr.role for a, tr in sequence.trajectories.items()}
        self.agents = tuple(sequence.trajectories)
        budget = sequence.legs[0].problems[0].params.time_budget_s
        self.legs = []
        for lg in sequence.legs:
            prob = lg.problems[0]
            prob = dataclasses.replace(prob, params=dataclasses.replace(prob.params, time_budget_s=budget))
            self.legs.append(_Leg(index=lg.index, source=lg, problem=prob, sdf=prob.sdf, t_start=float(lg.t_start),
                                  t_end=float(lg.t_end), planned={a: tr for a, tr in lg.result.trajectories.items()},
                                  derived=dict(lg.derived)))

    @classmethod
    def one_leg(cls, problem, result, **planner_options) -> "SequenceReplanner":
        """The replanner of a one-leg plan: ``problem`` and :func:`planner.plan`'s ``result`` for it."""
        trajs = {a.id: result.trajectories[a.id] for a in problem.agents}
        t_end = max(float(tr.times[-1]) for tr in trajs.values())
        t_start = min(float(tr.times[0]) for tr in trajs.values())
        leg = LegResult(index=0, problems=(problem,), results=(result,), result=result, t_start=t_start, t_end=t_end)
        seq = SequenceResult(status=result.status, message=result.message, legs=(leg,), n_legs=1, trajectories=trajs,
                             planned_legs={a: (0,) for a in trajs}, derived_legs={})
        return cls(seq, **planner_options)

    # ------------------------------------------------------------------ the plan
    def leg_at(self, t: float) -> int:
        """Index of the leg running at plan time ``t``: the last with ``t_start <= t`` (leg 0 before the start)."""
        k = 0
        for lg in self.legs:
            if lg.t_start <= t + 1e-9:
                k = lg.index
            else:
                break
        return k

    def leaders(self, k: int) -> tuple:
        """The agents planned in leg ``k``."""
        return tuple(a.id for a in self.legs[k].problem.agents)

    def leg_times(self) -> tuple:
        """((t_start, t_end), ...) [s] of every leg on the plan's clock."""
        return tuple((lg.t_start, lg.t_end) for lg in self.legs)

    def trajectories(self) -> dict:
        """{agent id: Trajectory} over the whole sequence (each agent's leg pieces joined).  Joined again only when
        a leg's pieces changed (a replan or a shift assigns new ones): every replan asks for them before and after."""
        made = self._joined
        if made is None or len(made[0]) != len(self.legs) or any(
                lg.planned is not p or lg.derived is not d for lg, (p, d) in zip(self.legs, made[0])):
            pieces = [lg.pieces() for lg in self.legs]
            joined = {a: concatenate([p[a] for p in pieces if a in p], agent_id=a, role=self.roles.get(a))
                      for a in self.agents}
            # the pieces' dicts themselves (kept alive: compared by identity, never by a reusable id)
            made = self._joined = ([(lg.planned, lg.derived) for lg in self.legs], joined)
        return dict(made[1])

    def planned_pieces(self, t_from: float = -math.inf):
        """``(agent id, Trajectory)`` of every planned (not derived) piece of the legs that end after ``t_from``:
        what the leaders will drive (the replan trigger looks at these)."""
        for lg in self.legs:
            if lg.t_end > t_from:
                yield from lg.planned.items()

    def off_tube(self, observations, tube_m: float, *, lead_s: float = 0.0) -> dict:
        """{agent id: (position (2,), planned velocity (2,))} of the observed agents farther than ``tube_m`` [m] from
        where the plan has them (the replan trigger "a team member left a tube around its plan").  ``observations``:
        ``(agent id, plan time, (x, y))``; only agents planned in the leg running at that time count (a follower
        does not drive its derived piece); none once a replan switching ``lead_s`` [s] later would switch at or
        after the plan's end (it has nothing to change: what is left between the agent and its goal is the
        tracker's)."""
        out = {}
        for a, t, xy in observations:
            if t + float(lead_s) >= self.legs[-1].t_end:
                continue
            lg = self.legs[self.leg_at(t)]
            tr = lg.planned.get(a)
            if tr is None:
                continue
            p, v, _ = tr.sample(t)
            xy = np.asarray(xy, dtype=float)[:2]
            if float(np.hypot(*(xy - np.asarray(p, dtype=float)[:2]))) > tube_m:
                out[a] = (xy, np.asarray(v, dtype=float)[:2])
        return out

    def switch_time(self, t_switch: float) -> float:
        """[s] the support time :meth:`replan` switches at when asked for ``t_switch`` (the switch leg's first
        support time at or after it; the plan's last when it ends before)."""
        lg = self.legs[self.leg_at(t_switch)]
        if lg.planner is not None:  # its graph's supports (after a re-anchor: from the last switch on)
            return lg.planner.switch_time(t_switch)
        return _switch_support_time(np.asarray(next(iter(lg.planned.values())).times, dtype=float), t_switch)

    def _planner(self, lg: _Leg) -> IncrementalPlanner:
        """The leg's planner, built on first use from its pieces.  Pieces a batch fallback replanned change their
        support spacing at the switch: the graph then starts at the last change (the agents' states there its
        start, held by the switch prior), as the fallback's own graph did."""
        if lg.planner is None:
            first = next(iter(lg.planned.values()))
            d = np.diff(np.asarray(first.times, dtype=float))
            changes = np.flatnonzero(np.abs(d - d[-1]) > 1e-9 * max(1.0, abs(float(d[-1]))))
            j = int(changes[-1]) + 1 if changes.size else 0
            if j == 0:
                res = dataclasses.replace(lg.source.result, trajectories=dict(lg.planned))
                lg.planner = IncrementalPlanner(lg.problem, res, **self._options)
            else:
                prob = lg.problem
                dim = prob.dim
                agents = tuple(dataclasses.replace(ag, start=lg.planned[ag.id].states[j, :dim],
                                                   start_velocity=lg.planned[ag.id].states[j, dim:])
                               for ag in prob.agents)
                t_j = float(first.times[j])
                tail = {a: Trajectory(agent_id=a, times=tr.times[j:] - t_j, states=tr.states[j:], role=tr.role)
                        for a, tr in lg.planned.items()}
                prob = dataclasses.replace(prob, agents=agents, initial=None,
                                           params=IncrementalPlanner._switch_prior(prob.params))
                lg.planner = IncrementalPlanner(prob, SimpleNamespace(trajectories=tail), t_offset=t_j,
                                                **self._options)
        return lg.planner

    def prepare(self, t: float | None = None) -> bool:
        """Off the latency path: build the planners of the leg running at plan time ``t`` (when given) and of the next
        leg, and the graph a batch fallback left waiting; planners of legs that ended before ``t`` are dropped (their pieces kept).
        Returns whether it did anything."""
        did = False
        if t is not None:  # by the latest time asked for: a late scan's older time builds nothing again
            self._t_prepared = t = max(t, self._t_prepared)
        for lg in self.legs:
            if lg.planner is not None and t is not None and lg.t_end < t:
                lg.planner = None
                did = True
            elif lg.planner is not None:
                did |= lg.planner.prepare()
        if t is not None:  # the running leg and the next (a trigger may be about it); none once the last has ended
            k = self.leg_at(t)
            for lg in self.legs[k:k + 2]:
                if lg.planner is None and lg.t_end >= t:
                    self._planner(lg)
                    did = True
        return did

    # ------------------------------------------------------------------ replanning
    def _apply(self, lg: _Leg, res: ReplanResult, sdf, movers=None) -> float:
        """Take a successful replan of leg ``lg`` on ``sdf``: its new end, derived pieces again; returns how much later
        it ends."""
        lg.sdf = sdf
        if movers is not None:
            lg.movers = tuple(movers)
        end = max(float(tr.times[-1]) for tr in res.trajectories.values())
        dt = end - lg.t_end
        lg.t_end = end
        lg.planned = {a: _joined(lg.planned[a], tr) for a, tr in res.trajectories.items()}
        if lg.derived:
            leg = dataclasses.replace(lg.source, result=dataclasses.replace(lg.source.result,
                                                                            trajectories=dict(lg.planned)),
                                      t_start=lg.t_start, t_end=lg.t_end, derived={})
            lg.derived = {a: self._derive(a, leg) for a in lg.derived}
        if abs(dt) > 1e-12:
            for later in self.legs[lg.index + 1:]:
                later.shift(dt)
        return dt

    def _needs_replan(self, lg: _Leg, sdf, trigger_m: float | None, t_from: float | None = None,
                      movers: tuple = ()) -> bool:
        """Whether the leg's planned pieces (from the support at ``t_from`` on, when given) come closer than the
        trigger distance to an obstacle of ``sdf`` or to a predicted mover of ``movers`` (plan clock) when and
        where it is, and closer than on the field they were planned on (what was already there — a doorway the
        plan passes close by — is not a reason)."""
        own = lg.planned
        if t_from is not None:
            if any(float(tr.times[-1]) <= t_from + 1e-9 for tr in own.values()):
                return False  # nothing of the leg left after t_from
            own = {a: _from(tr, t_from) for a, tr in own.items()}
        prob = lg.problem
        margin = float(prob.params.collision_margin) + float(getattr(sdf, "optimism_m", 0.0))
        trig = max(trigger_m if trigger_m is not None else 0.5 * float(prob.params.epsilon), margin)
        step = prob.params.dense_check_step
        tol = max(NEW_OBSTACLE_TOL_M, float(sdf.resolution))
        if movers:  # the movers on their own (a doorway passed close by must not hide one), against the last ones
            new = min(mover_clearance(prob, own, movers, step).values())
            if new < margin:
                return True
            if new < trig and new < min(mover_clearance(prob, own, lg.movers, step).values()) - tol:
                return True
        # dense_check on the new field and on the old one, of the same samples
        samples = dense_samples(prob, own, step if step is not None else 0.5 * sdf.resolution)
        new = min(check_samples(sdf, prob.agents, prob.movers, prob.params, samples)[0].values())
        if new < margin:  # in collision on the new field: whatever it was before
            return True
        if new >= trig:
            return False
        if step is None and float(lg.sdf.resolution) != float(sdf.resolution):  # sampled at its own half cell
            samples = dense_samples(prob, own, 0.5 * lg.sdf.resolution)
        was = min(check_samples(lg.sdf, prob.agents, prob.movers, prob.params, samples)[0].values())
        return new < was - tol

    def replan(self, sdf, *, t_switch: float, states: dict | None = None, regions=None, max_updates: int = 30,
               tol: float = 1e-4, fallback: bool = True, trigger_m: float | None = None,
               cancel=None, movers=None) -> SequenceReplanResult:
        """Replan on ``sdf`` from ``t_switch`` (module docstring).  ``states``: {agent id: [p; v]} switch states of
        agents planned in the switch leg (others are ignored: they follow); ``regions``: the changed world boxes;
        ``movers``: the moving obstacles predicted now, plan clock (both :meth:`IncrementalPlanner.replan`) — given
        and not empty, the switch leg is replanned for them."""
        t0 = time.perf_counter()
        old = self.trajectories()
        if t_switch >= self.legs[-1].t_end:  # the plan has ended: nothing to replan, no leg planner to build
            return SequenceReplanResult(status=PlanStatus.SUCCEEDED, trajectories=old, mode="none",
                                        t_switch=float(self.legs[-1].t_end), leg=len(self.legs) - 1,
                                        leg_times=self.leg_times(), time_s=time.perf_counter() - t0,
                                        message="the plan ends before the switch time")
        k = self.leg_at(t_switch)
        lg = self.legs[k]
        mine = set(self.leaders(k))
        st = {a: v for a, v in (states or {}).items() if a in mine} or None
        t_s = self.switch_time(t_switch)
        results, replanned, failed, shift = {}, [], [], 0.0
        # the switch leg: always when it is the last (the only leg, or the last of a sequence: no later leg the
        # trigger can be about); before, when an agent of it starts off its plan (its own switch state) or its
        # remaining pieces come near a new obstacle (the trigger may be about a later leg).  A refined reference's
        # state, within centimetres of the plan, is not "off" it.
        off = st is not None and any(
            float(np.linalg.norm(np.asarray(v, dtype=float)[:2] - np.asarray(lg.planned[a].sample(t_s)[0])[:2]))
            > OFF_PLAN_M for a, v in st.items())
        if k == len(self.legs) - 1 or off or movers or self._needs_replan(lg, sdf, trigger_m, t_from=t_s):
            res = self._planner(lg).replan(sdf, t_switch=t_switch, states=st, regions=regions, max_updates=max_updates,
                                           tol=tol, fallback=fallback, cancel=cancel, movers=movers)
            results[k] = res
            if not res.succeeded:
                return SequenceReplanResult(status=res.status, trajectories=old, mode=res.mode, t_switch=res.t_switch,
                                            leg=k, results=results, updates=res.updates, leg_times=self.leg_times(),
                                            time_s=time.perf_counter() - t0, message=self._named(k, res.message))
            t_s = res.t_switch
            if res.mode != "none":
                shift += self._apply(lg, res, sdf, movers)
                replanned.append(k)
        for later in self.legs[k + 1:]:
            if not self._needs_replan(later, sdf, trigger_m, movers=movers or ()):
                continue
            rj = self._planner(later).replan(sdf, t_switch=later.t_start, regions=regions, max_updates=max_updates,
                                             tol=tol, fallback=fallback, cancel=cancel, movers=movers)
            results[later.index] = rj
            if rj.succeeded and rj.mode != "none":
                shift += self._apply(later, rj, sdf, movers)
                replanned.append(later.index)
            elif not rj.succeeded:
                failed.append(later.index)
        new = self.trajectories()
        ep, ev = switch_error(old, new, t_s)
        clear = min((r.min_clearance_m for i, r in results.items() if i in replanned), default=math.inf)
        msg = "; ".join(self._named(i, results[i].message) for i in replanned) or (
            self._named(k, results[k].message) if k in results else "no leg comes near an obstacle of the new map")
        if failed:
            msg += "; not replanned (old pieces kept): " + "; ".join(self._named(i, results[i].message) for i in failed)
        mode = results[replanned[0]].mode if replanned else (results[k].mode if k in results else "none")
        return SequenceReplanResult(status=PlanStatus.SUCCEEDED, trajectories=new, mode=mode, t_switch=t_s, leg=k,
                                    legs_replanned=tuple(replanned), failed_legs=tuple(failed), shift_s=shift,
                                    leg_times=self.leg_times(), results=results,
                                    updates=sum(r.updates for r in results.values()), time_s=time.perf_counter() - t0,
                                    min_clearance_m=clear, switch_error_m=ep, switch_error_m_s=ev, message=msg)

    def _named(self, k: int, message: str) -> str:
        return message if len(self.legs) == 1 else f"leg {k} of {len(self.legs)}: {message}"


def _from(tr: Trajectory, t: float) -> Trajectory:
    """``tr`` from its support at or before ``t`` on."""
    i = max(int(np.searchsorted(tr.times, t + 1e-9)) - 1, 0)
    return Trajectory(agent_id=tr.agent_id, times=tr.times[i:], states=tr.states[i:], role=tr.role)


def _joined(old: Trajectory, new: Trajectory) -> Trajectory:
    """``new`` preceded by ``old``'s supports before it: a replan's trajectories start where its graph starts (the
    leg's start, or the switch it was last started anew from), and the leg's piece must cover the whole leg."""
    t0 = float(new.times[0])
    keep = np.asarray(old.times) < t0 - 1e-9
    if not keep.any():
        return new
    return Trajectory(agent_id=new.agent_id, times=np.concatenate([np.asarray(old.times)[keep], new.times]),
                      states=np.vstack([np.asarray(old.states)[keep], new.states]), role=new.role or old.role)
