"""Conflict-free timing of several agents' routes: who goes first through a passage.

Each planned agent has its own global route (:mod:`planner.route`); timed
all alike, two agents whose routes share a gap or a corridor arrive there
together and the local optimiser cannot reorder them (separation and
obstacle costs then fight, and the result is IN_COLLISION).  Prioritised
delays fix the order before GPMP2 sees it:

* each agent moves along its polyline rest to rest over ``L_a / speed``
  (the GP prior mean's 3τ² − 2τ³ arc-length profile, as
  :func:`planner.route.time_route`), after a start delay ``d_a`` during
  which it waits at its start;
* the team's positions are sampled densely in time; at the earliest time
  two agents come closer than their separation distance, the two ways out
  (delay one, or the other, by ``step``) are both tried and the one whose
  next conflict comes later (or that has none) is kept; repeat until no
  conflict is left or ``max_rounds`` is reached (then the least
  conflicting timing is returned and the optimiser does what it can).

The result is the states at the support times of one shared horizon
``T = max_a(d_a + L_a / speed)``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["stagger_routes", "states_along"]


def _profile(t, delay, duration):
    tau = np.clip((np.asarray(t, float) - delay) / duration, 0.0, 1.0)
    sig = 3 * tau**2 - 2 * tau**3
    dsig = np.where((tau > 0) & (tau < 1), (6 * tau - 6 * tau**2) / duration, 0.0)
    return sig, dsig


def states_along(points, times, delay: float, duration: float) -> np.ndarray:
    """(len(times), 4) positions and velocities along a polyline, moving rest to rest over [delay, delay + duration]."""
    p = np.asarray(points, float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    L = s[-1]
    sig, dsig = _profile(times, delay, duration)
    arc = L * sig
    x = np.interp(arc, s, p[:, 0])
    y = np.interp(arc, s, p[:, 1])
    k = np.clip(np.searchsorted(s, arc, side="right") - 1, 0, len(seg) - 1)
    d = np.diff(p, axis=0) / np.where(seg > 0, seg, 1.0)[:, None]
    v = L * dsig
    return np.column_stack([x, y, d[k, 0] * v, d[k, 1] * v])


def _first_conflict(routes, delays, durations, min_sep, samples):
    T = float(np.max(delays + durations))
    t = np.linspace(0.0, T, samples)
    P = np.stack([states_along(r, t, d, u)[:, :2] for r, d, u in zip(routes, delays, durations)])   # (A, S, 2)
    A = len(routes)
    ia, ib = np.triu_indices(A, 1)
    D = np.linalg.norm(P[ia] - P[ib], axis=-1)                     # (pairs, S)
    bad = D < min_sep[ia, ib][:, None]
    count = int(bad.sum())
    if not count:
        return None, count
    first = np.argmax(bad, axis=1)
    first = np.where(bad.any(axis=1), first, samples)
    k = int(np.argmin(first))
    return (int(ia[k]), int(ib[k]), float(t[first[k]])), count


def stagger_routes(routes, radii, speed: float, separation_epsilon: float, *, min_duration: float = 1.0,
                   step: float | None = None, max_rounds: int = 40, samples: int = 400):
    """Start delays ``(A,)`` [s] and move durations ``(A,)`` [s] so the routes are passed without meeting.

    ``routes``: list of (M_a, 2) polylines; ``radii``: (A,) body radii [m];
    ``speed``: nominal speed [m/s] (duration = length / speed); two agents
    conflict when their centres come closer than ``r_a + r_b + separation_epsilon``.
    ``step``: delay increment [s]; default the time to travel one separation distance.
    """
    routes = [np.asarray(r, float) for r in routes]
    A = len(routes)
    L = np.array([float(np.linalg.norm(np.diff(r, axis=0), axis=1).sum()) for r in routes])
    durations = np.maximum(L / speed, min_duration)
    delays = np.zeros(A)
    if A < 2:
        return delays, durations
    r = np.asarray(radii, float)
    min_sep = r[:, None] + r[None, :] + float(separation_epsilon)
    step = float(step) if step is not None else float(np.max(min_sep)) / speed
    conflict, count = _first_conflict(routes, delays, durations, min_sep, samples)
    best = (count, delays.copy())
    for _ in range(max_rounds):
        if conflict is None:
            return delays, durations
        a, b, _t = conflict
        options = []
        for who in (a, b):
            d = delays.copy()
            d[who] += step
            c, n = _first_conflict(routes, d, durations, min_sep, samples)
            options.append((c is not None, -(c[2] if c else np.inf), n, d, c))
        options.sort(key=lambda o: (o[0], o[1], o[2]))
        _, _, count, delays, conflict = options[0]
        if count < best[0]:
            best = (count, delays.copy())
    return (delays if conflict is None else best[1]), durations
