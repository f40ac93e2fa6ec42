"""Chained plan legs: plan a sequence of problems in order and join each agent's legs into one trajectory.

:func:`plan_sequence` plans leg problems one after the other with
:func:`planner.plan`.  A **leg** is one :class:`~planner.PlanProblem`, or a
tuple of problems planned independently of each other in the same time
window ("groups", e.g. ground robots and quadrotors that never share a
plane); every group of a leg must produce the same horizon (give them the
same ``total_time``).

Chaining
    Leg k (k ≥ 1) starts where leg k-1 ended: every agent of leg k that was
    planned in leg k-1 gets leg k-1's end position **and velocity** as its
    start (``PlanAgent.start`` / ``start_velocity``, replacing what the leg's
    problem said); an agent that was *derived* in leg k-1 (below) starts at
    the end state of its derived piece; any other agent keeps the start its
    problem gives.  Leg k's times are offset by leg k-1's end time, so leg k
    spans ``[t_start_k, t_end_k]`` with ``t_start_k = t_end_{k-1}`` and
    ``t_start_0 = 0``.

Derived pieces
    An agent may be planned in some legs only (a formation whose leaders are
    re-selected at every goal).  Then ``derive(agent_id, leg)`` must be given:
    after each leg it is called for every agent that appears in some leg but
    was not planned in this one, with the :class:`LegResult` (its planned
    trajectories in absolute time), and returns that agent's
    :class:`~planner.Trajectory` over ``[leg.t_start, leg.t_end]``.  The
    planner itself never derives anything (it knows no formation offsets).
    Without ``derive`` every leg must plan the same agents.

Concatenation (:func:`concatenate`)
    Each agent's pieces (planned or derived), one per leg, are joined into
    one :class:`~planner.Trajectory`: the first support state of a later
    piece duplicates the previous piece's last one (same time, chained
    state) and is dropped — the earlier leg's end state is kept.  Support
    times stay strictly increasing; the spacing may change from leg to leg
    (the trajectory's GP interpolation handles non-uniform times).

Status
    ``SUCCEEDED`` only if every leg (every group of every leg) succeeded;
    otherwise the status of the first failing leg, and the message names it
    (``"leg 1 of 3: dense check: ..."``; a one-leg sequence keeps the
    planner's message unchanged).  A failed leg still carries trajectories,
    so the following legs are planned from its end — except after
    ``CANCELLED`` or ``TIMED_OUT`` (or a leg that returned no trajectory for
    an agent), where the sequence stops: the result then covers the legs
    planned so far (``len(result.legs) < result.n_legs``).

Time budget
    ``time_budget_s`` (default: none beyond each leg's own
    ``params.time_budget_s``) bounds the whole sequence: each leg's
    ``time_budget_s`` is replaced by ``min(its own, what is left)``; when
    nothing is left before a leg, the sequence stops with ``TIMED_OUT``
    naming that leg.

Errors in a leg's input (start or goal in collision, outside the map, …)
are raised as the planner raises them, with ``"leg k: "`` prefixed to the
message when the sequence has more than one leg.

This module imports nothing outside :mod:`planner` (no server, no controllers).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from maps.outcome import Outcome

from .errors import InvalidProblemError, PlannerError
from .planner import PlanProblem, PlanResult, PlanStatus, horizon, plan
from .trajectory import Trajectory

__all__ = ["LegResult", "SequenceResult", "SequenceProgress", "plan_sequence", "concatenate", "shift_trajectory",
           "merge_results"]

_STOP = (PlanStatus.CANCELLED, PlanStatus.TIMED_OUT)


@dataclass(frozen=True, kw_only=True)
class SequenceProgress:
    """What :func:`plan_sequence`'s progress callback receives after each optimiser iteration of a leg."""

    leg: int
    """[-] leg index (0-based)."""
    n_legs: int
    """[-] number of legs in the sequence."""
    group: int
    """[-] group index within the leg (0 unless the leg has several independent problems)."""
    iteration: int
    """[-] iterations of this leg's group so far (1-based)."""
    error: float
    """[-] current factor-graph error of this leg's group."""
    elapsed_s: float
    """[s] wall time since this leg's group started."""
    lambda_: float | None = None
    """[-] LM damping (None for other optimisers)."""


@dataclass(frozen=True, kw_only=True)
class LegResult(Outcome):
    """One planned leg (``status`` / ``succeeded`` its merged result's)."""

    index: int
    """[-] leg index (0-based)."""
    problems: tuple
    """The :class:`PlanProblem` (one per group) as planned, i.e. with the chained starts."""
    results: tuple
    """:class:`PlanResult` per group as :func:`plan` returned it (trajectory times from 0)."""
    result: PlanResult
    """The groups merged (:func:`merge_results`), trajectories shifted to absolute time [t_start, t_end]."""
    t_start: float
    """[s] leg start time in the sequence."""
    t_end: float
    """[s] leg end time in the sequence."""
    derived: Mapping = field(default_factory=dict)
    """{agent id: Trajectory} for agents of the sequence not planned in this leg (from ``derive``)."""

    @property
    def planned(self) -> tuple:
        """Agent ids planned in this leg (problem order, groups in order)."""
        return tuple(a.id for p in self.problems for a in p.agents)

    @property
    def status(self) -> PlanStatus:
        return self.result.status

    @property
    def succeeded(self) -> bool:
        return self.result.succeeded

    @property
    def trajectories(self) -> dict:
        """{agent id: Trajectory} in absolute time: planned ones, then derived ones."""
        return {**self.result.trajectories, **dict(self.derived)}


@dataclass(frozen=True, kw_only=True)
class SequenceResult(Outcome):
    """Outcome of :func:`plan_sequence` (see the module doc); ``succeeded``: the status is ``SUCCEEDED``."""

    status: PlanStatus
    message: str
    legs: tuple
    """:class:`LegResult` of every leg that was planned (fewer than ``n_legs`` when the sequence stopped)."""
    n_legs: int
    """[-] legs asked for."""
    trajectories: dict
    """{agent id: Trajectory} over every planned leg (pieces concatenated), in first-appearance order."""
    planned_legs: dict
    """{agent id: tuple of leg indices where it was planned}."""
    derived_legs: dict
    """{agent id: tuple of leg indices where its piece was derived}."""
    stopped_at: int | None = None
    """[-] index of the first leg that was not planned (None when every leg was planned)."""

    success_status = PlanStatus.SUCCEEDED

    @property
    def succeeded(self) -> bool:
        return self.status is PlanStatus.SUCCEEDED

    @property
    def iterations(self) -> int:
        return sum(leg.result.iterations for leg in self.legs)

    @property
    def solve_time_s(self) -> float:
        return float(sum(leg.result.solve_time_s for leg in self.legs))

    @property
    def min_clearance_m(self) -> float:
        return min((leg.result.min_clearance_m for leg in self.legs), default=math.inf)

    @property
    def min_separation_m(self) -> float:
        return min((leg.result.min_separation_m for leg in self.legs), default=math.inf)

    @property
    def total_time_s(self) -> float:
        return self.legs[-1].t_end if self.legs else 0.0

    def to_plan_result(self) -> PlanResult:
        """One :class:`PlanResult` for the whole sequence: the concatenated trajectories, iterations, errors,
        solve times and factor counts summed over legs, clearances and separation the minimum over legs
        (planned pieces only: derived pieces are not checked by the planner)."""
        clear: dict = {}
        for leg in self.legs:
            for a, c in leg.result.clearance_by_agent.items():
                clear[a] = min(clear.get(a, math.inf), c)
        counts: dict = {}
        for leg in self.legs:
            for k, v in leg.result.factor_counts.items():
                counts[k] = counts.get(k, 0) + v if isinstance(v, (int, float)) else v
        errors = tuple(e for leg in self.legs for e in leg.result.errors)
        return PlanResult(status=self.status, trajectories=dict(self.trajectories), iterations=self.iterations,
                          initial_error=float(sum(leg.result.initial_error for leg in self.legs)),
                          final_error=float(sum(leg.result.final_error for leg in self.legs)),
                          solve_time_s=self.solve_time_s, min_clearance_m=self.min_clearance_m, message=self.message,
                          min_separation_m=self.min_separation_m, clearance_by_agent=clear, errors=errors,
                          total_time_s=self.total_time_s, factor_counts=counts)


# --------------------------------------------------------------------------- trajectories
def shift_trajectory(tr: Trajectory, t0: float) -> Trajectory:
    """The same trajectory with its support times offset by ``t0`` [s]."""
    if t0 == 0.0:
        return tr
    return Trajectory(agent_id=tr.agent_id, times=np.asarray(tr.times) + float(t0), states=tr.states, role=tr.role)


def concatenate(pieces: Sequence[Trajectory], *, agent_id: str | None = None, role: str | None = None,
                time_tolerance: float = 1e-6) -> Trajectory:
    """Join consecutive pieces into one trajectory (module doc): each piece must start when the previous one
    ends (within ``time_tolerance`` [s]); the later piece's first support state is dropped."""
    pieces = list(pieces)
    if not pieces:
        raise InvalidProblemError("concatenate needs at least one trajectory piece")
    aid = agent_id if agent_id is not None else pieces[0].agent_id
    dim = pieces[0].dim
    times, states = [np.asarray(pieces[0].times)], [np.asarray(pieces[0].states)]
    for k in range(1, len(pieces)):
        prev, cur = pieces[k - 1], pieces[k]
        if cur.dim != dim:
            raise InvalidProblemError(f"trajectory pieces of {aid!r} mix dimensions {dim} and {cur.dim}")
        gap = cur.start_time - prev.end_time
        if abs(gap) > time_tolerance * max(1.0, abs(prev.end_time)):
            raise InvalidProblemError(f"trajectory piece {k} of {aid!r} starts at {cur.start_time:.6f} s but piece "
                                      f"{k - 1} ends at {prev.end_time:.6f} s; pieces must meet")
        times.append(np.asarray(cur.times)[1:])
        states.append(np.asarray(cur.states)[1:])
    return Trajectory(agent_id=aid, times=np.concatenate(times), states=np.vstack(states),
                      role=role if role is not None else pieces[0].role)


def merge_results(results: Sequence[PlanResult], *, t0: float = 0.0) -> PlanResult:
    """Results of independent problems over the same time window as one result (trajectories shifted by ``t0``):
    the first non-successful status and its message (else the first message), sums of iterations, errors
    and solve times, minimum clearance and separation."""
    results = list(results)
    if not results:
        raise InvalidProblemError("merge_results needs at least one result")
    if len(results) == 1 and t0 == 0.0:
        return results[0]
    bad = next((r for r in results if not r.succeeded), None)
    lead = bad if bad is not None else results[0]
    trajs, clear, counts = {}, {}, {}
    for r in results:
        for a, tr in r.trajectories.items():
            trajs[a] = shift_trajectory(tr, t0)
        clear.update(r.clearance_by_agent)
        for k, v in r.factor_counts.items():
            counts[k] = counts.get(k, 0) + v if isinstance(v, (int, float)) else v
    msg = lead.message if len(results) == 1 else "; ".join(
        f"group {i}: {r.message}" for i, r in enumerate(results) if (bad is None or not r.succeeded))
    return PlanResult(status=lead.status, trajectories=trajs, iterations=sum(r.iterations for r in results),
                      initial_error=float(sum(r.initial_error for r in results)),
                      final_error=float(sum(r.final_error for r in results)),
                      solve_time_s=float(sum(r.solve_time_s for r in results)),
                      min_clearance_m=min(r.min_clearance_m for r in results), message=msg,
                      min_separation_m=min(r.min_separation_m for r in results), clearance_by_agent=clear,
                      errors=tuple(e for r in results for e in r.errors),
                      total_time_s=max(r.total_time_s for r in results), factor_counts=counts)


# --------------------------------------------------------------------------- planning
def _groups(leg, k: int) -> tuple:
    probs = (leg,) if isinstance(leg, PlanProblem) else tuple(leg)
    if not probs:
        raise InvalidProblemError(f"leg {k} has no problem")
    for p in probs:
        if not isinstance(p, PlanProblem):
            raise InvalidProblemError(f"leg {k}: legs must be PlanProblem instances (or tuples of them), "
                                      f"got {type(p).__name__}")
    ids = [a.id for p in probs for a in p.agents]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise InvalidProblemError(f"leg {k}: agent(s) {dup} appear in more than one group")
    return probs


def _end_state(tr: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    return np.array(tr.positions[-1]), np.array(tr.velocities[-1])


def _chain(problem: PlanProblem, ends: Mapping[str, tuple], budget: float | None) -> PlanProblem:
    agents = []
    for a in problem.agents:
        if a.id in ends:
            p, v = ends[a.id]
            if p.shape[0] != a.dim:
                raise InvalidProblemError(f"agent {a.id!r} ends its previous leg in {p.shape[0]}-D but is planned in "
                                          f"{a.dim}-D in the next")
            a = dataclasses.replace(a, start=p, start_velocity=v)
        agents.append(a)
    prm = problem.params
    if budget is not None:
        own = prm.time_budget_s if prm.time_budget_s is not None else math.inf
        prm = dataclasses.replace(prm, time_budget_s=max(min(own, budget), 1e-6))
    return dataclasses.replace(problem, agents=tuple(agents), params=prm)


def _prefixed(exc: PlannerError, k: int, n: int) -> PlannerError:
    if n <= 1:
        return exc
    try:
        new = type(exc)(f"leg {k}: {exc}")
    except Exception:  # pragma: no cover - an exception type with a different constructor
        return exc
    return new


def plan_sequence(legs: Sequence, *, cancel=None, progress: Callable[[SequenceProgress], object] | None = None,
                  derive: Callable[[str, LegResult], Trajectory] | None = None,
                  time_budget_s: float | None = None) -> SequenceResult:
    """Plan ``legs`` in order, chained, and concatenate each agent's legs (module doc).

    ``legs``: :class:`PlanProblem` or tuples of them (independent groups of one leg).  ``cancel`` and
    ``progress`` as for :func:`planner.plan` (progress gets a :class:`SequenceProgress`).  ``derive``: see
    the module doc.  ``time_budget_s`` [s]: wall-time budget of the whole sequence.
    """
    legs = [_groups(leg, k) for k, leg in enumerate(legs)]
    n = len(legs)
    if n == 0:
        raise InvalidProblemError("plan_sequence needs at least one leg")
    if time_budget_s is not None and not (isinstance(time_budget_s, (int, float)) and time_budget_s > 0):
        raise InvalidProblemError(f"time_budget_s must be a positive number of seconds or None, got {time_budget_s!r}")
    roster: list[str] = []
    for probs in legs:
        for p in probs:
            for a in p.agents:
                if a.id not in roster:
                    roster.append(a.id)
    if derive is None:
        for k, probs in enumerate(legs):
            ids = {a.id for p in probs for a in p.agents}
            if ids != set(roster):
                raise InvalidProblemError(f"leg {k} plans {sorted(ids)} but the sequence has {roster}: give derive= "
                                          f"to fill the legs where an agent is not planned")
    t_begin = time.perf_counter()
    done: list[LegResult] = []
    status, message, stopped = PlanStatus.SUCCEEDED, "", None
    t_start = 0.0
    ends: dict[str, tuple] = {}
    for k, probs in enumerate(legs):
        budget = None
        if time_budget_s is not None:
            budget = float(time_budget_s) - (time.perf_counter() - t_begin)
            if budget <= 0:
                stopped = k
                if status is PlanStatus.SUCCEEDED:
                    status = PlanStatus.TIMED_OUT
                    message = f"leg {k} of {n}: time budget {time_budget_s} s used up before the leg was planned"
                break
        chained = [_chain(prob, ends, budget) for prob in probs]
        if len(chained) > 1:
            hs = [horizon(pr)[0] for pr in chained]
            if max(hs) - min(hs) > 1e-9 * max(1.0, max(hs)):
                raise InvalidProblemError(f"leg {k}: its groups have different horizons {hs} s; give them the same "
                                          f"params.total_time")
        results = []
        for g, pr in enumerate(chained):
            cb = None
            if progress is not None:
                def cb(p, _k=k, _g=g):
                    return progress(SequenceProgress(leg=_k, n_legs=n, group=_g, iteration=p.iteration, error=p.error,
                                                     elapsed_s=p.elapsed_s, lambda_=getattr(p, "lambda_", None)))
            try:
                res = plan(pr, cancel=cancel, progress=cb)
            except PlannerError as exc:
                raise _prefixed(exc, k, n) from exc
            results.append(res)
            if budget is not None:
                budget = float(time_budget_s) - (time.perf_counter() - t_begin)
        merged = merge_results(results, t0=t_start)
        dur = max((tr.duration for tr in merged.trajectories.values()), default=0.0)
        leg = LegResult(index=k, problems=tuple(chained), results=tuple(results), result=merged, t_start=t_start,
                        t_end=t_start + dur)
        missing = [a.id for p in chained for a in p.agents if a.id not in merged.trajectories]
        if not missing and dur > 0:
            others = [a for a in roster if a not in merged.trajectories]
            if others and derive is not None:
                der = {}
                for a in others:
                    tr = derive(a, leg)
                    if not isinstance(tr, Trajectory):
                        raise InvalidProblemError(f"derive({a!r}, leg {k}) must return a Trajectory, got {type(tr).__name__}")
                    der[a] = tr
                leg = dataclasses.replace(leg, derived=der)
            done.append(leg)
            ends = {a: _end_state(tr) for a, tr in leg.trajectories.items()}
        if not merged.succeeded and status is PlanStatus.SUCCEEDED:
            status = merged.status
            message = merged.message if n == 1 else f"leg {k} of {n}: {merged.message}"
        if missing or dur <= 0:
            stopped = k
            if status is PlanStatus.SUCCEEDED:  # pragma: no cover - a successful plan always has trajectories
                status = PlanStatus.NOT_CONVERGED
                message = f"leg {k} of {n}: no trajectory for agent(s) {missing}"
            break
        if merged.status in _STOP:
            stopped = k + 1 if k + 1 < n else None
            break
        t_start = leg.t_end
    if status is PlanStatus.SUCCEEDED:
        if n == 1:
            message = done[0].result.message
        else:
            its = ", ".join(str(leg.result.iterations) for leg in done)
            message = f"all {n} legs succeeded ({its} iterations)"
    trajs, planned, derived = {}, {}, {}
    for a in roster:
        pieces, pl, dv = [], [], []
        for leg in done:
            if a in leg.result.trajectories:
                pieces.append(leg.result.trajectories[a])
                pl.append(leg.index)
            elif a in leg.derived:
                pieces.append(leg.derived[a])
                dv.append(leg.index)
        if pieces:
            trajs[a] = concatenate(pieces, agent_id=a)
        planned[a], derived[a] = tuple(pl), tuple(dv)
    return SequenceResult(status=status, message=message, legs=tuple(done), n_legs=n, trajectories=trajs,
                          planned_legs=planned, derived_legs=derived, stopped_at=stopped)
