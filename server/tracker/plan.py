"""A published trajectory as a cheap per-step reference (pure Python floats).

:class:`PlanTrack` evaluates the GP posterior mean of the constant-velocity prior between support states,
i.e. per axis the cubic Hermite curve through ``(x_k, v_k)`` and ``(x_{k+1}, v_{k+1})`` (docs/trajectory.md),
with its first and second derivatives.  It gives the same values as
``AgentTrajectory.to_planner_trajectory().sample(t)`` (tested) at ~3 µs per call instead of ~200 µs, which
matters in a 50 Hz–400 Hz control loop.  Before the first support time it holds the start at rest, after
the last one the end at rest (as :class:`planner.Trajectory` does).

**Refined (unicycle) trajectories.**  A trajectory that carries ``theta`` and ``omega`` per support time
(a refined leader plan, request option ``refine: true``; docs/trajectory.md) is sampled as what it is: the
controls ``v_k = vx_k cos θ_k + vy_k sin θ_k`` and ``ω_k`` hold on ``[t_k, t_{k+1})`` and the pose follows
their exact arc from node k (the values of ``planner.refine.RefinedTrajectory.sample`` / ``sample_heading``,
tested).  :meth:`PlanTrack.sample` then appends the heading θ and turn rate ω to its tuple, which the
tracker hands to the heading-aware TSMC (``controllers.sliding_mode.ground_tsmc_complex(heading_d=…,
omega_d=…)``): a turn on the spot (v = 0, ω ≠ 0) is followed instead of being invisible.  A team time
within 1 ns before a node counts as the node (tick times accumulate rounding).

Time origin: the trajectory's support times are relative to its ``t0`` on the team clock.  A trajectory
published without ``t0`` starts at its publication ``stamp`` converted to team time — every tracker gets
the same origin from the same message (also a tracker that restarts later).
"""
from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass

from ..schema import AgentTrajectory

__all__ = ["PlanTrack"]

_SNAP_S = 1e-9
"""[s] a time this close before a node of a unicycle trajectory counts as the node."""


@dataclass(frozen=True)
class PlanTrack:
    """One agent's planned trajectory on the team clock."""

    traj: AgentTrajectory
    t0: float
    """[s] team time of the trajectory's time 0."""

    @classmethod
    def of(cls, traj: AgentTrajectory, clock) -> "PlanTrack":
        t0 = traj.t0 if traj.t0 is not None else clock.team_of_wall(traj.stamp)
        return cls(traj, float(t0))

    @property
    def role(self) -> str | None:
        return self.traj.role

    @property
    def plan_id(self) -> str:
        return self.traj.plan_id

    @property
    def t_end(self) -> float:
        """[s] team time at which the trajectory comes to rest (its last support time)."""
        return self.t0 + self.traj.t[-1]

    @property
    def end(self) -> tuple[float, float]:
        return self.traj.x[-1], self.traj.y[-1]

    def position(self, t: float) -> tuple[float, float]:
        s = self.sample(t)
        return s[0], s[1]

    @property
    def has_heading(self) -> bool:
        """The trajectory is a unicycle trajectory (``theta``, ``omega`` per support time)."""
        return self.traj.theta is not None

    def sample(self, t: float) -> tuple[float, ...]:
        """``(px, py, vx, vy, ax, ay)`` at team time ``t``; ``(px, py, vx, vy, ax, ay, θ, ω)`` for a unicycle
        trajectory (:attr:`has_heading`)."""
        if self.traj.theta is not None:
            return self._sample_unicycle(t)
        tr = self.traj
        ts = tr.t
        tau = t - self.t0
        if tau <= ts[0]:
            return tr.x[0], tr.y[0], 0.0, 0.0, 0.0, 0.0
        if tau >= ts[-1]:
            return tr.x[-1], tr.y[-1], 0.0, 0.0, 0.0, 0.0
        k = bisect_right(ts, tau) - 1
        if k >= len(ts) - 1:
            k = len(ts) - 2
        dt = ts[k + 1] - ts[k]
        s = (tau - ts[k]) / dt
        s2 = s * s
        s3 = s2 * s
        h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
        d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
        e00, e10, e01, e11 = 12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2
        out = []
        for P, V in ((tr.x, tr.vx), (tr.y, tr.vy)):
            p0, p1, v0, v1 = P[k], P[k + 1], V[k], V[k + 1]
            out.append((h00 * p0 + h01 * p1 + dt * (h10 * v0 + h11 * v1),
                        (d00 * p0 + d01 * p1) / dt + d10 * v0 + d11 * v1,
                        (e00 * p0 + e01 * p1) / (dt * dt) + (e10 * v0 + e11 * v1) / dt))
        (px, vx, ax), (py, vy, ay) = out
        return px, py, vx, vy, ax, ay

    def _sample_unicycle(self, t: float) -> tuple[float, ...]:
        tr = self.traj
        ts = tr.t
        tau = t - self.t0
        if tau < ts[0]:
            return tr.x[0], tr.y[0], 0.0, 0.0, 0.0, 0.0, tr.theta[0], 0.0
        if tau + _SNAP_S >= ts[-1]:
            return tr.x[-1], tr.y[-1], 0.0, 0.0, 0.0, 0.0, tr.theta[-1], 0.0
        k = bisect_right(ts, tau + _SNAP_S) - 1
        if k >= len(ts) - 1:
            k = len(ts) - 2
        th0 = tr.theta[k]
        c0, s0 = math.cos(th0), math.sin(th0)
        v = tr.vx[k] * c0 + tr.vy[k] * s0
        w = tr.omega[k]
        dt = max(0.0, tau - ts[k])
        half = 0.5 * w * dt
        chord = v * dt * (math.sin(half) / half if abs(half) > 1e-9 else 1.0 - half * half / 6.0)
        mid = th0 + half
        th = th0 + 2.0 * half
        c, s = math.cos(th), math.sin(th)
        return (tr.x[k] + chord * math.cos(mid), tr.y[k] + chord * math.sin(mid), v * c, v * s, -v * w * s, v * w * c,
                th, w)
