"""A replanned generation of a refined (unicycle) plan (issue 16): the old refined trajectory up to the switch,
the replanned GP trajectory in unicycle form after it.

A refined leader trajectory (request option ``refine: true``, docs/trajectory.md) holds the controls
``v_k = vx_k cos θ_k + vy_k sin θ_k`` and ``ω_k`` on ``[t_k, t_{k+1})`` and its pose follows their exact arc
from node k (:class:`server.tracker.plan.PlanTrack`).  The incremental replanner (:mod:`planner.replan`) works on
the GP plan that refinement started from; its new trajectory starts at the refined trajectory's state at the
switch (:func:`refined_state`, the replan's switch prior) and is handed to the trackers in the same unicycle
form, so that a tracker that takes the new generation on receipt follows exactly the old reference until the
switch (:func:`refined_splice`):

* nodes before ``t_s``: the old ones, unchanged (the last one's controls hold up to ``t_s``, as before);
* a node at ``t_s``: the old arc's pose there;
* after it, nodes every ``period`` (the old node spacing) on the GP trajectory: position ``p(t_j)``, heading
  the direction of ``v(t_j)`` (kept while the robot is at rest), ``ω_j`` the heading change over the interval
  and ``v_j`` the speed that makes the arc's chord as long as the GP's chord.  Each node's pose is exact; between
  nodes the arc leaves the GP curve by about a·Δ²/8 (a held speed against the GP's acceleration a over a node
  interval Δ: under a millimetre at 0.1 s nodes and 0.85 m/s², tested), and at a node the reference position jumps
  by what the chord's direction differs from the arc's (the same order).

The tail is not re-optimised for the unicycle (no CasADi refinement on the latency path): the GP replan respects
the planner's speed limit and the held-control form is what the trackers' heading-aware TSMC takes.
"""
from __future__ import annotations

import math

import numpy as np

from .schema import AgentTrajectory

__all__ = ["refined_state", "refined_splice", "node_period"]

_REST_M_S = 1e-6
"""[m/s] below this speed the heading is kept (the direction of a zero velocity is undefined)."""


def _track(msg: AgentTrajectory):
    from .tracker.clock import TeamClock
    from .tracker.plan import PlanTrack

    return PlanTrack.of(msg, TeamClock(epoch=0.0, scale=1.0))


def refined_state(msg: AgentTrajectory, t: float) -> tuple[np.ndarray, float]:
    """``([x, y, vx, vy], θ)`` of the refined trajectory ``msg`` at its time ``t`` (the exact arc)."""
    tr = _track(msg)
    s = tr.sample(tr.t0 + float(t))
    return np.array(s[:4], dtype=float), float(s[6])


def node_period(msg: AgentTrajectory) -> float:
    """[s] the node spacing of a refined trajectory (median: the last interval may be shorter)."""
    return float(np.median(np.diff(np.asarray(msg.t, dtype=float))))


def refined_splice(old: AgentTrajectory, new, t_switch: float, period: float | None = None) -> dict:
    """``{t, x, y, vx, vy, theta, omega}`` of the new generation (module docstring): ``old``'s nodes before
    ``t_switch``, then ``new`` (a :class:`planner.Trajectory` on the same clock, starting at or before
    ``t_switch``) in unicycle form every ``period`` seconds (default: ``old``'s node spacing) to its end."""
    ts = float(t_switch)
    dt = float(period) if period is not None else node_period(old)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"node period must be a positive number of seconds, got {dt!r}")
    t_end = float(new.times[-1])
    if not ts < t_end:
        raise ValueError(f"switch time {ts} is not before the new trajectory's end {t_end}")
    ot = np.asarray(old.t, dtype=float)
    keep = int(np.searchsorted(ot, ts - 1e-9))               # old nodes strictly before the switch
    n = max(1, int(math.ceil((t_end - ts) / dt - 1e-9)))
    tj = ts + dt * np.arange(n + 1, dtype=float)
    tj[-1] = t_end
    if n > 1 and tj[-1] - tj[-2] < 0.25 * dt:                # no sliver interval at the end
        tj = np.delete(tj, -2)
    P, V, _ = new.sample(tj)
    P, V = P[:, :2], V[:, :2]
    p_s, th_s = refined_state(old, ts)
    P[0] = p_s[:2]                                            # the old arc's pose at the switch, exactly
    moving = np.hypot(V[:, 0], V[:, 1]) > _REST_M_S
    moving[0] = True                                          # node 0: the old heading
    th = np.arctan2(V[:, 1], V[:, 0])
    th[0] = th_s
    th = th[np.maximum.accumulate(np.where(moving, np.arange(len(tj)), 0))]   # at rest: the last heading held
    th[1:] = th[0] + np.cumsum((np.diff(th) + np.pi) % (2.0 * np.pi) - np.pi)   # unwrapped: no 2π jumps
    h = np.diff(tj)
    w = np.diff(th) / h
    D = np.diff(P, axis=0)
    chord = np.hypot(D[:, 0], D[:, 1])
    half = 0.5 * w * h
    sinc = np.where(np.abs(half) > 1e-9, np.sin(half) / np.where(half == 0, 1.0, half), 1.0 - half * half / 6.0)
    mid = th[:-1] + half
    sign = np.where(D[:, 0] * np.cos(mid) + D[:, 1] * np.sin(mid) < 0, -1.0, 1.0)   # driving backwards
    v = sign * chord / (h * sinc)
    v = np.append(v, 0.0)                                     # at rest at the end
    w = np.append(w, 0.0)
    c, s = np.cos(th), np.sin(th)
    nt = np.concatenate([ot[:keep], tj])
    return {"t": tuple(float(x) for x in nt),
            "x": tuple(float(x) for x in np.concatenate([old.x[:keep], P[:, 0]])),
            "y": tuple(float(x) for x in np.concatenate([old.y[:keep], P[:, 1]])),
            "vx": tuple(float(x) for x in np.concatenate([old.vx[:keep], v * c])),
            "vy": tuple(float(x) for x in np.concatenate([old.vy[:keep], v * s])),
            "theta": tuple(float(x) for x in np.concatenate([old.theta[:keep], th])),
            "omega": tuple(float(x) for x in np.concatenate([old.omega[:keep], w]))}
